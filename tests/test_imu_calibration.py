"""The IMU calibration's estimator (calibration/imu.py), the camera's rotation between two
images (calibration/frame_rotation.py) and the intervals a session's frames make
(capture_sessions/imu_calibration.py), on synthetic data with a known answer."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.frame_rotation import frame_rotation
from calibration.imu import (
    CameraIntervals,
    GyroAttitude,
    GyroSamples,
    ImuCalibrationError,
    calibrate_imu,
)
from calibration.model import CameraIntrinsics
from calibration.registration import OutputCrop
from calibration.rotations import rotation_angle_deg, rotation_from_rotvec
from capture_sessions.imu_calibration import MAX_ANGLE_DEG, interval_frames

RS_FROM_IMU = rotation_from_rotvec(np.deg2rad([[3.0, -2.0, 90.0]]))[0]
OFFSET_US = 2_300.0
BIAS_RAD_S = np.array([0.004, -0.002, 0.003])
GYRO_RATE_HZ = 400.0
FRAME_PERIOD_US = 33_333.0
RATE_SCALE_RAD_S = (1.0, 1.5, 0.8)  # the camera's peak rate about x, y, z


def _body_rate(time_us: np.ndarray, scale: tuple[float, float, float]) -> np.ndarray:
    """The camera's angular velocity (N, 3) rad/s in its own axes: sinusoids per axis."""
    t_s = time_us[:, None] * 1e-6
    return np.asarray(scale) * np.sin(2 * np.pi * np.array([1.1, 1.7, 2.3]) * t_s + [0.3, 1.2, 2.0])


def _session(
    duration_s: float = 12.0,
    scale: tuple[float, float, float] = RATE_SCALE_RAD_S,
    noise_deg: float = 0.02,
) -> tuple[CameraIntervals, GyroSamples]:
    """Camera intervals between frames (each frame to the next, and to the one 0.5 s on)
    with ``noise_deg`` of rotation noise, and the gyro (offset, bias, noise) that saw them."""
    rng = np.random.default_rng(0)
    fine_us = np.arange(0.0, duration_s * 1e6, 100.0)  # the truth, finely integrated
    steps = rotation_from_rotvec(_body_rate(fine_us, scale) * 100e-6)
    attitude = np.empty((len(fine_us), 3, 3))
    attitude[0] = np.eye(3)
    for k in range(1, len(fine_us)):
        attitude[k] = attitude[k - 1] @ steps[k - 1]
    frames = np.arange(200_000.0, duration_s * 1e6 - 200_000.0, FRAME_PERIOD_US)
    index = np.searchsorted(fine_us, frames)
    pairs = [(i, i + 1) for i in range(len(frames) - 1)]
    pairs += [(i, i + 15) for i in range(len(frames) - 15)]
    first, second = np.array(pairs).T
    relative = np.transpose(attitude[index[first]], (0, 2, 1)) @ attitude[index[second]]
    noise = rotation_from_rotvec(rng.normal(scale=np.deg2rad(noise_deg), size=(len(pairs), 3)))
    camera = CameraIntervals(frames[first], frames[second], relative @ noise)
    gyro_us = np.arange(0.0, duration_s * 1e6, 1e6 / GYRO_RATE_HZ)
    # the IMU sees the camera's rate in its own axes, and stamps it OFFSET_US late
    rate_imu = _body_rate(gyro_us, scale) @ RS_FROM_IMU
    measured = rate_imu + BIAS_RAD_S + rng.normal(scale=0.005, size=rate_imu.shape)
    return camera, GyroSamples(gyro_us + OFFSET_US, measured)


def test_the_rotation_offset_and_bias_are_recovered() -> None:
    camera, gyro = _session()
    fit = calibrate_imu(camera, gyro)
    assert rotation_angle_deg((fit.rs_from_imu.T @ RS_FROM_IMU)[None])[0] < 0.05
    assert abs(fit.time_offset_us - OFFSET_US) < 20.0
    np.testing.assert_allclose(fit.gyro_bias_rad_s, BIAS_RAD_S, atol=2e-4)
    assert fit.speed_correlation > 0.99 and fit.intervals_dropped < 0.05 * len(camera)
    # the uncertainties are of the size of the errors
    assert 0.0 < fit.time_offset_uncertainty_us < 20.0
    assert 0.0 < fit.rotation_uncertainty_deg < 0.05


def test_a_few_poor_image_matches_are_left_out() -> None:
    camera, gyro = _session()
    spoiled = camera.rotation.copy()
    spoiled[::25] = spoiled[::25] @ rotation_from_rotvec(np.deg2rad([[2.0, 0.0, 0.0]]))[0]
    fit = calibrate_imu(CameraIntervals(camera.start_us, camera.end_us, spoiled), gyro)
    assert fit.intervals_dropped >= len(spoiled[::25])
    assert rotation_angle_deg((fit.rs_from_imu.T @ RS_FROM_IMU)[None])[0] < 0.05
    assert abs(fit.time_offset_us - OFFSET_US) < 20.0


def test_turning_about_one_axis_only_is_refused_naming_the_rate_and_what_to_record() -> None:
    camera, gyro = _session(scale=(0.0, 1.5, 0.0))
    with pytest.raises(ImuCalibrationError, match=r"turned at 0\.\d deg/s RMS about its "
                       r"least-turned axis \(needs 10;.*all three axes"):  # fmt: skip
        calibrate_imu(camera, gyro)


def test_too_few_intervals_is_refused_naming_the_count() -> None:
    camera, gyro = _session()
    keep = np.arange(len(camera)) < 20
    with pytest.raises(ImuCalibrationError, match=r"^20 intervals .*needs 30.*longer session"):
        calibrate_imu(camera.subset(keep), gyro)


def test_no_gyro_samples_is_refused() -> None:
    camera, _ = _session(duration_s=3.0)
    empty = GyroSamples(np.zeros(0), np.zeros((0, 3)))
    with pytest.raises(ImuCalibrationError, match=r"^0 gyroscope samples: .*IMU"):
        calibrate_imu(camera, empty)


def test_intervals_the_gyro_does_not_cover_are_not_used() -> None:
    camera, gyro = _session()
    lost = (gyro.time_us > 4e6) & (gyro.time_us < 5e6)  # a second of lost reports
    fit = calibrate_imu(camera, GyroSamples(gyro.time_us[~lost], gyro.rate_rad_s[~lost]))
    assert fit.intervals_used + fit.intervals_dropped < len(camera)
    assert abs(fit.time_offset_us - OFFSET_US) < 20.0


def _textured(seed: int, size: int) -> np.ndarray:
    """A grey image with texture at several scales."""
    rng = np.random.default_rng(0)
    image = np.zeros((size, size), np.float32)
    for cells in (8, 24, 64):
        noise = rng.uniform(0, 1, (cells, cells)).astype(np.float32)
        image += cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    return cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def test_the_rotation_between_two_views_of_a_distant_scene_is_measured() -> None:
    camera_matrix = np.array([[400.0, 0.0, 199.5], [0.0, 400.0, 199.5], [0.0, 0.0, 1.0]])
    scene = _textured(1, 800)  # seen by a camera of twice the focal length, far away
    scene_matrix = np.array([[800.0, 0.0, 399.5], [0.0, 800.0, 399.5], [0.0, 0.0, 1.0]])
    attitude = rotation_from_rotvec(np.deg2rad([[1.5, -2.5, 4.0]]))[0]

    def view(rotation: np.ndarray) -> np.ndarray:
        # camera pixel -> ray in the first camera's axes -> scene pixel
        to_scene = scene_matrix @ rotation @ np.linalg.inv(camera_matrix)
        flags = cv2.WARP_INVERSE_MAP | cv2.INTER_CUBIC
        return cv2.warpPerspective(scene, to_scene, (400, 400), flags=flags)

    measured = frame_rotation(view(np.eye(3)), view(attitude), camera_matrix)
    assert measured is not None and measured.inliers > 100
    assert rotation_angle_deg((measured.rotation.T @ attitude)[None])[0] < 0.02
    blank = np.full((400, 400), 128, np.uint8)
    assert frame_rotation(blank, blank, camera_matrix) is None


def test_the_output_camera_matrix_projects_as_the_crop_maps() -> None:
    rs = CameraIntrinsics(640, 400, 500.0, 505.0, 321.5, 198.0)
    crop = OutputCrop(120.0, 0.0, 400.0, 400.0, 300, 300)
    k_out = crop.camera_matrix(rs)
    rays = np.array([[0.1, -0.2, 1.0], [-0.3, 0.25, 1.0]])
    rs_px = (rays @ rs.camera_matrix.T)[:, :2]
    out_px = (rays @ k_out.T)[:, :2]
    np.testing.assert_allclose(crop.output_to_rs(out_px), rs_px, atol=1e-9)


def test_intervals_pair_each_frame_with_its_next_ones_and_the_least_turned_later_one() -> None:
    # the camera swings 30 deg either way about z once a second; frames every 50 ms
    gyro_us = np.arange(0.0, 4e6, 2500.0)
    rate = np.zeros((len(gyro_us), 3))
    rate[:, 2] = np.deg2rad(30.0) * 2 * np.pi * np.cos(2 * np.pi * gyro_us * 1e-6)
    attitude = GyroAttitude(GyroSamples(gyro_us, rate), np.zeros(3))
    frames_us = np.arange(200_000.0, 3_000_000.0, 50_000.0)
    pairs = interval_frames(frames_us, attitude)
    first, second = np.array(pairs).T
    angles = rotation_angle_deg(attitude.between(frames_us[first], frames_us[second]))
    assert angles.max() <= MAX_ANGLE_DEG  # frames turned further apart share too little
    lags = second - first
    assert {1, 2, 3} <= set(lags[frames_us[second] - frames_us[first] < 300_000.0])
    # a second later the camera is back where it was: that frame is each one's long partner
    long = lags == 20
    assert set(first[long]) == set(np.flatnonzero(frames_us + 1e6 < frames_us[-1] + 1.0))
    assert angles[long].max() < 0.5
