"""`rig calibrate timing --live` on the simulated rig, with truth the calibration lacks."""

from __future__ import annotations

import json

import pytest

from calibration.model import RigCalibration
from rig.testing.sim_rig import SimRig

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
    sim_rig = sim_rig_factory(*PANEL, *TRUTH, calibration_overrides=tuple(PANEL))
    result = _calibrate(sim_rig)
    assert result.returncode == 0, result.stdout + result.stderr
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
