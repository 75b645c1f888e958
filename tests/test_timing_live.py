"""`rig calibrate timing --live` on the simulated rig, with truth the calibration lacks."""

from __future__ import annotations

import json

from calibration.model import RigCalibration
from tests.support import REPO, rig_daemon, run_rig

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


def _calibrate(tmp_path, socket) -> object:
    return run_rig(
        "calibrate",
        "timing",
        "--live",
        "--json",
        "--socket",
        str(socket),
        "--config",
        str(REPO / "configs/sim.toml"),
        "--set",
        f'rig.calibration="{tmp_path / "calibration.json"}"',
        timeout=300,
    )


def test_timing_recovers_values_the_calibration_did_not_have(tmp_path) -> None:
    # The calibration in force has the default timing (40 us, 60 us, 25 us); the rig has other.
    with rig_daemon(tmp_path, *PANEL, *TRUTH, calibration_overrides=tuple(PANEL)) as (sock, _, _):
        result = _calibrate(tmp_path, sock)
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
    report = tmp_path / "reports" / fit["calibration_id"]
    assert (report / "rs_fit.png").stat().st_size > 0 and (report / "gs_trapezoid.png").exists()


def test_led_never_seen_writes_no_calibration(tmp_path) -> None:
    hidden = ["sim.trajectory.kind=static", "sim.scene.led.centre_m=[0.0, 0.0, -5.0]"]
    with rig_daemon(tmp_path, *hidden) as (sock, _, _):
        result = _calibrate(tmp_path, sock)
    assert result.returncode != 0
    assert "LED" in result.stderr and "in view" in result.stderr
    assert sorted(p.name for p in tmp_path.glob("*.json")) == ["calibration.json"]
