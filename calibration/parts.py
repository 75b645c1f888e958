"""The parts of a rig calibration: what is there, what is missing, how old, what is stale.

A new rig is calibrated part by part (:data:`calibration.model.PARTS`): each camera's
intrinsics, the GS->RS homography and the timing, each by its own ``rig calibrate``
command; the board's IMU (``rig calibrate imu``) is optional
(:data:`calibration.model.OPTIONAL_PARTS`). :func:`part_record` is what a calibration
keeps about a part (``parts``: when, from which calibration, on which cameras);
:func:`part_status` compares that with the cameras the rig has now: a part made on another
camera (serial) or sensor mode is stale.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass
from typing import Any

from calibration.model import ALL_PARTS, OPTIONAL_PARTS, PARTS, CameraIntrinsics, RigCalibration

SUPPLY_COMMANDS = {
    "rs_intrinsics": "rig calibrate intrinsics --camera rs --live 15",
    "gs_intrinsics": "rig calibrate intrinsics --camera gs --live 15",
    "homography": "rig calibrate homography --live 15",
    "timing": "rig calibrate timing --live",
    "imu": "rig calibrate imu SESSION (a session turning the rig about all three axes)",
}
PART_TITLES = {
    "rs_intrinsics": "RS intrinsics",
    "gs_intrinsics": "GS intrinsics",
    "homography": "GS->RS homography",
    "timing": "RS/GS timing",
    "imu": "IMU to RS camera",
}
# Which cameras a part depends on.
PART_CAMERAS = {
    "rs_intrinsics": ("rs",),
    "gs_intrinsics": ("gs",),
    "homography": ("rs", "gs"),
    "timing": ("rs", "gs"),
    "imu": ("rs",),  # its rotation is to the RS camera's axes
}


class IncompleteCalibrationError(ValueError):
    """The calibration in force lacks a part the request needs; the message says how to add it."""


@dataclass(frozen=True)
class CameraIdentity:
    """Which camera in which sensor mode ("" = unknown)."""

    serial: str
    sensor_mode: str

    @classmethod
    def of(cls, intrinsics: CameraIntrinsics) -> CameraIdentity:
        """The camera an intrinsics calibration was made on."""
        return cls(intrinsics.serial, intrinsics.sensor_mode)

    def as_dict(self) -> dict[str, str]:
        """JSON-ready form."""
        return {"serial": self.serial, "sensor_mode": self.sensor_mode}


def part_record(
    calibration_id: str, created_utc: str, cameras: dict[str, CameraIdentity]
) -> dict[str, Any]:
    """What a calibration keeps about one of its parts (an entry of ``parts``)."""
    return {
        "calibration_id": calibration_id,
        "created_utc": created_utc,
        "cameras": {name: identity.as_dict() for name, identity in cameras.items()},
    }


def recorded_part(calibration: RigCalibration, name: str) -> dict[str, Any]:
    """The part's record; for files without one, the calibration's own date and cameras."""
    record = calibration.parts.get(name)
    if record:
        return record
    cameras = {
        camera: CameraIdentity.of(intr).as_dict()
        for camera, intr in (("rs", calibration.rs), ("gs", calibration.gs))
        if intr is not None and camera in PART_CAMERAS[name]
    }
    return {
        "calibration_id": calibration.calibration_id,
        "created_utc": calibration.created_utc,
        "cameras": cameras,
    }


def _stale_reason(recorded: dict[str, Any], cameras: dict[str, CameraIdentity]) -> str:
    """Why the cameras the part was made on are not the rig's now ("" if they are)."""
    reasons = []
    for camera, was in recorded.get("cameras", {}).items():
        now = cameras.get(camera)
        if now is None:
            continue
        label = camera.upper()
        if was.get("serial") and now.serial and was["serial"] != now.serial:
            reasons.append(f"{label} camera {now.serial!r}, made on {was['serial']!r}")
        if was.get("sensor_mode") and now.sensor_mode and was["sensor_mode"] != now.sensor_mode:
            reasons.append(
                f"{label} sensor mode {now.sensor_mode!r}, made in {was['sensor_mode']!r}"
            )
    return "; ".join(reasons)


def _age_s(created_utc: str, now: datetime.datetime) -> float | None:
    try:
        created = datetime.datetime.fromisoformat(created_utc)
    except ValueError:
        return None
    if created.tzinfo is None:
        created = created.replace(tzinfo=datetime.UTC)
    return round((now - created).total_seconds(), 1)


def part_status(
    calibration: RigCalibration | None,
    cameras: dict[str, CameraIdentity] | None,
    now: datetime.datetime,
) -> list[dict[str, Any]]:
    """Per part: present, optional, from which calibration, created when, age, stale reason,
    command.

    ``cameras`` are the rig's cameras now (None: unknown, so nothing is called stale).
    """
    rows = []
    for name in ALL_PARTS:
        present = calibration is not None and calibration.part(name) is not None
        row: dict[str, Any] = {
            "part": name,
            "title": PART_TITLES[name],
            "present": present,
            "optional": name in OPTIONAL_PARTS,
            "calibration_id": None,
            "created_utc": None,
            "age_s": None,
            "stale": "",
            "command": SUPPLY_COMMANDS[name],
        }
        if present:
            recorded = recorded_part(calibration, name)
            row.update(
                calibration_id=recorded.get("calibration_id"),
                created_utc=recorded.get("created_utc"),
                age_s=_age_s(recorded.get("created_utc", ""), now),
                stale=_stale_reason(recorded, cameras or {}),
            )
        rows.append(row)
    return rows


def missing_message(calibration: RigCalibration | None) -> str:
    """What the calibration in force lacks and the commands that supply it ("" if nothing)."""
    missing = list(PARTS) if calibration is None else calibration.missing_parts()
    if not missing:
        return ""
    which = (
        "no calibration in force"
        if calibration is None
        else (f"calibration {calibration.calibration_id} is incomplete")
    )
    items = "; ".join(f"no {PART_TITLES[p]} ({SUPPLY_COMMANDS[p]})" for p in missing)
    return f"{which}: {items} (docs/calibration.md, The first day with a new rig)"


def require_complete(calibration: RigCalibration | None, what: str) -> RigCalibration:
    """``calibration`` if complete; IncompleteCalibrationError naming what is missing."""
    message = missing_message(calibration)
    if message:
        raise IncompleteCalibrationError(f"{what} needs a complete calibration: {message}")
    assert calibration is not None
    return calibration
