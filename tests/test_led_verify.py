"""The LED verification sees the GS side: a calibration whose GS latency is off fails it.

The verification (``verify_timing``, also run after every LED sweep) fires a short LED pulse
centred on the predicted start and end of the GS exposure window: a wrong GS latency moves
the true window under the pulse, and the GS frame's brightness, against that of a pulse
fully inside the window, shows by how much. The RS band alone cannot: the anchor delay
subtracts exactly the GS latency that the mid-exposure pulse adds back.
"""

from __future__ import annotations

from rig.daemon.control import request
from tests.support import ActivityWatch

PANEL = [  # a static rig looking at an LED diffuser panel that fills both views
    "sim.trajectory.kind=static",
    "sim.scene.led.centre_m=[0.0, 0.0, 1.0]",
    "sim.scene.led.radius_m=3.0",
]
TRUE_GS_LATENCY_US = 41.0


def _verify(sim_rig_factory, calibration_gs_latency_us: float, seen: list | None = None) -> dict:
    """The daemon's verify_timing reply; ``seen`` gets rig status's activity meanwhile."""
    truth = [*PANEL, f"sim.gs.trigger_latency_us={TRUE_GS_LATENCY_US}"]
    calibration = [*PANEL, f"sim.gs.trigger_latency_us={calibration_gs_latency_us}"]
    rig = sim_rig_factory(*truth, calibration_overrides=tuple(calibration))
    if seen is None:
        return request(rig.socket_path, "verify_timing", timeout_s=120.0, pulse_us=200.0)
    with ActivityWatch(rig.socket_path) as watch:
        reply = request(rig.socket_path, "verify_timing", timeout_s=120.0, pulse_us=200.0)
    seen.extend(watch.seen)
    seen.append(request(rig.socket_path, "status", timeout_s=10.0)["activity"])
    return reply


def test_right_gs_latency_passes(sim_rig_factory) -> None:
    seen: list = []
    reply = _verify(sim_rig_factory, TRUE_GS_LATENCY_US, seen)
    # rig status showed the run while it held the MCU, and nothing once it ended.
    running = [a for a in seen if a]
    assert running and {a["what"] for a in running} == {"timing verification"}
    assert "verifying" in {a["step"] for a in running}
    assert seen[-1] is None
    assert reply["verify_gs_ok"] is True
    assert abs(reply["verify_gs_latency_error_us"]) < 4.0
    assert abs(reply["verify_gs_exposure_error_us"]) < 4.0
    assert abs(reply["verify_measured_row"] - reply["verify_anchor_row"]) < 0.5
    assert reply["verify_gs_plateau_dn"] > 10.0


def test_gs_latency_wrong_by_20_us_fails(sim_rig_factory) -> None:
    reply = _verify(sim_rig_factory, TRUE_GS_LATENCY_US + 20.0)
    assert reply["verify_gs_ok"] is False
    # The calibration puts the window 20 us later than it is: the start pulse sees 60 %.
    assert abs(reply["verify_gs_latency_error_us"] - 20.0) < 4.0
    assert abs(reply["verify_gs_start_fraction"] - 0.6) < 0.02
    # The RS band is where it should be: only the GS measurement catches this.
    assert abs(reply["verify_measured_row"] - reply["verify_anchor_row"]) < 0.5


# -- a run whose frames of one pulse were all lost is run again ---------------------------


def _fake_runs(ports, lost_pulse_in_first_run: int | None, runs_seen: list):
    """A stand-in for ``led_sweep._collect``: frames at their exact exposure times, the RS
    lit on the mid-exposure pulse, the GS bright in proportion to what it saw; in the first
    run every GS frame of ``lost_pulse_in_first_run`` is lost (counted as lost)."""
    from types import SimpleNamespace

    import numpy as np

    from rig.backends.base import Frame
    from rig.engine import led_sweep

    context = ports.context
    timing = context.calibration.timing
    tick_us = 1e6 / ports.sync.info.capabilities.tick_hz
    rs, gs = context.rs_sensor, context.gs_sensor
    brightness = {led_sweep.MID: 100, led_sweep.WINDOW_START: 50, led_sweep.WINDOW_END: 50}

    def collect(_ports, schedule, count: int):
        first = not runs_seen
        runs_seen.append(schedule)
        period_us = schedule.rs_period_ticks * tick_us
        gs_latency_us = schedule.gs_offsets_ticks[0] * tick_us + timing.gs_latency_us
        frames, lost = [], 0
        for f in range(count):
            pulse = f % 3
            image = np.zeros((rs.height, rs.width), np.uint8)
            if pulse == led_sweep.MID:
                image[rs.height // 2 - 5 : rs.height // 2 + 6] = 200
            host_ns = round((f * period_us + timing.rs_latency_us) * 1000)
            frames.append(("rs", Frame(image, f, host_ns, host_ns, 1e3, rs)))
            if first and pulse == lost_pulse_in_first_run:
                lost += 1
                continue
            image = np.full((gs.height, gs.width), brightness[pulse], np.uint8)
            host_ns = round((f * period_us + gs_latency_us) * 1000)
            frames.append(("gs", Frame(image, f, host_ns, host_ns, 1e3, gs)))
        return SimpleNamespace(start_ticks=0, frames=frames, lost=lost)

    return collect


def _dark(ports):
    import numpy as np

    rs, gs = ports.context.rs_sensor, ports.context.gs_sensor
    return {"rs": np.zeros((rs.height, rs.width)), "gs": np.zeros((gs.height, gs.width))}


def test_a_pulse_whose_gs_frames_were_all_lost_is_verified_again(tmp_path, monkeypatch) -> None:
    from rig.engine import led_sweep
    from rig.engine.progress import Progress
    from rig.testing.fake_rig import fake_rig_ports

    ports, _ = fake_rig_ports(tmp_path)
    runs: list = []
    monkeypatch.setattr(led_sweep, "_collect", _fake_runs(ports, led_sweep.WINDOW_END, runs))
    progress = Progress("timing verification")
    timing = ports.context.calibration.timing
    verification = led_sweep.verify_timing(ports, timing, 1000.0, 200.0, _dark(ports), progress)
    assert len(runs) == 2  # the first run had no frame of the window-end pulse
    assert verification.gs_end_fraction == 0.5 and verification.gs_start_fraction == 0.5
    assert abs(verification.measured_row - (ports.context.rs_sensor.height - 1) / 2) < 1.0
    assert progress.snapshot().step == f"verifying again (2/{led_sweep.VERIFY_ATTEMPTS})"


def test_a_pulse_lost_in_every_run_says_the_host_is_too_busy(tmp_path, monkeypatch) -> None:
    import pytest

    from calibration.led_timing import TimingCalibrationError
    from rig.engine import led_sweep
    from rig.testing.fake_rig import fake_rig_ports

    ports, _ = fake_rig_ports(tmp_path)
    runs: list = []
    first_run = _fake_runs(ports, led_sweep.WINDOW_START, runs)

    def always_lost(*args):
        runs.clear()  # every run is a "first" one: the pulse is lost each time
        return first_run(*args)

    monkeypatch.setattr(led_sweep, "_collect", always_lost)
    timing = ports.context.calibration.timing
    with pytest.raises(TimingCalibrationError) as raised:
        led_sweep.verify_timing(ports, timing, 1000.0, 200.0, _dark(ports))
    message = str(raised.value)
    assert "no GS frame of the window start pulse in 3 runs" in message
    assert "host_behind" in message and "run the calibration again" in message
