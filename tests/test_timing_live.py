"""`rig calibrate timing --live` on the simulated rig, with truth the calibration lacks."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from calibration.model import RigCalibration
from rig.backends.base import Frame
from rig.cli.calibrate import sweep_announcement
from rig.daemon.control import request
from rig.engine import led_sweep
from rig.engine.led_sweep import sweep_plan
from rig.engine.schedule_run import RunPorts
from rig.testing.fake_rig import fake_rig_ports
from rig.testing.sim_rig import SimRig
from tests.support import ActivityWatch

PANEL = [  # a static rig looking at an LED diffuser panel that fills both views
    "sim.trajectory.kind=static",
    "sim.scene.led.centre_m=[0.0, 0.0, 1.0]",
    "sim.scene.led.radius_m=3.0",
]
TRUTH = [
    "sim.rs.line_time_us=37.3",
    "sim.rs.trigger_latency_us=83.0",
    "sim.gs.trigger_latency_us=41.0",
]


def _calibrate(sim_rig: SimRig) -> object:
    options = sim_rig.config_options
    return sim_rig.rig("calibrate", "timing", "--live", "--json", *options, timeout=300)


def test_timing_recovers_values_the_calibration_did_not_have(sim_rig_factory) -> None:
    # The calibration in force has the default timing (40 us, 60 us, 25 us); the rig has other.
    # The default host queue: a host that falls behind loses frames as host_behind instead of
    # delivering them seconds late (an unbounded queue let the RS train, rendered between runs
    # too, pile up behind a loaded host until a run's frames came after its settle time).
    sim_rig = sim_rig_factory(*PANEL, *TRUTH, calibration_overrides=tuple(PANEL))
    plan = request(sim_rig.socket_path, "timing_plan", pulse_us=200.0)
    with ActivityWatch(sim_rig.socket_path) as watch:
        result = _calibrate(sim_rig)
    assert result.returncode == 0, result.stdout + result.stderr
    # the sweep announced its plan, and its progress followed the plan's runs
    assert f"{plan['runs']} schedule runs" in result.stderr
    assert f"about {plan['expected_s']:.0f} s" in result.stderr
    sweep = watch.of("timing calibration")
    totals = [activity["total"] for activity in sweep]
    assert plan["runs"] in totals and totals == sorted(totals)  # a verification re-run adds one
    done = [activity["done"] for activity in sweep]
    assert done == sorted(done) and len(set(done)) > 1, done  # rising, run by run
    fit = json.loads(result.stdout)
    assert abs(fit["line_time_us"] - 37.3) / 37.3 < 0.002
    assert abs(fit["rs_latency_us"] - 83.0) < 5.0
    assert abs(fit["gs_latency_us"] - 41.0) < 5.0
    assert abs(fit["gs_exposure_us"] - 1000.0) < 10.0  # configs/sim.toml's GS exposure
    assert abs(fit["verify_error_rows"]) < 0.5  # the LED at the GS mid-exposure lit the anchor
    saved = RigCalibration.load(fit["path"])
    assert saved.timing.line_time_us == fit["line_time_us"]
    assert saved.homography_gs_to_rs  # the rest of the calibration carried over
    report = sim_rig.calibration_path.parent / "reports" / fit["calibration_id"]
    assert (report / "rs_fit.png").stat().st_size > 0 and (report / "gs_trapezoid.png").exists()


@pytest.mark.sim_rig("sim.trajectory.kind=static", "sim.scene.led.centre_m=[0.0, 0.0, -5.0]")
def test_led_never_seen_writes_no_calibration(sim_rig) -> None:
    result = _calibrate(sim_rig)
    assert result.returncode != 0
    assert "LED" in result.stderr and "in view" in result.stderr
    store = sim_rig.calibration_path.parent
    assert sorted(p.name for p in store.glob("*.json")) == ["calibration.json"]


class _Delivery:
    """A sweep step's frame collector (3 frames wanted) on a clock the test moves."""

    def __init__(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        self.now_s = 100.0
        monkeypatch.setattr(led_sweep, "time", SimpleNamespace(monotonic=lambda: self.now_s))
        self.ports, _ = fake_rig_ports(tmp_path)
        self.collector = led_sweep._FrameCollector(self.ports, frames=3, period_s=0.01)
        self.collector.started(0, pairer=None)  # type: ignore[arg-type]

    def frame(self, camera: str, sequence: int) -> None:
        sensor = self.ports.context.rs_sensor if camera == "rs" else self.ports.context.gs_sensor
        host_ns = time.monotonic_ns()
        image = np.zeros((4, 4), np.uint8)
        self.collector.on_frame(camera, Frame(image, sequence, host_ns, host_ns, 1e3, sensor))

    def wait(self, fraction_of_quiet: float) -> None:
        self.now_s += fraction_of_quiet * led_sweep.DELIVERY_QUIET_S


def test_a_sweep_step_waits_for_late_frames_but_not_for_dropped_ones(tmp_path, monkeypatch) -> None:
    step = _Delivery(tmp_path, monkeypatch)
    for sequence in range(3):
        step.frame("rs", sequence)
    step.frame("gs", 0)
    assert not step.collector.delivered()  # two GS frames are still on their way
    step.wait(0.9)
    step.frame("gs", 1)  # a late one comes
    step.wait(0.9)
    assert not step.collector.delivered()  # frames are still coming
    step.wait(0.2)
    assert step.collector.delivered()  # none for longer than DELIVERY_QUIET_S: the last was dropped


def test_a_free_running_rs_does_not_keep_the_wait_for_a_dropped_gs_frame(
    tmp_path, monkeypatch
) -> None:
    step = _Delivery(tmp_path, monkeypatch)
    step.frame("gs", 0)
    step.frame("gs", 1)  # the third GS frame was dropped
    for sequence in range(12):  # after the stop the RS free-runs: its frames keep coming
        step.frame("rs", sequence)
        step.wait(0.15)
        assert step.collector.delivered() == (sequence >= 6), sequence  # 1.05 quiet periods


def _with_gs_exposure(ports: RunPorts, exposure_us: float) -> RunPorts:
    config = ports.context.config
    cameras = replace(config.cameras, gs=replace(config.cameras.gs, exposure_us=exposure_us))
    context = replace(ports.context, config=replace(config, cameras=cameras))
    return replace(ports, context=context)


def _announced(plan: led_sweep.SweepPlan, nominal_first: bool) -> str:
    """The announcement of ``plan``, from the fields the daemon's timing_plan sends."""
    return sweep_announcement(
        {
            "runs": len(plan.runs),
            "frames": plan.frames,
            "frame_rate_hz": 1 / plan.period_s,
            "expected_s": plan.expected_s,
            "nominal_first": nominal_first,
        }
    )


def test_the_sweeps_expected_duration_is_its_runs_sum(tmp_path: Path) -> None:
    ports, _ = fake_rig_ports(tmp_path)
    plan = sweep_plan(ports, pulse_us=200.0, nominal_guess=False)
    names = [name for name, _ in plan.runs]
    assert names[0] == "sweep: dark frames" and names[-1] == "verifying"
    period_s = 1 / ports.context.config.capture.fps
    assert plan.period_s == pytest.approx(period_s)
    # each run as long as the collector triggers it, plus the stop and the last frames
    triggered_s = [
        led_sweep._FrameCollector(ports, frames, period_s).duration_s for _, frames in plan.runs
    ]
    assert plan.expected_s == pytest.approx(
        sum(triggered_s) + len(plan.runs) * led_sweep.RUN_OVERHEAD_S
    )
    assert plan.frames == sum(frames for _, frames in plan.runs) > len(plan.runs) * 2
    assert f"{len(plan.runs)} schedule runs" in _announced(plan, False)
    assert f"about {plan.expected_s:.0f} s" in _announced(plan, False)


def test_a_longer_sweep_is_announced_longer(tmp_path: Path) -> None:
    ports, _ = fake_rig_ports(tmp_path)
    plan = sweep_plan(ports, pulse_us=200.0, nominal_guess=False)
    # a first sweep on the nominal timing: more runs, a longer estimate
    first = sweep_plan(ports, pulse_us=200.0, nominal_guess=True)
    assert len(first.runs) > len(plan.runs) and first.expected_s > plan.expected_s
    assert "a first sweep on the nominal timing" in _announced(first, True)
    # a longer GS exposure: more GS delays to sweep, more steps
    wider = sweep_plan(_with_gs_exposure(ports, 3_000.0), pulse_us=200.0, nominal_guess=False)
    assert len(wider.runs) > len(plan.runs) and wider.expected_s > plan.expected_s
