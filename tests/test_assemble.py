"""Assembling calibration records from fits (calibration.assemble), without the CLI."""

from __future__ import annotations

import datetime
from pathlib import Path

import numpy as np
import pytest

from calibration.assemble import (
    camera_defaults,
    intrinsics_for,
    intrinsics_record,
    rig_calibration,
    timing_calibration,
    verify_error_rows,
)
from calibration.charuco import BoardSpec
from calibration.homography import DistanceGroup, HomographyResult, PairReport
from calibration.intrinsics import IntrinsicsResult, ViewReport
from calibration.model import CameraIntrinsics, RigCalibration, TimingCalibration
from calibration.store import CalibrationStore, IntrinsicsCalibration, StoreError

NOW = datetime.datetime(2026, 3, 4, 5, 6, 7, 891000, tzinfo=datetime.UTC)
BOARD = BoardSpec(11, 8, 60.0, 45.0, "DICT_5X5_250")
RS = CameraIntrinsics(640, 400, 500.0, 500.0, 320.0, 200.0, serial="rs-1", sensor_mode="IMX A")
GS = CameraIntrinsics(640, 400, 505.0, 504.0, 331.0, 190.0, serial="gs-1", sensor_mode="OV B")
TIMING = TimingCalibration(40.0, 12.0, 7.0, 400, line_time_uncertainty_us=0.01)
IN_FORCE = RigCalibration(
    calibration_id="sim-truth-20260101T000000Z",
    created_utc="2026-01-01T00:00:00.000+00:00",
    method="simulator truth",
    rs=RS,
    gs=GS,
    homography_gs_to_rs=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    timing=TIMING,
    residuals={"homography_rms_px": 0.0},
)


def _intrinsics_result(camera: str, intrinsics: CameraIntrinsics) -> IntrinsicsResult:
    residuals = np.array([[0.3, 0.4], [0.0, -0.1]])
    return IntrinsicsResult(
        camera=camera,
        intrinsics=intrinsics,
        rms_px=0.25,
        views=(ViewReport("v1.png", 2), ViewReport("v2.png", 0, rejected="no board")),
        coverage_cells=((2, 0), (0, 0)),
        missing_poses=("board in the top-left corner",),
        detections={},
        residuals_px={"v1.png": residuals},
    )


def _homography_result() -> HomographyResult:
    h = np.array([[1.01, 0.002, -3.5], [0.001, 0.99, 2.25], [1e-6, 2e-6, 1.0]])
    points = np.zeros((4, 2))
    return HomographyResult(
        homography_gs_to_rs=h,
        rms_px=0.123456,
        max_px=0.4,
        inlier_share=0.97,
        pairs=(PairReport("p1.png", 4, rms_px=0.12, distance_mm=1000.0),),
        distance_groups=(DistanceGroup(1000.0, 1, 0.12, 0.3, ("p1.png",)),),
        baseline_mm=None,
        undistorted=(True, False),
        hints=(),
        detections={},
        points={"p1.png": (points, points)},
    )


def _store_with(tmp_path: Path, *records: IntrinsicsCalibration) -> CalibrationStore:
    store = CalibrationStore(tmp_path / "store")
    for record in records:
        store.save(record)
    return store


def _record(store: CalibrationStore, camera: str, intrinsics: CameraIntrinsics, when):
    return intrinsics_record(
        store, _intrinsics_result(camera, intrinsics), BOARD, rig_name="r", software_version="v",
        now=when,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("in_force", "size", "expected"),
    [
        (IN_FORCE, (640, 400), ("rs-1", "IMX A")),  # same size: as in force
        (IN_FORCE, (1280, 800), ("", "IMX378 1280x800")),  # other mode: named from the config
        (None, (640, 400), ("", "IMX378 640x400")),
    ],
)
def test_camera_defaults(in_force, size, expected) -> None:
    assert camera_defaults(in_force, "rs", "IMX378", *size) == expected


def test_camera_defaults_without_a_sensor_name_is_the_size() -> None:
    assert camera_defaults(None, "gs", "", 640, 400) == ("", "640x400")


def test_intrinsics_record_keeps_the_fit_under_a_fresh_id(tmp_path: Path) -> None:
    store = _store_with(tmp_path)
    result = _intrinsics_result("gs", GS)
    record = intrinsics_record(
        store, result, BOARD, rig_name="bench rig", software_version="9.9", now=NOW
    )
    assert record.calibration_id == "gs-intrinsics-20260304T050607Z"
    assert record.created_utc == "2026-03-04T05:06:07.891+00:00"
    assert (record.camera, record.intrinsics) == ("gs", GS)
    assert record.residuals == result.summary()
    assert record.board == BOARD.as_dict()
    assert (record.rig_name, record.software_version) == ("bench rig", "9.9")
    store.save(record)
    second = intrinsics_record(store, result, BOARD, rig_name="", software_version="", now=NOW)
    assert second.calibration_id == "gs-intrinsics-20260304T050607Z-2"


def test_intrinsics_for_takes_the_newest_of_the_camera(tmp_path: Path) -> None:
    store = _store_with(tmp_path)
    older = _record(store, "rs", RS, NOW)
    store.save(older)
    store.save(_record(store, "gs", GS, NOW + datetime.timedelta(seconds=1)))
    newer = _record(store, "rs", RS, NOW + datetime.timedelta(seconds=2))
    store.save(newer)
    assert intrinsics_for(store, "rs", None, RS).calibration_id == newer.calibration_id
    assert intrinsics_for(store, "rs", older.calibration_id, RS).calibration_id == (
        older.calibration_id
    )
    assert intrinsics_for(_store_with(tmp_path / "empty"), "rs", None, RS) is None


def test_intrinsics_for_refuses_another_camera_or_sensor_mode(tmp_path: Path) -> None:
    store = _store_with(tmp_path)
    gs = _record(store, "gs", GS, NOW)
    store.save(gs)
    with pytest.raises(StoreError, match="is not a RS intrinsics calibration"):
        intrinsics_for(store, "rs", gs.calibration_id, RS)
    other_mode = CameraIntrinsics(1280, 800, 1000.0, 1000.0, 640.0, 400.0, serial="gs-1")
    with pytest.raises(StoreError, match="image size 640x400 instead of 1280x800"):
        intrinsics_for(store, "gs", None, other_mode)


def test_rig_calibration_combines_intrinsics_homography_and_the_timing_in_force(
    tmp_path: Path,
) -> None:
    store = _store_with(tmp_path)
    rs_fit = CameraIntrinsics(640, 400, 498.0, 499.0, 321.0, 201.0, (0.1, 0, 0, 0, 0), "rs-1")
    rs_record = _record(store, "rs", rs_fit, NOW)
    result = _homography_result()
    calibration = rig_calibration(
        store, IN_FORCE, result, BOARD, rs_record, None, image_shape=(400, 640),
        rig_name="bench rig", software_version="9.9", now=NOW,
    )  # fmt: skip
    assert calibration.calibration_id == "rig-20260304T050607Z"
    assert calibration.rs == rs_fit
    # No GS intrinsics: a distortion-free pinhole of the image, the in-force camera's identity.
    assert calibration.gs == CameraIntrinsics(
        640, 400, 640.0, 640.0, 319.5, 199.5, serial="gs-1", sensor_mode="OV B"
    )
    assert np.array_equal(calibration.homography, result.homography_gs_to_rs)
    assert all(type(v) is float for row in calibration.homography_gs_to_rs for v in row)
    assert calibration.timing == TIMING
    assert calibration.residuals["homography_rms_px"] == round(result.rms_px, 4)
    assert calibration.residuals["homography_max_px"] == result.max_px
    assert "pairs" not in calibration.residuals and "rms_px" not in calibration.residuals
    assert calibration.residuals["distance_groups"][0]["parallax_px"] == 0.3
    assert calibration.sources == {
        "rs_intrinsics": rs_record.calibration_id,
        "gs_intrinsics": None,
        "timing": IN_FORCE.calibration_id,
    }
    assert (calibration.rig_name, calibration.software_version) == ("bench rig", "9.9")
    assert calibration.board == BOARD.as_dict()


def test_timing_calibration_replaces_only_the_timing(tmp_path: Path) -> None:
    fit = {
        "line_time_us": 18.7,
        "rs_latency_us": 30.5,
        "gs_latency_us": 9.25,
        "rows_read_out": 1080,
        "line_time_uncertainty_us": 0.002,
        "rs_latency_uncertainty_us": 0.4,
        "gs_latency_uncertainty_us": 0.3,
        "rs_residual_rms_rows": 0.05,
        "gs_exposure_us": 998.0,
        "verify_anchor_row": 540.0,
        "verify_measured_row": 540.25,
        "cameras": {"rs": {"serial": "rs-1", "sensor_mode": "IMX378 1920x1080"}},
    }
    store = _store_with(tmp_path)
    calibration = timing_calibration(store, IN_FORCE, fit, NOW)
    assert calibration.calibration_id == "rig-20260304T050607Z"  # named for what it holds
    assert calibration.created_utc == "2026-03-04T05:06:07+00:00"
    assert calibration.method == "simulator truth; timing: LED sweep"
    assert calibration.timing == TimingCalibration(18.7, 30.5, 9.25, 1080, 0.002, 0.4, 0.3)
    assert (calibration.rs, calibration.gs) == (IN_FORCE.rs, IN_FORCE.gs)
    assert calibration.homography_gs_to_rs == IN_FORCE.homography_gs_to_rs
    assert verify_error_rows(fit) == 0.25
    assert calibration.residuals == {
        "homography_rms_px": 0.0,
        "timing_rs_residual_rows": 0.05,
        "timing_gs_exposure_us": 998.0,
        "timing_verify_error_rows": 0.25,
    }
    assert calibration.parts["timing"]["cameras"] == fit["cameras"]
    assert calibration.parts["timing"]["calibration_id"] == calibration.calibration_id
