"""Registration maps from a calibration: distortion model, row mapping, pixel alignment."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from calibration.distortion import (
    distort_normalised,
    distort_pixels,
    normalised_to_pixels,
    pixels_to_normalised,
    undistort_pixels,
    undistort_to_normalised,
)
from calibration.model import RigCalibration
from calibration.registration import OutputCrop, RsLensRows, build_maps, centred_square_crop
from rig.backends.sim.render import render_gs, render_rs
from rig.backends.sim.rig import SimRig, SimRigConfig, truth_calibration
from strictdata import ConfigError


@pytest.fixture(scope="module")
def static_rig() -> SimRig:
    config = SimRigConfig.from_dict(
        {
            "trajectory": {"kind": "static"},
            "rs": {"noise_sigma_dn": 0.0},
            "gs": {"noise_sigma_dn": 0.0},
        }
    )
    return SimRig(config)


def test_distortion_matches_opencv(static_rig: SimRig) -> None:
    cal = truth_calibration(static_rig.config)
    rng = np.random.default_rng(0)
    points = rng.uniform([0, 0], [640, 400], size=(200, 2))
    k, dist = cal.rs.camera_matrix, np.array(cal.rs.dist)
    raw = distort_pixels(k, dist, points)
    homogeneous = cv2.undistortPoints(points.reshape(-1, 1, 2), k, None)  # to normalised
    projected, _ = cv2.projectPoints(
        np.column_stack([homogeneous.reshape(-1, 2), np.ones(200)]),
        np.zeros(3),
        np.zeros(3),
        k,
        dist,
    )
    np.testing.assert_allclose(raw, projected.reshape(-1, 2), atol=1e-9)
    # The inversion converges: exact to 1e-8 px, and where OpenCV's iteration agrees with it.
    np.testing.assert_allclose(undistort_pixels(k, dist, raw), points, atol=1e-8)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    by_opencv = cv2.undistortPoints(raw.reshape(-1, 1, 2), k, dist, None, None, k, criteria)
    np.testing.assert_allclose(undistort_pixels(k, dist, raw), by_opencv.reshape(-1, 2), atol=1e-6)


def test_distortion_coordinate_kinds(static_rig: SimRig) -> None:
    gs = truth_calibration(static_rig.config).gs
    k = gs.camera_matrix
    raw = np.array([[0.0, 0.0], [639.0, 399.0], [100.0, 300.0]])
    normalised = undistort_to_normalised(k, gs.dist, raw)
    np.testing.assert_allclose(
        normalised_to_pixels(k, normalised), undistort_pixels(k, gs.dist, raw)
    )
    np.testing.assert_allclose(
        distort_normalised(gs.dist, normalised), pixels_to_normalised(k, raw)
    )
    # Fewer coefficients are zeros; more than the model has are refused.
    np.testing.assert_array_equal(
        distort_normalised(gs.dist[:2], normalised),
        distort_normalised((*gs.dist[:2], 0.0, 0.0, 0.0), normalised),
    )
    with pytest.raises(ValueError, match="5 coefficients"):
        distort_normalised((*gs.dist, 0.1), normalised)


def test_crop_mapping_round_trip() -> None:
    crop = centred_square_crop(640, 400, 300)
    assert (crop.x_px, crop.width_px) == (120, 400)
    xy = np.array([[0.0, 0.0], [299.0, 299.0], [149.5, 10.0]])
    np.testing.assert_allclose(crop.rs_to_output(crop.output_to_rs(xy)), xy, atol=1e-12)
    # Pixel centres: output pixel 0 covers crop pixels -0.5 .. 0.833, centred at 0.1667.
    np.testing.assert_allclose(
        crop.output_to_rs([[0, 0]]), [[120 + 0.5 * 400 / 300 - 0.5, 0.5 * 400 / 300 - 0.5]]
    )


def test_lens_rows_invert(static_rig: SimRig) -> None:
    lens = RsLensRows(truth_calibration(static_rig.config).rs)
    for row in (0.0, 57.25, 199.5, 399.0):
        assert lens.to_undistorted_row(lens.to_raw_row(row)) == pytest.approx(row, abs=1e-8)
    # Barrel distortion pulls edge rows towards the centre in the raw image.
    assert lens.to_raw_row(0.0) > 0.0 and lens.to_raw_row(399.0) < 399.0
    assert lens.to_raw_row(199.5) == pytest.approx(199.5, abs=0.01)


def test_registered_gs_aligns_with_rs_on_static_scene(static_rig: SimRig) -> None:
    """Through the true calibration the mirrored, distorted GS view lands on the RS view."""
    rig = static_rig
    rs = render_rs(rig.world.scene, rig.world.trajectory, rig.rs_camera.camera, 0.0, 40.0, 2000.0)
    gs = render_gs(rig.world.scene, rig.world.trajectory, rig.gs_camera.camera, 0.0, 1000.0)
    maps = build_maps(truth_calibration(rig.config), OutputCrop(60, 40, 520, 320, 520, 320))
    rs_out, gs_out = maps.register(rs, gs)
    rs_luma = cv2.cvtColor(rs_out, cv2.COLOR_RGB2GRAY).astype(float)
    error = np.abs(rs_luma - gs_out.astype(float))[10:-10, 10:-10]
    assert np.median(error) < 2.0
    # A one-pixel shift of the map is clearly worse: the test can tell alignment apart.
    shifted = cv2.remap(gs, maps.gs_map + np.float32([1.0, 0.0]), None, cv2.INTER_LINEAR)
    assert np.median(np.abs(rs_luma - shifted.astype(float))[10:-10, 10:-10]) > np.median(error) + 1
    # Without undoing the mirror the images do not match at all.
    mirrored = cv2.flip(gs_out, 1).astype(float)
    assert np.median(np.abs(rs_luma - mirrored)[10:-10, 10:-10]) > 5 * np.median(error)


def test_calibration_file_round_trip_and_errors(tmp_path, static_rig: SimRig) -> None:
    cal = truth_calibration(static_rig.config, software_version="0.1.0")
    path = cal.save(tmp_path / "cal.json")
    assert RigCalibration.load(path) == cal
    with pytest.raises(FileExistsError, match="never overwritten"):
        cal.save(path)
    data = json.loads(path.read_text())
    data["schema_version"] = 99
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match="schema version 99"):
        RigCalibration.load(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        RigCalibration.load(tmp_path / "missing.json")
