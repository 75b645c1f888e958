"""Ground-truth renderer: RS/GS timing, beam-splitter geometry, optics, LED, determinism."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from calibration.distortion import undistort_pixels
from rig.backends.sim.optics import (
    BeamSplitter,
    Intrinsics,
    pixel_rays,
    project,
    true_homography_gs_to_rs,
)
from rig.backends.sim.render import (
    GS_CAMERA_DEFAULT,
    RS_CAMERA_DEFAULT,
    Camera,
    CameraConfig,
    render_gs,
    render_rs,
    rs_row_times_us,
)
from rig.backends.sim.scene import SceneConfig, scene_from_config
from rig.backends.sim.trajectory import HandheldConfig, trajectory_from_config

LINE_TIME_US = 50.0  # 400 rows -> 20 ms readout
EXPOSURE_US = 2000.0
T0_US = 1_000_000.0
LED_CENTRE_M = (0.55, -0.45, 2.3)
NO_DISTORTION = (0.0, 0.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def scene():
    return scene_from_config(
        {"seed": 3, "charuco": {}, "led": {"centre_m": list(LED_CENTRE_M), "radius_m": 0.08}}
    )


@pytest.fixture(scope="module")
def rs_cam():
    return Camera(dataclasses.replace(RS_CAMERA_DEFAULT, noise_sigma_dn=0.0))


@pytest.fixture(scope="module")
def gs_cam():
    return Camera(dataclasses.replace(GS_CAMERA_DEFAULT, noise_sigma_dn=0.0))


def constant_yaw(deg_s: float = 60.0):
    return trajectory_from_config(
        {"kind": "constant", "angular_velocity_deg_s": [0.0, deg_s, 0.0], "t0_us": T0_US}
    )


def luma(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float64)


@pytest.mark.parametrize("direction", ["top_down", "bottom_up"])
def test_rs_row_is_gs_frame_at_that_row_time(scene, rs_cam, direction):
    traj = constant_yaw()
    rs = render_rs(scene, traj, rs_cam, T0_US, LINE_TIME_US, EXPOSURE_US, direction)
    row_mid_us = rs_row_times_us(400, T0_US, LINE_TIME_US, EXPOSURE_US, direction)
    for row in (0, 1, 133, 200, 317, 399):
        gs = render_gs(scene, traj, rs_cam, row_mid_us[row] - EXPOSURE_US / 2, EXPOSURE_US)
        diff = np.abs(rs[row].astype(int) - gs[row].astype(int))
        assert diff.max() <= 1, (direction, row, diff.max())
        # A neighbouring time must not match: the test can fail.
        other = render_gs(scene, traj, rs_cam, row_mid_us[row] + 3000.0, EXPOSURE_US)
        assert np.abs(rs[row].astype(int) - other[row].astype(int)).mean() > 3.0


def test_row_times_follow_readout_direction():
    top = rs_row_times_us(400, T0_US, LINE_TIME_US, EXPOSURE_US, "top_down")
    bottom = rs_row_times_us(400, T0_US, LINE_TIME_US, EXPOSURE_US, "bottom_up")
    assert top[0] == T0_US + EXPOSURE_US / 2
    assert top[399] == T0_US + 399 * LINE_TIME_US + EXPOSURE_US / 2
    np.testing.assert_array_equal(bottom, top[::-1])


def test_static_rs_equals_gs_exactly(scene, rs_cam):
    traj = trajectory_from_config({"kind": "static"})
    rs = render_rs(scene, traj, rs_cam, T0_US, LINE_TIME_US, EXPOSURE_US, "top_down")
    gs = render_gs(scene, traj, rs_cam, T0_US, EXPOSURE_US)
    np.testing.assert_array_equal(rs, gs)


def row_shifts_px(
    reference: np.ndarray, moving: np.ndarray, inner: slice, iterations: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Per-row shift (dx, dy) with moving(y, x) ~ reference(y - dy, x - dx): 2-D Lucas-Kanade.

    Also returns the weights (squared x gradient of the reference over ``inner`` columns)
    by which the estimate averages a shift that varies along the row.
    """
    ref = cv2.GaussianBlur(reference.astype(np.float32), (0, 0), 1.0)
    mov = cv2.GaussianBlur(moving.astype(np.float32), (0, 0), 1.0)
    height, width = ref.shape
    x = np.arange(width, dtype=np.float32)[None].repeat(height, 0)
    y = np.arange(height, dtype=np.float32)[:, None].repeat(width, 1)
    shift = np.zeros((height, 2))
    for _ in range(iterations):
        warped = cv2.remap(
            ref,
            x - shift[:, :1].astype(np.float32),
            y - shift[:, 1:].astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT,
        )
        gx = (cv2.Sobel(warped, cv2.CV_32F, 1, 0, ksize=3) / 8.0)[:, inner].astype(np.float64)
        gy = (cv2.Sobel(warped, cv2.CV_32F, 0, 1, ksize=3) / 8.0)[:, inner].astype(np.float64)
        r = (mov - warped)[:, inner].astype(np.float64)
        a11, a12, a22 = (gx * gx).sum(1), (gx * gy).sum(1), (gy * gy).sum(1)
        b1, b2 = (r * gx).sum(1), (r * gy).sum(1)
        det = a11 * a22 - a12 * a12
        with np.errstate(divide="ignore", invalid="ignore"):  # border rows: no y gradient
            shift[:, 0] -= (a22 * b1 - a12 * b2) / det
            shift[:, 1] -= (a11 * b2 - a12 * b1) / det
    gx_ref = cv2.Sobel(ref, cv2.CV_64F, 1, 0, ksize=3)[:, inner] / 8.0
    return shift, gx_ref**2


def test_anchor_row_has_zero_displacement_and_it_grows_away(scene):
    cam = Camera(
        CameraConfig(intrinsics=Intrinsics(dist=NO_DISTORTION), noise_sigma_dn=0.0, colour=False)
    )
    omega_deg_s = 60.0
    traj = constant_yaw(omega_deg_s)
    anchor_row = 200
    row_mid_us = rs_row_times_us(400, T0_US, LINE_TIME_US, EXPOSURE_US, "top_down")
    rs = render_rs(scene, traj, cam, T0_US, LINE_TIME_US, EXPOSURE_US, "top_down")
    gs = render_gs(scene, traj, cam, row_mid_us[anchor_row] - EXPOSURE_US / 2, EXPOSURE_US)
    inner = slice(40, 600)
    shifts, weights = row_shifts_px(gs, rs, inner)
    shift = shifts[:, 0]
    # Exact pan flow: x' = tan(atan(x) - theta); LK averages it with gradient weights.
    x = (np.arange(640)[inner] - 319.5) / 500.0
    theta = np.deg2rad(omega_deg_s) * (row_mid_us - row_mid_us[anchor_row]) * 1e-6
    flow_px = 500.0 * (np.tan(np.arctan(x)[None] - theta[:, None]) - x)
    expected = (flow_px * weights).sum(1) / weights.sum(1)
    rows = np.arange(8, 392)
    assert np.median(np.abs(shift - expected)[rows]) < 0.05
    assert abs(shift[anchor_row]) < 0.05
    assert abs(shift[8]) > 5.0 and abs(shift[391]) > 5.0  # ~5.4 px near the ends
    near = np.arange(anchor_row - 12, anchor_row + 13)
    slope, intercept = np.polyfit(near, shift[near], 1)
    assert -intercept / slope == pytest.approx(anchor_row, abs=0.5)  # zero crossing
    assert np.all(np.diff(np.abs(shift[[20, 100, 180]])) < 0)  # grows away from the anchor
    assert np.all(np.diff(np.abs(shift[[220, 300, 380]])) > 0)


def test_projected_points_map_by_true_homography(scene, rs_cam, gs_cam):
    splitter = GS_CAMERA_DEFAULT.beam_splitter
    h = true_homography_gs_to_rs(rs_cam.K, gs_cam.K, splitter)
    assert np.linalg.det(h[:2, :2]) < 0
    corners = scene.charuco_corners_world()  # rig at rest: world = rig frame
    rs_px = project(rs_cam.K, rs_cam.dist, corners)
    gs_px = project(gs_cam.K, gs_cam.dist, corners @ splitter.cam_from_rig().T)
    assert np.all((gs_px > 0) & (gs_px < (640, 400)))
    rs_und = cv2.undistortPoints(rs_px[:, None], rs_cam.K, rs_cam.dist, P=rs_cam.K)[:, 0]
    gs_und = cv2.undistortPoints(gs_px[:, None], gs_cam.K, gs_cam.dist, P=gs_cam.K)[:, 0]
    mapped = cv2.perspectiveTransform(gs_und[:, None], h)[:, 0]
    assert np.max(np.linalg.norm(mapped - rs_und, axis=1)) < 0.1
    # The mirror: moving right in the scene moves left in the GS image.
    assert gs_px[1, 0] < gs_px[0, 0] and rs_px[1, 0] > rs_px[0, 0]


def test_rendered_gs_registers_onto_rs_through_the_homography(scene, rs_cam, gs_cam):
    traj = trajectory_from_config({"kind": "static"})
    rs = luma(render_rs(scene, traj, rs_cam, T0_US, LINE_TIME_US, EXPOSURE_US, "top_down"))
    gs = render_gs(scene, traj, gs_cam, T0_US, EXPOSURE_US).astype(np.float32)
    h_rs_to_gs = np.linalg.inv(
        true_homography_gs_to_rs(rs_cam.K, gs_cam.K, GS_CAMERA_DEFAULT.beam_splitter)
    )
    u, v = np.meshgrid(np.arange(640.0), np.arange(400.0))
    rs_und = undistort_pixels(rs_cam.K, rs_cam.dist, np.stack([u, v], axis=-1))
    gs_und = cv2.perspectiveTransform(rs_und.reshape(-1, 1, 2), h_rs_to_gs).reshape(400, 640, 2)
    gs_norm = (gs_und - gs_cam.K[:2, 2]) / np.diag(gs_cam.K)[:2]
    gs_px = project(gs_cam.K, gs_cam.dist, np.concatenate([gs_norm, np.ones((400, 640, 1))], -1))
    maps = gs_px.astype(np.float32)
    registered = cv2.remap(gs, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR).astype(np.float64)
    crop = (slice(60, 340), slice(80, 560))
    (dx, dy), response = cv2.phaseCorrelate(rs[crop], registered[crop])
    assert abs(dx) < 0.05 and abs(dy) < 0.05 and response > 0.3
    # Without the mirror the registration would be far off: the test can fail.
    flipped = registered[:, ::-1]
    assert np.abs(flipped[crop] - rs[crop]).mean() > 4 * np.abs(registered[crop] - rs[crop]).mean()


def test_charuco_corners_detected_in_both_cameras_agree(scene, rs_cam, gs_cam):
    traj = trajectory_from_config({"kind": "static"})
    rs = cv2.cvtColor(
        render_rs(scene, traj, rs_cam, T0_US, LINE_TIME_US, EXPOSURE_US, "top_down"),
        cv2.COLOR_RGB2GRAY,
    )
    gs = render_gs(scene, traj, gs_cam, T0_US, EXPOSURE_US)
    detector = cv2.aruco.CharucoDetector(scene.charuco_board())
    rs_corners, rs_ids, _, _ = detector.detectBoard(rs)
    gs_corners, gs_ids, _, _ = detector.detectBoard(np.ascontiguousarray(gs[:, ::-1]))
    assert rs_ids is not None and gs_ids is not None and len(rs_ids) > 40
    rs_c = dict(zip(rs_ids.ravel(), rs_corners.reshape(-1, 2), strict=True))
    gs_c = {
        i: (639.0 - x, y)
        for i, (x, y) in zip(gs_ids.ravel(), gs_corners.reshape(-1, 2), strict=True)
    }
    common = sorted(set(rs_c) & set(gs_c))
    rs_px = np.array([rs_c[i] for i in common])
    gs_px = np.array([gs_c[i] for i in common], dtype=np.float64)
    rs_und = cv2.undistortPoints(rs_px[:, None], rs_cam.K, rs_cam.dist, P=rs_cam.K)[:, 0]
    gs_und = cv2.undistortPoints(gs_px[:, None], gs_cam.K, gs_cam.dist, P=gs_cam.K)[:, 0]
    h = true_homography_gs_to_rs(rs_cam.K, gs_cam.K, GS_CAMERA_DEFAULT.beam_splitter)
    error = cv2.perspectiveTransform(gs_und[:, None], h)[:, 0] - rs_und
    # Detection jitter (~0.07 px per camera) dominates; the mapping itself has no bias.
    assert np.median(np.linalg.norm(error, axis=1)) < 0.15
    assert np.all(np.abs(error.mean(axis=0)) < 0.03)
    # The detected RS corners sit where the 3-D corners project.
    truth = project(rs_cam.K, rs_cam.dist, scene.charuco_corners_world()[common])
    assert np.median(np.linalg.norm(truth - rs_px, axis=1)) < 0.1


def test_baseline_gives_parallax_f_b_over_z(rs_cam, gs_cam):
    splitter = BeamSplitter(rotation_deg=(0.3, -0.4, 0.6), baseline_m=(0.05, 0.0, 0.0))
    h = true_homography_gs_to_rs(rs_cam.K, gs_cam.K, splitter)
    for depth_m in (1.5, 5.0):
        points = np.array([[x, y, depth_m] for x in (-0.2, 0.0, 0.2) for y in (-0.1, 0.1)])
        rs_und = project(rs_cam.K, NO_DISTORTION, points)
        gs_cam_pts = (points - splitter.centre_in_rig_m()) @ splitter.cam_from_rig().T
        gs_und = project(gs_cam.K, NO_DISTORTION, gs_cam_pts)
        residual = np.linalg.norm(
            cv2.perspectiveTransform(gs_und[:, None], h)[:, 0] - rs_und, axis=1
        )
        expected = 500.0 * 0.05 / depth_m
        np.testing.assert_allclose(residual, expected, rtol=0.05)


@pytest.mark.parametrize(
    "intrinsics",
    [
        RS_CAMERA_DEFAULT.intrinsics,
        GS_CAMERA_DEFAULT.intrinsics,
        Intrinsics(320, 240, 300.0, 295.0, 161.0, 118.0, (-0.25, 0.08, 1e-3, -1e-3, 0.0)),
    ],
)
def test_pixel_rays_invert_distortion(intrinsics):
    k, dist = intrinsics.K, intrinsics.dist_coeffs
    rays = pixel_rays(k, dist, intrinsics.width_px, intrinsics.height_px)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
    u, v = np.meshgrid(np.arange(intrinsics.width_px), np.arange(intrinsics.height_px))
    px = project(k, dist, rays)
    assert np.max(np.abs(px - np.stack([u, v], axis=-1))) < 1e-3
    some = rays[::37, ::41].reshape(-1, 3)
    cv_px, _ = cv2.projectPoints(some, np.zeros(3), np.zeros(3), k, dist)
    np.testing.assert_allclose(project(k, dist, some), cv_px[:, 0], atol=1e-9)
    rows = pixel_rays(k, dist, intrinsics.width_px, intrinsics.height_px, rows=[0, 7])
    np.testing.assert_array_equal(rows, rays[[0, 7]])


def test_led_integrated_over_each_row_exposure(scene, rs_cam):
    exposure_us = 400.0
    led_px = project(rs_cam.K, rs_cam.dist, np.array(LED_CENTRE_M))
    col, row = (int(round(c)) for c in led_px)
    on_us = T0_US + row * LINE_TIME_US + exposure_us / 2  # row `row` is half lit
    lit = scene.with_led_on_intervals([(on_us, on_us + 1e6)])
    traj = trajectory_from_config({"kind": "static"})
    image = render_rs(lit, traj, rs_cam, T0_US, LINE_TIME_US, exposure_us, "top_down")
    off_dn, on_dn = 0.05 * 255, 0.85 * 255
    ramp_rows = exposure_us / LINE_TIME_US / 2  # rows on either side of the half-lit row
    np.testing.assert_allclose(image[row, col], off_dn + 0.5 * on_dn, atol=1.0)
    np.testing.assert_allclose(image[row - int(ramp_rows) - 2, col], off_dn, atol=1.0)
    np.testing.assert_allclose(image[row + int(ramp_rows) + 2, col], off_dn + on_dn, atol=1.0)
    np.testing.assert_allclose(image[row + 2, col], off_dn + (0.5 + 2 / 8) * on_dn, atol=1.0)
    # The GS sees the trapezoid: half the exposure overlapped -> half brightness.
    gs = render_gs(lit, traj, rs_cam, on_us - exposure_us / 2, exposure_us)
    np.testing.assert_allclose(gs[row, col], off_dn + 0.5 * on_dn, atol=1.0)
    dark = render_rs(scene, traj, rs_cam, T0_US, LINE_TIME_US, exposure_us, "top_down")
    np.testing.assert_allclose(dark[row, col], off_dn, atol=1.0)


def test_led_on_fraction_sums_intervals(scene):
    lit = scene.with_led_on_intervals([(10.0, 20.0), (30.0, 35.0)])
    fraction = lit.led_on_fraction(
        np.array([0.0, 15.0, 25.0, 40.0]), np.array([40.0, 32.0, 30.0, 50.0])
    )
    np.testing.assert_allclose(fraction, [15 / 40, 7 / 17, 0.0, 0.0])


@pytest.mark.parametrize(
    ("motion", "after_us"),
    [
        ({"kind": "handheld", "seed": 5}, 30_000),
        ({"kind": "handheld", "seed": 6}, 30_000),
        # The legged gait's fastest vertical motion, at the panel's lower corner.
        ({"kind": "legged"}, 130_000),
    ],
    ids=["handheld-5", "handheld-6", "legged"],
)
def test_shade_agrees_with_fast_renderer_under_motion(scene, rs_cam, motion, after_us):
    """The fast rasteriser against the reference ray caster, at every pixel of a frame.

    Geometry: each pixel's atlas coordinates within 0.05 texel of the reference (a pixel
    that saw another plane would be off by texels). Pixels: the uint8 atlas (0.5 DN) and
    OpenCV's 1/32-texel interpolation weights keep every value within 2.5 DN of the
    reference's unrounded float intensity.
    """
    traj = trajectory_from_config({**motion, "t0_us": T0_US})
    start_us = T0_US + after_us
    mids = rs_row_times_us(400, start_us, LINE_TIME_US, EXPOSURE_US, "top_down")
    r_wc, c_w = traj.pose_at(mids)
    dirs_world = pixel_rays(rs_cam.K, rs_cam.dist, 640, 400) @ np.swapaxes(r_wc, 1, 2)
    origins = np.repeat(c_w[:, None], 640, axis=1).reshape(-1, 3)
    index, ref_x, ref_y = scene.atlas_coordinates(origins, dirs_world.reshape(-1, 3))
    maps = scene.frame_maps(r_wc, c_w, rs_cam.grid)
    hit = index.reshape(400, 640) > 0
    assert 0.5 < hit.mean() <= 1.0
    np.testing.assert_array_equal(maps.map_x > -1e5, hit)  # misses where the reference misses
    error = np.hypot(maps.map_x - ref_x.reshape(400, 640), maps.map_y - ref_y.reshape(400, 640))
    assert error[hit].max() < 0.05, error[hit].max()
    intensity, depth = scene.shade(origins, dirs_world.reshape(-1, 3))
    image = render_rs(scene, traj, rs_cam, start_us, LINE_TIME_US, EXPOSURE_US, "top_down")
    difference = np.abs(image - intensity.reshape(400, 640, 3) * 255.0)
    assert difference.max() <= 2.5 and difference.mean() < 0.4, difference.max()
    assert np.all(np.isfinite(depth)) and depth.min() > 1.0 and depth.max() < 12.0


def test_fast_renderer_finds_a_sliver_between_its_samples():
    """A plane narrower than the coarse column spacing is still drawn, corner to corner."""
    from rig.backends.sim.planes import Plane
    from rig.backends.sim.scene import Scene

    wall = Plane(
        "wall",
        np.array([0.0, 0.0, 5.0]),
        np.eye(3),
        (8.0, 8.0),
        np.full((8, 8, 3), 0.2, np.float32),
    )
    # Pixels 317-319 at 2 m (f = 500 px), between the coarse samples at 315.5 and 323.5;
    # its corners far above and below the image.
    sliver = Plane(
        "sliver",
        np.array([-0.006, 0.0, 2.0]),
        np.eye(3),
        (0.006, 4.0),
        np.full((8, 8, 3), 0.9, np.float32),
    )
    scene_2 = Scene((wall, sliver), 0.5)
    cam = Camera(
        CameraConfig(intrinsics=Intrinsics(dist=NO_DISTORTION), noise_sigma_dn=0.0, colour=False)
    )
    image = render_gs(scene_2, trajectory_from_config({"kind": "static"}), cam, T0_US, EXPOSURE_US)
    bright_columns = np.flatnonzero(image[200] > 128)
    np.testing.assert_array_equal(bright_columns, [317, 318, 319])
    assert bright_columns.size == 3 and np.all(image[:, bright_columns] > 128)


def test_shade_depth_and_background(scene):
    origins = np.zeros((2, 3))
    dirs = np.array([[0.0, -0.6, 1.0], [0.0, 0.0, -1.0]])  # up-ahead: the wall; behind: none
    _, depth = scene.shade(origins, dirs / np.linalg.norm(dirs, axis=1, keepdims=True))
    assert depth[0] == pytest.approx(np.hypot(5.0, 3.0), rel=1e-6)  # wall at z = 5 m
    intensity, depth = scene.shade(origins[1:], dirs[1:], mono=True)
    assert np.isinf(depth[0]) and intensity[0] == pytest.approx(SceneConfig().background_level)


def test_noise_is_seeded_and_deterministic(scene):
    traj = trajectory_from_config({"kind": "handheld", "seed": 1})
    noisy = Camera(dataclasses.replace(GS_CAMERA_DEFAULT, noise_sigma_dn=3.0))
    a = render_gs(scene, traj, noisy, T0_US, EXPOSURE_US)
    b = render_gs(scene, traj, noisy, T0_US, EXPOSURE_US)
    np.testing.assert_array_equal(a, b)
    other_seed = Camera(dataclasses.replace(GS_CAMERA_DEFAULT, noise_sigma_dn=3.0, seed=9))
    c = render_gs(scene, traj, other_seed, T0_US, EXPOSURE_US)
    assert (a.astype(int) - c.astype(int)).std() == pytest.approx(3.0 * np.sqrt(2), rel=0.1)
    again = scene_from_config(
        {"seed": 3, "charuco": {}, "led": {"centre_m": list(LED_CENTRE_M), "radius_m": 0.08}}
    )
    np.testing.assert_array_equal(render_gs(again, traj, noisy, T0_US, EXPOSURE_US), a)
    different = scene_from_config({"seed": 4})
    assert not np.array_equal(render_gs(different, traj, noisy, T0_US, EXPOSURE_US), a)


def test_motion_blur_subframes_average_the_exposure(scene, rs_cam):
    traj = constant_yaw(200.0)
    sharp = render_gs(scene, traj, rs_cam, T0_US, 8000.0).astype(float)
    blurred = render_gs(scene, traj, rs_cam, T0_US, 8000.0, n_subframes=8).astype(float)
    # ~28 px of pan during the exposure: blur removes high frequencies.
    assert cv2.Laplacian(blurred, cv2.CV_64F).var() < 0.5 * cv2.Laplacian(sharp, cv2.CV_64F).var()


@pytest.mark.parametrize("kind", ["handheld", "legged"])
def test_presets_give_strong_rs_skew(kind):
    traj = trajectory_from_config({"kind": kind})
    starts_us = np.arange(0.0, 2e6, 33_333.0)
    r_first, _ = traj.pose_at(starts_us)
    r_last, _ = traj.pose_at(starts_us + 399 * LINE_TIME_US)
    ahead = np.array([0.0, 0.0, 1.0])  # a far point straight ahead at the first row's time
    world = r_first @ ahead
    seen_later = np.einsum("nji,nj->ni", r_last, world)
    shift_px = np.linalg.norm(500.0 * (seen_later[:, :2] / seen_later[:, 2:]), axis=1)
    assert shift_px.max() > 20.0, shift_px.max()


def test_trajectory_start_pose_and_rotation_validity():
    for kind in ("static", "constant", "handheld", "legged"):
        traj = trajectory_from_config({"kind": kind, "t0_us": 5.0, "start_position_m": [1, 2, 3]})
        r, c = traj.pose_at(np.array([5.0, 1e5, 3.3e6]))
        np.testing.assert_allclose(r[0], np.eye(3), atol=1e-12)
        np.testing.assert_allclose(c[0], [1, 2, 3], atol=1e-12)
        np.testing.assert_allclose(
            r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12
        )
        assert np.allclose(np.linalg.det(r), 1.0) and traj.kind == kind
    r, _ = constant_yaw(90.0).pose_at(T0_US + 1e6)  # one second at 90 deg/s about +y
    np.testing.assert_allclose(r[0], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)


def test_configs_reject_unknown_keys():
    with pytest.raises(ValueError, match="unknown key HandheldConfig.wobble"):
        trajectory_from_config({"kind": "handheld", "wobble": 1})
    with pytest.raises(ValueError, match="'hover'"):
        trajectory_from_config({"kind": "hover"})
    with pytest.raises(ValueError, match="unknown key SceneConfig.charuco.sqaures"):
        scene_from_config({"charuco": {"sqaures": [5, 4]}})
    with pytest.raises(ValueError, match="unknown key CameraConfig.beam_splitter.mirror"):
        CameraConfig.from_dict({"beam_splitter": {"mirror": False}})
    cfg = CameraConfig.from_dict(
        {"intrinsics": {"fx_px": 700.0, "dist": [0, 0, 0, 0, 0]}, "beam_splitter": {}}
    )
    assert cfg.intrinsics.fx_px == 700.0 and cfg.intrinsics.dist == (0, 0, 0, 0, 0)
    assert cfg.beam_splitter == BeamSplitter()
    assert HandheldConfig.from_dict({"band_hz": [1, 2]}).band_hz == (1, 2)


def test_a_large_lit_led_disc_matches_the_reference_everywhere(rs_cam):
    # A disc 250 px across: most of its pixels lie in spans the fast renderer interpolates.
    led = {"centre_m": [0.2, -0.1, 2.0], "radius_m": 0.5, "on_level": 0.6}
    lit = scene_from_config({"seed": 3, "led": led}).with_led_on_intervals([(0.0, 2 * T0_US)])
    traj = trajectory_from_config({"kind": "static"})
    image = render_gs(lit, traj, rs_cam, T0_US, EXPOSURE_US).astype(np.float64)
    dirs = pixel_rays(rs_cam.K, rs_cam.dist, 640, 400).reshape(-1, 3)
    intensity, _ = lit.shade(np.zeros(3), dirs, led_on_fraction=1.0)
    expected = intensity.reshape(400, 640, 3) * 255.0
    index, _, _ = lit.atlas_coordinates(np.zeros(3), dirs)
    on_disc = (index == len(lit.planes)).reshape(400, 640)  # the LED is the last plane
    assert 0.1 < on_disc.mean() < 0.5
    assert np.abs(image - expected).max() <= 2.5
    assert np.all(image[on_disc] > 0.6 * 255)  # lit: its own level plus the LED's
