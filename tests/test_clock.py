"""Clock model: synthetic exchanges with known truth, then the simulated MCU over a pty."""

from __future__ import annotations

import random
import time

import pytest

from firmware_protocol.clock import ClockModel
from firmware_protocol.link import open_link
from rig.backends.sim.mcu import SimMcu, SimMcuConfig

TICK_HZ = 10_000_000


def _synthetic(
    model: ClockModel,
    rng: random.Random,
    n: int,
    *,
    offset_us: float,
    drift_ppm: float,
    rate_hz: float = 20.0,
    spikes: float = 0.0,
) -> None:
    """Feed ``n`` exchanges of a link with 150 us +- jitter each way and rare long stalls."""
    for i in range(n):
        send_ns = int(i / rate_hz * 1e9)
        up = 150 + rng.uniform(0, 60) + (rng.expovariate(1 / 3000) if rng.random() < spikes else 0)
        down = 150 + rng.uniform(0, 60)
        stamp_ns = send_ns + up * 1000
        device_us = stamp_ns / 1000 + offset_us + drift_ppm * 1e-6 * stamp_ns / 1000
        recv_ns = int(stamp_ns + down * 1000)
        model.add_sample(send_ns, recv_ns, int(device_us * TICK_HZ / 1e6))


def test_recovers_offset_and_drift_within_reported_uncertainty() -> None:
    model = ClockModel(TICK_HZ)
    _synthetic(model, random.Random(1), 100, offset_us=12_345.0, drift_ppm=200.0, spikes=0.1)
    at_ns = int(5e9)
    estimate = model.estimate(at_ns)
    true_offset = 12_345.0 + 200e-6 * at_ns / 1000
    assert estimate.converged, estimate.reason
    # within what it says, and that is useful: the asymmetry allowance (25 % of the 150 us
    # bound) plus three standard errors
    assert abs(estimate.offset_us - true_offset) < estimate.uncertainty_us < 60
    assert abs(estimate.drift_ppm - 200.0) < 5.0
    assert abs(estimate.drift_ppm - 200.0) < estimate.drift_uncertainty_ppm < 10.0
    assert estimate.n_used < estimate.n_samples  # the stalled exchanges were discarded
    device_us = model.device_us_at(at_ns)
    assert abs(model.host_ns_at(device_us) - at_ns) < 1_000  # inverse within 1 us


def test_uncertainty_covers_bursts_of_one_sided_delay() -> None:
    """A busy host answers late in bursts: correlated, one-sided errors tilt the drift."""
    misses = 0
    for seed in range(40):
        rng = random.Random(seed)
        model = ClockModel(TICK_HZ)
        burst_until_s = -1.0
        for i in range(250):
            send_s = i * 0.02
            if send_s > burst_until_s and rng.random() < 0.02:
                burst_until_s = send_s + rng.uniform(0.3, 1.0)
            late_us = rng.uniform(200, 300) if send_s < burst_until_s else 0.0
            up_us, down_us = 300 + rng.uniform(0, 150), 300 + rng.uniform(0, 150) + late_us
            stamp_us = send_s * 1e6 + up_us
            device_us = stamp_us + 5_000.0 + 200e-6 * stamp_us
            recv_ns = int((stamp_us + down_us) * 1000)
            model.add_sample(int(send_s * 1e9), recv_ns, int(device_us * TICK_HZ / 1e6))
        estimate = model.estimate()
        assert estimate.converged, estimate.reason
        misses += abs(estimate.drift_ppm - 200.0) > estimate.drift_uncertainty_ppm
    assert misses <= 1  # three standard errors: about 1 in 400 if the errors were normal


def test_converges_on_a_link_of_constant_delay() -> None:
    """No RTT spread: the fit leaves its RTT term out instead of failing."""
    model = ClockModel(TICK_HZ)
    for i in range(40):
        send_ns = int(i * 0.05e9)
        device_us = (send_ns + 150_000) / 1000 + 777.0 + 50e-6 * (send_ns + 150_000) / 1000
        model.add_sample(send_ns, send_ns + 300_000, int(device_us * TICK_HZ / 1e6))
    estimate = model.estimate()
    assert estimate.converged, estimate.reason
    assert abs(estimate.drift_ppm - 50.0) < 0.1
    assert abs(estimate.offset_us - (777.0 + 50e-6 * (39 * 0.05e6 + 150))) < 1.0


def test_says_why_it_has_not_converged() -> None:
    model = ClockModel(TICK_HZ)
    assert model.estimate().reason == "no ping samples"
    _synthetic(model, random.Random(2), 4, offset_us=0.0, drift_ppm=0.0)
    assert "only 4 usable" in model.estimate().reason
    _synthetic(model, random.Random(2), 12, offset_us=0.0, drift_ppm=0.0, rate_hz=20.0)
    estimate = model.estimate()
    assert not estimate.converged and "span" in estimate.reason


def test_reset_forgets_samples() -> None:
    model = ClockModel(TICK_HZ)
    _synthetic(model, random.Random(3), 50, offset_us=0.0, drift_ppm=0.0)
    model.reset()
    assert model.estimate().n_samples == 0


def test_converges_against_simulated_mcu_with_drift_and_jitter() -> None:
    config = SimMcuConfig(drift_ppm=200.0, usb_latency_us=200.0, usb_jitter_us=150.0, seed=21)
    with SimMcu(config) as sim:
        link = open_link(sim.port)
        model = ClockModel(link.info.capabilities.tick_hz)
        started = time.monotonic()
        converged_after_s = None
        errors = []
        try:
            while time.monotonic() - started < 5.0:
                sample = link.ping()
                model.add_sample(sample.host_send_ns, sample.host_recv_ns, sample.device_ticks)
                estimate = model.estimate()
                if estimate.converged:
                    now_ns = time.monotonic_ns()
                    error = abs(model.estimate(now_ns).offset_us - sim.true_offset_us(now_ns))
                    errors.append((error, model.estimate(now_ns).uncertainty_us))
                    if converged_after_s is None:
                        converged_after_s = time.monotonic() - started
                time.sleep(0.02)
        finally:
            link.close()
    assert converged_after_s is not None and converged_after_s < 5.0
    assert len(errors) > 20
    assert all(error < uncertainty for error, uncertainty in errors), errors[-5:]
    # The drift is measured: within its uncertainty, which is at most half the 200 ppm (it
    # grows with the host's load: 37 to 83 ppm from 3 s of pings on a busy 2-core machine).
    assert abs(estimate.drift_ppm - 200.0) < max(estimate.drift_uncertainty_ppm, 5.0) < 100.0


def test_a_tick_rate_of_zero_is_refused() -> None:
    with pytest.raises(ValueError, match="positive tick rate"):
        ClockModel(0)
