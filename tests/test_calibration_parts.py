"""Partial calibrations of a new rig: parts, what is missing, staleness, nominal values."""

from __future__ import annotations

import datetime
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from calibration.assemble import imu_calibration, with_intrinsics
from calibration.imu import ImuFit
from calibration.model import CameraIntrinsics, RigCalibration, TimingCalibration
from calibration.nominal import nominal_homography, nominal_timing, working_calibration
from calibration.parts import (
    CameraIdentity,
    IncompleteCalibrationError,
    missing_message,
    part_status,
    require_complete,
)
from calibration.store import CalibrationStore, IntrinsicsCalibration, load_calibration
from strictdata import ConfigError

NOW = datetime.datetime(2026, 3, 4, 5, 6, 7, tzinfo=datetime.UTC)
RS = CameraIntrinsics(640, 400, 500.0, 500.0, 319.5, 199.5, serial="rs-1", sensor_mode="A 640x400")
GS = CameraIntrinsics(640, 400, 510.0, 510.0, 320.0, 200.0, serial="gs-1", sensor_mode="B 640x400")
CAMERAS = {"rs": CameraIdentity("rs-1", "A 640x400"), "gs": CameraIdentity("gs-1", "B 640x400")}


def _intrinsics_record(camera: str, intr: CameraIntrinsics, calibration_id: str):
    return IntrinsicsCalibration(calibration_id, "2026-03-04T04:06:07+00:00", camera, intr)


def test_a_partial_calibration_round_trips_and_names_what_it_lacks(tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path)
    record = _intrinsics_record("rs", RS, "rs-intrinsics-1")
    partial = with_intrinsics(store, None, record, rig_name="r", software_version="1", now=NOW)
    store.save(partial)
    store.use(partial.calibration_id)
    loaded = store.in_force()
    assert loaded == partial and loaded.missing_parts() == ["gs_intrinsics", "homography", "timing"]
    message = missing_message(loaded)
    assert "no GS intrinsics (rig calibrate intrinsics --camera gs --live" in message
    assert "rig calibrate timing --live" in message and "RS intrinsics" not in message
    with pytest.raises(IncompleteCalibrationError, match="a session needs a complete"):
        require_complete(loaded, "a session")
    assert "no calibration in force" in missing_message(None)


def test_part_status_reports_age_and_a_changed_sensor_mode_as_stale(tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path)
    partial = with_intrinsics(
        store, None, _intrinsics_record("rs", RS, "rs-intrinsics-1"),
        rig_name="r", software_version="1", now=NOW,
    )  # fmt: skip
    rows = {row["part"]: row for row in part_status(partial, CAMERAS, NOW)}
    assert rows["rs_intrinsics"]["present"] and rows["rs_intrinsics"]["age_s"] == 3600.0
    assert rows["rs_intrinsics"]["calibration_id"] == "rs-intrinsics-1"
    assert rows["rs_intrinsics"]["stale"] == ""
    assert not rows["timing"]["present"] and rows["timing"]["command"].endswith("--live")
    other_mode = {**CAMERAS, "rs": CameraIdentity("rs-1", "A 1280x800")}
    stale = part_status(partial, other_mode, NOW)[0]["stale"]
    assert "sensor mode 'A 1280x800', made in 'A 640x400'" in stale
    other_camera = {**CAMERAS, "rs": CameraIdentity("rs-2", "A 640x400")}
    assert "camera 'rs-2', made on 'rs-1'" in part_status(partial, other_camera, NOW)[0]["stale"]


def test_new_intrinsics_drop_a_homography_fitted_with_the_old_ones(tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path)
    base = RigCalibration(
        "rig-1", "2026-03-04T00:00:00+00:00", "charuco", RS, GS,
        ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), None,
        sources={"rs_intrinsics": "rs-intrinsics-1", "gs_intrinsics": "gs-intrinsics-1"},
    )  # fmt: skip
    same = with_intrinsics(
        store, base, _intrinsics_record("gs", GS, "gs-intrinsics-1"),
        rig_name="r", software_version="1", now=NOW,
    )  # fmt: skip
    assert same.homography_gs_to_rs == base.homography_gs_to_rs
    newer = with_intrinsics(
        store, base, _intrinsics_record("gs", replace(GS, fx_px=512.0), "gs-intrinsics-2"),
        rig_name="r", software_version="1", now=NOW,
    )  # fmt: skip
    assert newer.homography_gs_to_rs is None and newer.gs.fx_px == 512.0
    assert newer.missing_parts() == ["homography", "timing"] and newer.rs == RS


def test_the_nominal_timing_spans_every_line_time_that_fits_the_frame() -> None:
    timing = nominal_timing(rows_read_out=400, fps=30.0, rs_exposure_us=2000.0)
    readout_us = timing.rs_latency_us + 399 * timing.line_time_us + 2000.0
    assert readout_us < 1e6 / 30.0  # a sweep planned on it fits the frame period
    assert timing.line_time_us > 1.5 * 40.0  # well beyond the usual 10-40 us


def test_the_working_calibration_fills_only_the_missing_parts() -> None:
    timing = TimingCalibration(40.0, 60.0, 25.0, 400)
    partial = RigCalibration("rig-1", "", "charuco", RS, None, None, timing)
    nominal_gs = CameraIntrinsics(640, 400, 640.0, 640.0, 319.5, 199.5)
    working = working_calibration(partial, RS, nominal_gs, nominal_timing(400, 30.0, 2000.0))
    assert working.missing_parts() == [] and working.calibration_id == "rig-1"
    assert (working.rs, working.gs, working.timing) == (RS, nominal_gs, timing)
    assert working.homography_gs_to_rs == nominal_homography(640)
    bare = working_calibration(None, RS, nominal_gs, timing)
    assert bare.calibration_id == "uncalibrated" and bare.missing_parts() == []


def _imu_fit() -> ImuFit:
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    return ImuFit(
        turn, 1500.0, np.array([0.002, -0.001, 0.0015]), 0.05, 20.0, 2e-4, 0.03, 0.999, 60, 4,
        (70.0, 40.0, 20.0),
    )  # fmt: skip


def test_the_imu_is_an_optional_part_added_to_the_calibration_in_force(tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path)
    timing = TimingCalibration(40.0, 60.0, 25.0, 400)
    base = RigCalibration(
        "rig-1", "2026-03-04T00:00:00+00:00", "charuco", RS, GS,
        ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), timing,
    )  # fmt: skip
    rows = {row["part"]: row for row in part_status(base, CAMERAS, NOW)}
    assert not rows["imu"]["present"] and rows["imu"]["optional"]
    assert rows["imu"]["command"].startswith("rig calibrate imu SESSION")
    assert base.missing_parts() == [] and missing_message(base) == ""  # complete without it
    with_imu = imu_calibration(store, base, _imu_fit(), imu_name="sim-imu", session_id="s-1",
                               now=NOW)  # fmt: skip
    store.save(with_imu)
    loaded = load_calibration(store.path_of(with_imu.calibration_id))
    assert loaded == with_imu and loaded.imu.time_offset_us == 1500.0
    assert loaded.imu.imu_name == "sim-imu" and loaded.sources["imu_session"] == "s-1"
    assert loaded.timing == timing and loaded.rs == RS
    rows = {row["part"]: row for row in part_status(loaded, CAMERAS, NOW)}
    assert rows["imu"]["present"] and rows["imu"]["calibration_id"] == with_imu.calibration_id
    assert (
        "with the IMU"
        in {e.calibration_id: e for e in store.entries()}[with_imu.calibration_id].summary
    )
    # a later calibration of another part keeps the IMU
    again = with_intrinsics(store, loaded, _intrinsics_record("rs", RS, "rs-intrinsics-2"),
                            rig_name="r", software_version="1", now=NOW)  # fmt: skip
    assert again.imu == loaded.imu and "imu" in again.parts


def test_an_imu_part_that_is_not_a_rotation_is_refused_where_it_is_loaded(tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path)
    base = RigCalibration("rig-1", "2026-03-04T00:00:00+00:00", "charuco", RS, GS, None, None)
    data = imu_calibration(store, base, _imu_fit(), imu_name="", session_id="s", now=NOW).as_dict()
    data["imu"]["rs_from_imu"][2][2] = -1.0  # a reflection
    with pytest.raises(ConfigError, match=r"imu: rs_from_imu is not a rotation.*rig calibrate imu"):
        RigCalibration.from_data(data)
