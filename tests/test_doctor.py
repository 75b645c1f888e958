"""``rig doctor`` on the simulated rig: it passes on a healthy rig and names each wiring fault.

The doctor looks for the LED by comparing lit and dark frames, so the rig stands still
(``sim.trajectory.kind=static``), as it would on the bench.
"""

from __future__ import annotations

import json

import pytest

from rig.backends.sim.cameras import SimGsConfig
from rig.testing.sim_rig import SimRig

# A still rig (the LED check compares lit and dark frames) with the mono simulated GS: probe A
# triggers the GS at twice the capture rate, which the colour GS renderer cannot do in real
# time on a 2-core machine (the GS is then late, not miswired). The simulator renders every
# frame however late a loaded host makes it (no skipped triggers: a real camera does not skip
# them); the doctor waits for such a backlog.
STILL = (
    "sim.trajectory.kind=static",
    "sim.gs.colour=false",
    "sim.rs.max_render_lag_us=0",
    "sim.gs.max_render_lag_us=0",
)
CHECKS = [
    "mcu", "rs_camera", "gs_camera", "rs_follows_fsin", "gs_follows_trigger",
    "lines_not_swapped", "strobes_wired", "led_in_view", "drops_and_throughput",
    "timing_calibration",
]  # fmt: skip


def _doctor(rig: SimRig) -> tuple[int, dict]:
    result = rig.rig("doctor", "--json", timeout=180)
    assert result.stdout, result.stderr
    return result.returncode, json.loads(result.stdout)


def _failed(report: dict) -> dict[str, dict]:
    return {check["name"]: check for check in report["checks"] if not check["ok"]}


def test_doctor_passes_on_a_healthy_rig(sim_rig_factory) -> None:
    code, report = _doctor(sim_rig_factory(*STILL))
    assert _failed(report) == {}
    assert report["ok"] and code == 0
    assert [check["name"] for check in report["checks"]] == CHECKS
    by_name = {check["name"]: check for check in report["checks"]}
    assert by_name["rs_follows_fsin"]["measured"]["frames_after_triggers_stopped"] == 0
    measured = by_name["rs_follows_fsin"]["measured"]
    assert measured["changed_interval_us"] == pytest.approx(measured["changed_period_us"], rel=0.01)
    assert by_name["mcu"]["measured"]["clock_converged"]
    assert all(check["fix"] == "" for check in report["checks"])
    gs = by_name["gs_follows_trigger"]["measured"]
    # The simulated GS's true latency, seen through the clock model within its uncertainty.
    true_latency_us = SimGsConfig().trigger_latency_us
    assert abs(gs["latency_us"] - true_latency_us) <= -gs["plausible_latency_us"][0]


def test_doctor_prints_a_checklist(sim_rig_factory) -> None:
    rig = sim_rig_factory(*STILL, "sim.wiring.strobes_connected=false")
    result = rig.rig("doctor", timeout=180)
    assert result.returncode == 1
    assert "[pass] mcu:" in result.stdout
    assert "[FAIL] strobes_wired:" in result.stdout
    assert "fix: RS: 0 exposure windows on strobe input 0" in result.stdout


@pytest.mark.parametrize(
    ("fault", "check", "fix"),
    [
        ("sim.wiring.rs_fsin_connected=false", "rs_follows_fsin", "the RS free-runs"),
        ("sim.wiring.gs_trigger_connected=false", "gs_follows_trigger", "no GS frames for"),
        ("sim.wiring.triggers_swapped=true", "lines_not_swapped", "the trigger lines are swapped"),
        ("sim.wiring.strobes_connected=false", "strobes_wired", "wire each camera's STROBE"),
        ("sim.scene.led.centre_m=[0.0, 0.0, -5.0]", "led_in_view", "the LED is not seen"),
    ],
)
def test_doctor_names_each_wiring_fault(sim_rig_factory, fault: str, check: str, fix: str) -> None:
    code, report = _doctor(sim_rig_factory(*STILL, fault))
    failed = _failed(report)
    assert code == 1 and not report["ok"]
    assert check in failed and fix in failed[check]["fix"]
    assert {"mcu", "rs_camera", "gs_camera"}.isdisjoint(failed)


def test_doctor_measures_a_latency_the_calibration_does_not_know(sim_rig_factory) -> None:
    rig = sim_rig_factory(*STILL, "sim.rs.trigger_latency_us=2060", calibration_overrides=())
    code, report = _doctor(rig)
    failed = _failed(report)
    assert code == 1 and set(failed) == {"timing_calibration"}, failed
    measured = failed["timing_calibration"]["measured"]
    assert measured["rs"]["offset_us"] == pytest.approx(2000, abs=150)
    assert abs(measured["gs"]["offset_us"]) < 150
    assert "rig calibrate timing" in failed["timing_calibration"]["fix"]


# -- the analysis on synthetic probes ---------------------------------------------------------


def _probe(rs_times_us: list[float], gs_times_us: list[float], period_us: float = 33_333.3):
    import numpy as np

    from firmware_protocol.messages import Channel
    from rig.backends.base import Frame
    from rig.daemon.doctor import Probe
    from tests.test_pairing import SENSOR

    def frames(times: list[float]) -> list[tuple[float, Frame]]:
        image = np.zeros((4, 4), np.uint8)
        return [(t, Frame(image, i, 0, 0, 1000.0, SENSOR)) for i, t in enumerate(times)]

    n = 30
    probe = Probe(period_us, 0.0, n * period_us)
    probe.edges[Channel.RS] = [f * period_us for f in range(n)]
    probe.edges[Channel.GS] = sorted(
        f * period_us + o for f in range(n) for o in (0.25 * period_us, 0.75 * period_us)
    )
    probe.frames = {"rs": frames(rs_times_us), "gs": frames(gs_times_us)}
    return probe


def test_lines_not_swapped_reads_the_rs_interval() -> None:
    from rig.daemon.doctor import gs_follows_trigger, lines_not_swapped

    period = 33_333.3
    healthy = _probe(
        [f * period + 60 for f in range(30)],
        [f * period / 2 + period / 4 + 25 for f in range(60)],
    )
    assert lines_not_swapped(healthy).ok and gs_follows_trigger(healthy, 0, 0.0).ok
    swapped = _probe(
        [f * period / 2 + period / 4 + 60 for f in range(60)], [f * period + 25 for f in range(30)]
    )
    check = lines_not_swapped(swapped)
    assert not check.ok and "the RS follows the GS line" in check.fix
    assert check.measured["rs_interval_us"] == pytest.approx(period / 2, abs=1)
    gs = gs_follows_trigger(swapped, 0, 0.0)
    assert not gs.ok and gs.measured["frames_per_edge"] == pytest.approx(0.5)


def test_a_free_running_rs_keeps_delivering_after_the_stop() -> None:
    from rig.daemon.doctor import rs_follows_fsin

    period = 33_333.3
    free = [f * period * 1.003 + 5_000 for f in range(45)]  # 15 frames past the last edge
    changed = _probe([f * period * 1.003 for f in range(30)], [], period_us=period * 1.25)
    check = rs_follows_fsin(_probe(free, []), changed, 60.0)
    assert not check.ok and "the RS free-runs" in check.fix
    assert check.measured["frames_after_triggers_stopped"] >= 10


def test_frames_the_clock_could_not_place_are_named_not_called_missing() -> None:
    from rig.daemon.doctor import gs_follows_trigger, rs_follows_fsin

    probe = _probe([], [])
    probe.unplaced = {"rs": 44, "gs": 88}
    gs = gs_follows_trigger(probe, 0, 25.0)
    assert not gs.ok and "88 GS frames came but none could be placed" in gs.fix
    rs = rs_follows_fsin(probe, probe, 60.0)
    assert not rs.ok and "44 RS frames came but none could be placed" in rs.fix


def test_the_probe_waits_for_frames_a_loaded_host_delivers_late() -> None:
    """Frames exposed before the stop hold the probe open; a free-running RS's do not."""
    import numpy as np

    from rig.backends.base import Frame
    from rig.daemon.doctor import _collect_backlog
    from rig.engine.bus import CameraFrame, Topic
    from tests.test_pairing import SENSOR

    class Clock:  # host ns is device us x 1000
        def device_us_at(self, host_ns: int) -> float:
            return host_ns / 1000

    def frame(device_us: float) -> tuple[Topic, CameraFrame]:
        image = np.zeros((4, 4), np.uint8)
        return Topic.FRAME, CameraFrame(
            "gs", Frame(image, 0, 0, int(device_us * 1000), 1e3, SENSOR)
        )

    stop_us = 1_000_000.0
    late = [[frame(900_000.0)], [frame(950_000.0)], [], [frame(990_000.0)]]
    drains: list[float] = []

    def drain(timeout_s: float) -> list:
        drains.append(timeout_s)
        return late.pop(0) if late else []

    collected: list = []
    _collect_backlog(drain, collected, Clock(), stop_us)
    assert len(collected) == 2 and len(drains) == 3  # a quiet drain ends it
    free_running = [[frame(stop_us + 33_000 * i)] for i in range(1, 50)]
    collected = []
    _collect_backlog(lambda _s: free_running.pop(0), collected, Clock(), stop_us)
    assert len(collected) == 1 and len(free_running) == 48
