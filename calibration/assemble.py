"""Assembling calibration records from fits: intrinsics, the rig calibration, new timing,
the IMU.

``rig calibrate`` fits and then stores; this module turns a fit into the record the store
keeps. A rig calibration combines both cameras' intrinsics, the GS->RS homography and the
timing (and IMU) of the calibration in force; a timing calibration replaces the timing of
the one the daemon runs with; an IMU calibration adds the IMU to the one in force. On a new
rig the calibration in force may be missing or partial: each function then adds its part
to what there is (:func:`with_intrinsics` adds one camera's intrinsics), and ``parts``
records when and on which cameras each part was made (:mod:`calibration.parts`). Ids are
fresh ids of the store the record is meant for.
"""

from __future__ import annotations

import datetime
from dataclasses import replace
from typing import Any

from calibration.charuco import BoardSpec
from calibration.homography import HomographyResult
from calibration.imu import ImuFit
from calibration.intrinsics import IntrinsicsResult
from calibration.model import CameraIntrinsics, ImuCalibration, RigCalibration, TimingCalibration
from calibration.parts import CameraIdentity, part_record, recorded_part
from calibration.store import (
    CalibrationStore,
    IntrinsicsCalibration,
    StoreError,
    check_same_camera,
)


def camera_defaults(
    in_force: RigCalibration | None, camera: str, sensor: str, width_px: int, height_px: int
) -> tuple[str, str]:
    """Serial and sensor mode for new intrinsics of ``camera`` ("rs" or "gs").

    As in the calibration in force when its image size matches; otherwise no serial and
    the mode named after ``sensor`` (the config's sensor name) and the image size.
    """
    intr = getattr(in_force, camera) if in_force is not None else None
    if intr is not None and (intr.width_px, intr.height_px) == (width_px, height_px):
        return intr.serial, intr.sensor_mode
    return "", f"{sensor} {width_px}x{height_px}".strip()


def intrinsics_record(
    store: CalibrationStore,
    result: IntrinsicsResult,
    board: BoardSpec,
    *,
    rig_name: str,
    software_version: str,
    now: datetime.datetime,
) -> IntrinsicsCalibration:
    """The intrinsics calibration of a fit, with a fresh id of ``store``."""
    return IntrinsicsCalibration(
        calibration_id=store.new_id(f"{result.camera}-intrinsics", now),
        created_utc=now.isoformat(timespec="milliseconds"),
        camera=result.camera,
        intrinsics=result.intrinsics,
        board=board.as_dict(),
        residuals=result.summary(),
        rig_name=rig_name,
        software_version=software_version,
    )


def intrinsics_for(
    store: CalibrationStore,
    camera: str,
    calibration_id: str | None,
    expected: CameraIntrinsics | None,
) -> IntrinsicsCalibration | None:
    """The intrinsics record to undistort ``camera`` with: ``calibration_id`` or the newest.

    None if ``calibration_id`` is None and the store has no intrinsics of ``camera``.
    StoreError if the record is of another kind or camera, or was made for other cameras
    than ``expected`` (the intrinsics of the calibration in force; None: not checked).
    """
    if calibration_id is None:
        record = store.newest_intrinsics(camera)
        if record is None:
            return None
    else:
        record = store.load(calibration_id)
        if not isinstance(record, IntrinsicsCalibration) or record.camera != camera:
            raise StoreError(
                f"{calibration_id} is not a {camera.upper()} intrinsics calibration "
                "(see rig calibrate list)"
            )
    if expected is not None:
        check_same_camera(
            expected, record.intrinsics, f"{camera.upper()} intrinsics {record.calibration_id}"
        )
    return record


def _intrinsics_part(record: IntrinsicsCalibration) -> dict[str, Any]:
    return part_record(
        record.calibration_id,
        record.created_utc,
        {record.camera: CameraIdentity.of(record.intrinsics)},
    )


def _carried_parts(base: RigCalibration | None, names: tuple[str, ...]) -> dict[str, Any]:
    """The part records of ``base`` for the parts it has among ``names``."""
    if base is None:
        return {}
    return {name: recorded_part(base, name) for name in names if base.part(name) is not None}


def with_intrinsics(
    store: CalibrationStore,
    base: RigCalibration | None,
    record: IntrinsicsCalibration,
    *,
    rig_name: str,
    software_version: str,
    now: datetime.datetime,
) -> RigCalibration:
    """``base`` (None: nothing yet) with the intrinsics of ``record``'s camera.

    A homography of ``base`` fitted with other intrinsics of that camera no longer holds:
    it is left out (calibrate it again).
    """
    camera = record.camera
    if base is None:
        base = RigCalibration("", "", "", None, None, None, None, rig_name=rig_name)
    homography = base.homography_gs_to_rs
    if homography is not None and base.sources.get(f"{camera}_intrinsics") != record.calibration_id:
        homography = None
    kept = tuple(
        name
        for name in ("rs_intrinsics", "gs_intrinsics", "homography", "timing", "imu")
        if name != f"{camera}_intrinsics" and (name != "homography" or homography is not None)
    )
    return replace(
        base,
        calibration_id=store.new_id("rig", now),
        created_utc=now.isoformat(timespec="milliseconds"),
        method=f"{camera} intrinsics added" if not base.method else base.method,
        rs=record.intrinsics if camera == "rs" else base.rs,
        gs=record.intrinsics if camera == "gs" else base.gs,
        homography_gs_to_rs=homography,
        software_version=software_version,
        rig_name=rig_name,
        sources={**base.sources, f"{camera}_intrinsics": record.calibration_id},
        parts={**_carried_parts(base, kept), f"{camera}_intrinsics": _intrinsics_part(record)},
    )


def rig_calibration(
    store: CalibrationStore,
    in_force: RigCalibration | None,
    result: HomographyResult,
    board: BoardSpec,
    rs_record: IntrinsicsCalibration | None,
    gs_record: IntrinsicsCalibration | None,
    *,
    image_shape: tuple[int, int],
    rig_name: str,
    software_version: str,
    now: datetime.datetime,
) -> RigCalibration:
    """The new rig calibration: intrinsics + homography + the timing in force (if any).

    A camera without intrinsics record gets an undistorted pinhole of the image size
    (``image_shape`` is (height, width)): its homography was fitted on raw pixels.
    """
    height, width = image_shape

    def camera(
        record: IntrinsicsCalibration | None, force: CameraIntrinsics | None
    ) -> CameraIntrinsics:
        if record is not None:
            return record.intrinsics
        focal = float(max(width, height))
        return CameraIntrinsics(
            width, height, focal, focal, (width - 1) / 2, (height - 1) / 2,
            serial=force.serial if force else "", sensor_mode=force.sensor_mode if force else "",
        )  # fmt: skip

    summary = result.summary()
    calibration_id = store.new_id("rig", now)
    created_utc = now.isoformat(timespec="milliseconds")
    rs = camera(rs_record, in_force.rs if in_force else None)
    gs = camera(gs_record, in_force.gs if in_force else None)
    parts = {
        **_carried_parts(in_force, ("timing", "imu")),
        **{
            f"{record.camera}_intrinsics": _intrinsics_part(record)
            for record in (rs_record, gs_record)
            if record is not None
        },
        "homography": part_record(
            calibration_id,
            created_utc,
            {"rs": CameraIdentity.of(rs), "gs": CameraIdentity.of(gs)},
        ),
    }
    return RigCalibration(
        calibration_id=calibration_id,
        created_utc=created_utc,
        method="charuco homography (RANSAC)",
        rs=rs,
        gs=gs,
        homography_gs_to_rs=tuple(
            tuple(float(v) for v in row) for row in summary.pop("homography_gs_to_rs")
        ),
        timing=in_force.timing if in_force else None,
        imu=in_force.imu if in_force else None,
        software_version=software_version,
        residuals={
            "homography_rms_px": summary["rms_px"],
            "homography_max_px": summary["max_px"],
            **{k: v for k, v in summary.items() if k not in ("rms_px", "max_px", "pairs")},
        },
        rig_name=rig_name,
        board=board.as_dict(),
        sources={
            "rs_intrinsics": rs_record.calibration_id if rs_record else None,
            "gs_intrinsics": gs_record.calibration_id if gs_record else None,
            "timing": in_force.calibration_id if in_force and in_force.timing else None,
        },
        parts=parts,
    )


def timing_calibration(
    store: CalibrationStore,
    base: RigCalibration | None,
    fit: dict[str, Any],
    now: datetime.datetime,
) -> RigCalibration:
    """``base`` (None: nothing yet) with the timing of an LED-sweep ``fit``.

    ``fit`` is the daemon's calibrate_timing reply. The residuals keep the sweep's RS
    residual, the GS exposure it measured and the verification error (LED lit row minus
    commanded anchor row).
    """
    if base is None:
        base = RigCalibration("", "", "", None, None, None, None)
    timing = TimingCalibration(
        line_time_us=fit["line_time_us"],
        rs_latency_us=fit["rs_latency_us"],
        gs_latency_us=fit["gs_latency_us"],
        rows_read_out=fit["rows_read_out"],
        line_time_uncertainty_us=fit["line_time_uncertainty_us"],
        rs_latency_uncertainty_us=fit["rs_latency_uncertainty_us"],
        gs_latency_uncertainty_us=fit["gs_latency_uncertainty_us"],
    )
    calibration_id = store.new_id("rig", now)  # a rig calibration, whatever part was added
    created_utc = now.isoformat(timespec="seconds")
    cameras = {
        name: CameraIdentity(identity["serial"], identity["sensor_mode"])
        for name, identity in fit["cameras"].items()
    }
    return replace(
        base,
        calibration_id=calibration_id,
        created_utc=created_utc,
        method=f"{base.method}; timing: LED sweep" if base.method else "timing: LED sweep",
        timing=timing,
        parts={
            **_carried_parts(base, ("rs_intrinsics", "gs_intrinsics", "homography", "imu")),
            "timing": part_record(calibration_id, created_utc, cameras),
        },
        residuals={
            **base.residuals,
            "timing_rs_residual_rows": fit["rs_residual_rms_rows"],
            "timing_gs_exposure_us": fit["gs_exposure_us"],
            "timing_verify_error_rows": verify_error_rows(fit),
        },
    )


def verify_error_rows(fit: dict[str, Any]) -> float:
    """LED lit row minus the commanded anchor row in an LED-sweep ``fit``, rows."""
    return fit["verify_measured_row"] - fit["verify_anchor_row"]


def imu_calibration(
    store: CalibrationStore,
    base: RigCalibration,
    fit: ImuFit,
    *,
    imu_name: str,
    session_id: str,
    now: datetime.datetime,
) -> RigCalibration:
    """``base`` (the calibration in force) with the IMU of ``fit``, made from ``session_id``.

    The residuals keep what the fit left and over how many intervals; ``sources`` names
    the session.
    """
    calibration_id = store.new_id("rig", now)
    created_utc = now.isoformat(timespec="seconds")
    imu = ImuCalibration(
        rs_from_imu=tuple(tuple(float(v) for v in row) for row in fit.rs_from_imu),
        time_offset_us=fit.time_offset_us,
        gyro_bias_rad_s=tuple(float(v) for v in fit.gyro_bias_rad_s),
        rotation_uncertainty_deg=fit.rotation_uncertainty_deg,
        time_offset_uncertainty_us=fit.time_offset_uncertainty_us,
        gyro_bias_uncertainty_rad_s=fit.gyro_bias_uncertainty_rad_s,
        imu_name=imu_name,
    )
    rs = CameraIdentity.of(base.rs) if base.rs is not None else CameraIdentity("", "")
    summary = fit.summary()
    return replace(
        base,
        calibration_id=calibration_id,
        created_utc=created_utc,
        method=f"{base.method}; imu: GS frames against the gyroscope",
        imu=imu,
        sources={**base.sources, "imu_session": session_id},
        parts={
            **_carried_parts(base, ("rs_intrinsics", "gs_intrinsics", "homography", "timing")),
            "imu": part_record(calibration_id, created_utc, {"rs": rs}),
        },
        residuals={
            **base.residuals,
            "imu_residual_rms_deg": summary["residual_rms_deg"],
            "imu_intervals_used": summary["intervals_used"],
            "imu_speed_correlation": summary["speed_correlation"],
        },
    )
