"""The calibration store: one human-readable JSON file per calibration, never overwritten.

A store is a directory (by default the directory of the config's ``rig.calibration``):

- ``<id>.json``: a rig calibration (:class:`~calibration.model.RigCalibration`, what the
  daemon loads) or the intrinsics of one camera (:class:`IntrinsicsCalibration`,
  ``"kind": "intrinsics"``). Files are written once; a new calibration gets a new id.
- ``current.json``: a relative symlink to the rig calibration in force, moved by
  :meth:`CalibrationStore.use` (atomically). The daemon loads ``rig.calibration``; point
  that at ``current.json`` for ``rig calibrate use`` to take effect.
- ``reports/<id>/``: the pictures and report.md of each calibration run.

A calibration made for other cameras (serials) or another sensor mode (image size, mode
name) is refused by :meth:`CalibrationStore.use` and when intrinsics are combined.
"""

from __future__ import annotations

import datetime
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calibration.model import PARTS, SCHEMA_VERSION, CameraIntrinsics, RigCalibration
from strictdata import ConfigError, from_dict, to_dict

CURRENT_NAME = "current.json"
REPORTS_DIR = "reports"
_PART_KEYS = {  # the field of a rig calibration file that holds each part
    "rs_intrinsics": "rs",
    "gs_intrinsics": "gs",
    "homography": "homography_gs_to_rs",
    "timing": "timing",
}
INTRINSICS_KIND = "intrinsics"
RIG_KIND = "rig"


class StoreError(ConfigError):
    """A calibration is missing, of the wrong kind or made for other cameras."""


@dataclass(frozen=True)
class IntrinsicsCalibration:
    """The intrinsics of one camera ("rs" or "gs") with the figures of the fit."""

    calibration_id: str
    created_utc: str
    camera: str
    intrinsics: CameraIntrinsics
    method: str = "charuco, pinhole + radial-tangential"
    board: dict = field(default_factory=dict)
    residuals: dict = field(default_factory=dict)
    rig_name: str = ""
    software_version: str = ""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form with the schema version and kind."""
        return {"schema_version": SCHEMA_VERSION, "kind": INTRINSICS_KIND, **to_dict(self)}


Calibration = RigCalibration | IntrinsicsCalibration


@dataclass(frozen=True)
class StoreEntry:
    """One calibration file, as ``rig calibrate list`` shows it."""

    calibration_id: str
    kind: str  # "rig" or "intrinsics"
    created_utc: str
    method: str
    path: Path
    summary: str
    in_force: bool

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {**self.__dict__, "path": str(self.path)}


def utc_now() -> datetime.datetime:
    """Now, in UTC (one place for the clock, so ids and created_utc agree)."""
    return datetime.datetime.now(datetime.UTC)


def check_same_camera(expected: CameraIntrinsics, candidate: CameraIntrinsics, name: str) -> None:
    """Raise StoreError if ``candidate`` is for another camera or sensor mode than ``expected``.

    Image sizes must match; serials and sensor modes must match where both are known.
    """
    problems = []
    if (candidate.width_px, candidate.height_px) != (expected.width_px, expected.height_px):
        problems.append(
            f"image size {candidate.width_px}x{candidate.height_px} instead of "
            f"{expected.width_px}x{expected.height_px}"
        )
    if candidate.serial and expected.serial and candidate.serial != expected.serial:
        problems.append(f"camera {candidate.serial!r} instead of {expected.serial!r}")
    if (
        candidate.sensor_mode
        and expected.sensor_mode
        and candidate.sensor_mode != expected.sensor_mode
    ):
        problems.append(
            f"sensor mode {candidate.sensor_mode!r} instead of {expected.sensor_mode!r}"
        )
    if problems:
        raise StoreError(f"{name} was made for other cameras: " + "; ".join(problems))


def _parse_utc(text: str) -> datetime.datetime:
    """``created_utc`` as a datetime (the oldest possible one if it does not parse)."""
    try:
        return datetime.datetime.fromisoformat(text).astimezone(datetime.UTC)
    except ValueError:
        return datetime.datetime.min.replace(tzinfo=datetime.UTC)


def _summary(data: dict[str, Any]) -> str:
    residuals = data.get("residuals") or {}
    if data.get("kind") == INTRINSICS_KIND:
        camera = str(data.get("camera", "?")).upper()
        rms = residuals.get("rms_px")
        views = residuals.get("n_views")
        return f"{camera} intrinsics, {rms} px RMS over {views} views"
    rms = residuals.get("homography_rms_px")
    missing = [name for name in PARTS if data.get(_PART_KEYS[name]) is None]
    kind = "partial rig calibration" if missing else "rig calibration"
    return (
        kind
        + (f", homography {rms} px RMS" if rms is not None else "")
        + (f" (no {', '.join(missing)})" if missing else "")
    )


class CalibrationStore:
    """The calibration files in ``root``; ``in_force_path`` is what the daemon loads."""

    def __init__(self, root: str | Path, in_force_path: str | Path | None = None) -> None:
        self.root = Path(root)
        self.in_force_path = Path(in_force_path) if in_force_path else self.root / CURRENT_NAME

    @property
    def current_link(self) -> Path:
        """The ``current.json`` pointer of this store."""
        return self.root / CURRENT_NAME

    def report_dir(self, calibration_id: str) -> Path:
        """Where the report of ``calibration_id`` goes."""
        return self.root / REPORTS_DIR / calibration_id

    def _files(self) -> list[tuple[Path, dict[str, Any]]]:
        """Every calibration file (not the pointer) with its parsed JSON."""
        if not self.root.is_dir():
            return []
        found = []
        for path in sorted(self.root.glob("*.json")):
            if path.name == CURRENT_NAME or path.is_symlink():
                continue
            try:
                data = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            if isinstance(data, dict) and "calibration_id" in data:
                found.append((path, data))
        return found

    def in_force_id(self) -> str | None:
        """Id of the calibration the daemon would load, None if there is none."""
        try:
            return json.loads(self.in_force_path.read_text()).get("calibration_id")
        except (OSError, json.JSONDecodeError):
            return None

    def entries(self) -> list[StoreEntry]:
        """All calibrations, oldest first."""
        in_force = self.in_force_id()
        entries = [
            StoreEntry(
                calibration_id=data["calibration_id"],
                kind=data.get("kind", RIG_KIND),
                created_utc=data.get("created_utc", ""),
                method=data.get("method", ""),
                path=path,
                summary=_summary(data),
                in_force=data["calibration_id"] == in_force,
            )
            for path, data in self._files()
        ]
        return sorted(entries, key=lambda e: (_parse_utc(e.created_utc), e.calibration_id))

    def path_of(self, calibration_id: str) -> Path:
        """The file of ``calibration_id``; StoreError listing the known ids if absent."""
        for path, data in self._files():
            if data["calibration_id"] == calibration_id:
                return path
        known = ", ".join(e.calibration_id for e in self.entries()) or "none"
        raise StoreError(
            f"no calibration {calibration_id!r} in {self.root} (known: {known}); "
            "see rig calibrate list"
        )

    def load(self, calibration_id: str) -> Calibration:
        """Load a calibration of either kind by id."""
        return load_calibration(self.path_of(calibration_id))

    def in_force(self) -> RigCalibration | None:
        """The rig calibration the daemon would load, None if the file does not exist."""
        if not self.in_force_path.exists():
            return None
        return RigCalibration.load(self.in_force_path)

    def new_id(self, prefix: str, when: datetime.datetime) -> str:
        """A fresh id ``PREFIX-YYYYMMDDTHHMMSSZ`` (with ``-2``, ``-3`` ... if taken)."""
        base = f"{prefix}-{when:%Y%m%dT%H%M%SZ}"
        taken = {e.calibration_id for e in self.entries()}
        candidate, n = base, 1
        while candidate in taken or (self.root / f"{candidate}.json").exists():
            n += 1
            candidate = f"{base}-{n}"
        return candidate

    def save(self, calibration: Calibration) -> Path:
        """Write ``<id>.json``; refuses an id that exists (calibrations are never overwritten)."""
        self.root.mkdir(parents=True, exist_ok=True)
        path = self.root / f"{calibration.calibration_id}.json"
        if path.exists() or calibration.calibration_id in {
            e.calibration_id for e in self.entries()
        }:
            raise StoreError(
                f"calibration {calibration.calibration_id} exists in {self.root}; "
                "calibrations are never overwritten"
            )
        if isinstance(calibration, RigCalibration):
            return calibration.save(path)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(calibration.as_dict(), indent=1) + "\n")
        tmp.rename(path)
        return path

    def newest_intrinsics(self, camera: str) -> IntrinsicsCalibration | None:
        """The most recent intrinsics of ``camera`` ("rs" or "gs"), None if there are none."""
        for entry in reversed(self.entries()):
            if entry.kind == INTRINSICS_KIND:
                calibration = load_calibration(entry.path)
                if calibration.camera == camera:
                    return calibration
        return None

    def use(self, calibration_id: str, expected: RigCalibration | None = None) -> RigCalibration:
        """Point ``current.json`` at rig calibration ``calibration_id``.

        ``expected`` (usually the one in force) names the cameras it must be for;
        StoreError if it is an intrinsics file or made for other cameras or modes.
        """
        calibration = self.load(calibration_id)
        if not isinstance(calibration, RigCalibration):
            raise StoreError(
                f"{calibration_id} holds the {calibration.camera.upper()} intrinsics only; "
                "the daemon needs a rig calibration (rig calibrate homography combines them)"
            )
        if expected is not None:
            for name, have, want in (
                ("RS", calibration.rs, expected.rs),
                ("GS", calibration.gs, expected.gs),
            ):
                if have is not None and want is not None:
                    check_same_camera(want, have, f"{calibration_id} ({name})")
        target = self.path_of(calibration_id)
        tmp = self.root / f".{CURRENT_NAME}.tmp"
        tmp.unlink(missing_ok=True)
        os.symlink(os.path.relpath(target, self.root), tmp)
        os.replace(tmp, self.current_link)
        return calibration


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration file of either kind; ConfigError naming the file and problem."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise StoreError(f"calibration file {path} does not exist") from None
    except json.JSONDecodeError as error:
        raise StoreError(f"calibration file {path} is not valid JSON: {error}") from None
    if data.get("kind") != INTRINSICS_KIND:
        return RigCalibration.load(path)
    version = data.pop("schema_version", None)
    data.pop("kind")
    if version != SCHEMA_VERSION:
        raise StoreError(
            f"calibration file {path} has schema version {version}, expected {SCHEMA_VERSION}"
        )
    return from_dict(IntrinsicsCalibration, data, "calibration")
