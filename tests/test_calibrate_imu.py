"""``rig calibrate imu`` on the simulated rig: a session turning the rig, against the truth."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from calibration.rotations import rotation_angle_deg, rotation_from_rotvec
from rig.testing.cli import run_rig
from rig.testing.sim_rig import SIM_CONFIG, SimRig

# The IMU stamps its samples 1.5 ms late; the rig is turned about the camera (hand-held
# rates, a centimetre of translation), as docs/calibration.md asks. At 15 fps the simulated
# cameras keep up on a loaded test machine; the largest output image measures best.
TRUTH = (
    "sim.imu.timestamp_delay_us=1500",
    "sim.trajectory.speed_peak_m_s=[0.01,0.01,0.01]",
)
RIG_SETTINGS = ("capture.fps=15", "capture.output_size=400")
ROTATION_TOLERANCE_DEG = 0.5  # issue 20
OFFSET_TOLERANCE_US = 100.0  # issue 20
BIAS_TOLERANCE_RAD_S = 1e-3  # docs/calibration.md, The IMU: a 10 s session


def _truth() -> dict:
    sets = [item for override in TRUTH for item in ("--set", override)]
    result = run_rig("sim", "truth", "--json", "--config", str(SIM_CONFIG), *sets)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)["imu"]


def _refused(rig: SimRig, session: Path) -> str:
    """What ``rig calibrate imu SESSION`` printed, which must exit 2 and write nothing."""
    before = {path.name for path in rig.calibration_path.parent.glob("*.json")}
    result = rig.rig("calibrate", "imu", str(session), *rig.config_options)
    assert result.returncode == 2, result.stdout + result.stderr
    assert {path.name for path in rig.calibration_path.parent.glob("*.json")} == before
    return result.stderr


@pytest.mark.sim_rig(*TRUTH, *RIG_SETTINGS)
def test_rig_calibrate_imu_recovers_the_rotation_offset_and_bias(sim_rig: SimRig) -> None:
    # 60 pairs: 4 s of capture, longer on a loaded machine whose renderer drops frames
    session = sim_rig.record("--scene", "imu-calibration", "--pairs", "60")
    result = sim_rig.rig("calibrate", "imu", str(session), *sim_rig.config_options, "--json")
    assert result.returncode == 0, result.stdout + result.stderr
    fit = json.loads(result.stdout)
    truth = _truth()
    true_rotation = rotation_from_rotvec(np.deg2rad([truth["rotation_deg"]]))[0]
    rotation_error_deg = rotation_angle_deg((np.array(fit["rs_from_imu"]).T @ true_rotation)[None])
    offset_error_us = fit["time_offset_us"] - truth["timestamp_delay_us"]
    bias_error = np.array(fit["gyro_bias_rad_s"]) - truth["gyro_bias_rad_s"]
    print(
        f"rotation error {rotation_error_deg[0]:.3f} deg, offset error {offset_error_us:+.1f} us, "
        f"bias error {bias_error.round(5).tolist()} rad/s over {fit['intervals_used']} intervals"
    )
    assert rotation_error_deg[0] < ROTATION_TOLERANCE_DEG
    assert abs(offset_error_us) < OFFSET_TOLERANCE_US
    assert np.abs(bias_error).max() < BIAS_TOLERANCE_RAD_S
    shown = sim_rig.rig("calibrate", "show", fit["calibration_id"], *sim_rig.config_options,
                        "--json")  # fmt: skip
    stored = json.loads(shown.stdout)
    assert stored["imu"]["time_offset_us"] == pytest.approx(fit["time_offset_us"], abs=0.01)
    assert stored["imu"]["imu_name"] == "sim-imu" and "imu" in stored["parts"]
    assert stored["sources"]["imu_session"] == session.name


def test_a_session_without_imu_samples_is_refused_and_nothing_is_saved(sim_rig_factory) -> None:
    rig = sim_rig_factory("sim.imu.present=false")
    session = rig.record("--scene", "no-imu", "--pairs", "5")
    message = _refused(rig, session)
    assert "has no gyroscope samples on the MCU clock: record it on a rig whose board" in message


def test_a_session_of_a_few_frames_is_refused_naming_the_count(sim_rig: SimRig) -> None:
    assert "reports, not calibrated (rig calibrate imu)" in sim_rig.rig("status").stdout
    session = sim_rig.record("--scene", "short", "--pairs", "12")  # the IMU placed at the end
    message = _refused(sim_rig, session)
    assert "has 12 GS frames (needs 40 and more): record a longer session" in message


def test_a_session_panning_only_is_refused_naming_the_rate_about_the_other_axes(
    sim_rig_factory,
) -> None:
    rig = sim_rig_factory(
        "sim.trajectory.kind=constant", "sim.trajectory.angular_velocity_deg_s=[0,5,0]",
        *RIG_SETTINGS,
    )  # fmt: skip
    session = rig.record("--scene", "pan", "--pairs", "45")
    message = _refused(rig, session)
    # about 0 deg/s, as the images measure it (1 deg/s and more on a loaded host)
    least = re.search(r"the camera turned at ([0-9.]+) deg/s RMS about its least-turned axis "
                      r"\(needs 10", message)  # fmt: skip
    assert least is not None and float(least.group(1)) < 5.0, message
    assert "about all three axes (pan, tilt and roll" in message
