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
name) is refused by :meth:`CalibrationStore.use` and when intrinsics are combined. A file
the loader refuses (not UTF-8, not JSON, a wrong type, a value out of range) is listed as
unreadable with the reason, and does not hide the others.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calibration.model import (
    CALIBRATION_FILE,
    SCHEMA_VERSION,
    CameraIntrinsics,
    RigCalibration,
    check_schema_version,
    write_new_file,
)
from strictdata import ConfigError, from_dict, in_file, load_json, show, to_dict

CURRENT_NAME = "current.json"
REPORTS_DIR = "reports"
INTRINSICS_KIND = "intrinsics"
RIG_KIND = "rig"
UNREADABLE_KIND = "unreadable"  # a file the loader refuses (StoreEntry.error says why)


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

    @classmethod
    def from_data(cls, data: dict[str, Any]) -> IntrinsicsCalibration:
        """Intrinsics from their file form; ConfigError naming the key."""
        check_schema_version(data)
        fields = {k: v for k, v in data.items() if k not in ("schema_version", "kind")}
        return from_dict(cls, fields, "")


Calibration = RigCalibration | IntrinsicsCalibration


@dataclass(frozen=True)
class StoreEntry:
    """One calibration file, as ``rig calibrate list`` shows it."""

    calibration_id: str  # an unreadable file's name without .json
    kind: str  # "rig", "intrinsics" or "unreadable"
    created_utc: str
    method: str
    path: Path
    summary: str
    in_force: bool
    error: str = ""  # why an unreadable file was refused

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


def _age_order(created_utc: str, calibration_id: str) -> tuple[datetime.datetime, str]:
    """Sort key, oldest first: ``created_utc`` (the oldest possible if it does not parse), id."""
    try:
        created = datetime.datetime.fromisoformat(created_utc).astimezone(datetime.UTC)
    except ValueError:
        created = datetime.datetime.min.replace(tzinfo=datetime.UTC)
    return created, calibration_id


def _summary(calibration: Calibration) -> str:
    residuals = calibration.residuals
    if isinstance(calibration, IntrinsicsCalibration):
        rms, views = residuals.get("rms_px"), residuals.get("n_views")
        return (
            f"{calibration.camera.upper()} intrinsics, {show(rms)} px RMS over {show(views)} views"
        )
    rms = residuals.get("homography_rms_px")
    missing = calibration.missing_parts()
    kind = "partial rig calibration" if missing else "rig calibration"
    return (
        kind
        + (f", homography {show(rms)} px RMS" if rms is not None else "")
        + (", with the IMU" if calibration.imu is not None else "")
        + (f" (no {', '.join(missing)})" if missing else "")
    )


def _entry(path: Path, loaded: Calibration | ConfigError, in_force: bool) -> StoreEntry:
    if isinstance(loaded, ConfigError):
        reason = str(loaded)
        return StoreEntry(
            path.stem, UNREADABLE_KIND, "", "", path, f"unreadable: {reason}", in_force, reason
        )
    kind = INTRINSICS_KIND if isinstance(loaded, IntrinsicsCalibration) else RIG_KIND
    return StoreEntry(
        loaded.calibration_id,
        kind,
        loaded.created_utc,
        loaded.method,
        path,
        _summary(loaded),
        in_force,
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

    def _files(self) -> list[tuple[Path, Calibration | ConfigError]]:
        """Every calibration file (not the pointer): loaded, or why the loader refused it."""
        if not self.root.is_dir():
            return []
        found: list[tuple[Path, Calibration | ConfigError]] = []
        for path in sorted(self.root.glob("*.json")):
            if path.name == CURRENT_NAME or path.is_symlink():
                continue
            if not path.is_file():  # reading a FIFO would wait for a writer
                found.append((path, StoreError(f"{CALIBRATION_FILE} {path} is not a file")))
                continue
            try:
                found.append((path, load_calibration(path)))
            except ConfigError as error:
                found.append((path, error))
        return found

    def in_force_id(self) -> str | None:
        """Id of the calibration the daemon would load, None if there is none (or unreadable)."""
        try:
            return RigCalibration.load(self.in_force_path).calibration_id
        except ConfigError:
            return None

    def entries(self) -> list[StoreEntry]:
        """All calibrations, oldest first (unreadable files first of all)."""
        in_force_id = self.in_force_id()
        in_force_file = self.in_force_path.resolve()
        entries = [
            _entry(
                path,
                loaded,
                path.resolve() == in_force_file
                or getattr(loaded, "calibration_id", None) == in_force_id,
            )
            for path, loaded in self._files()
        ]
        return sorted(entries, key=lambda e: _age_order(e.created_utc, e.calibration_id))

    def path_of(self, calibration_id: str) -> Path:
        """The file of ``calibration_id``; StoreError with the reason or the known ids."""
        files = self._files()
        for path, loaded in files:
            if getattr(loaded, "calibration_id", None) == calibration_id:
                return path
        for path, loaded in files:
            if isinstance(loaded, ConfigError) and path.stem == calibration_id:
                raise StoreError(str(loaded))
        known = ", ".join(e.calibration_id for e in self.entries() if e.kind != UNREADABLE_KIND)
        raise StoreError(
            f"no calibration {calibration_id!r} in {self.root} (known: {known or 'none'}); "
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
        return write_new_file(path, calibration, IntrinsicsCalibration.from_data)

    def newest_intrinsics(self, camera: str) -> IntrinsicsCalibration | None:
        """The most recent intrinsics of ``camera`` ("rs" or "gs"), None if there are none."""
        intrinsics = [
            loaded
            for _, loaded in self._files()
            if isinstance(loaded, IntrinsicsCalibration) and loaded.camera == camera
        ]
        return max(
            intrinsics, key=lambda c: _age_order(c.created_utc, c.calibration_id), default=None
        )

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
    """Read a calibration file of either kind; ConfigError naming the file, key and fix."""
    data = load_json(path, CALIBRATION_FILE)
    with in_file(CALIBRATION_FILE, path):
        kind = data.get("kind", RIG_KIND)
        if kind == INTRINSICS_KIND:
            return IntrinsicsCalibration.from_data(data)
        if kind != RIG_KIND:
            raise ConfigError(f"kind = {show(kind)}, expected {INTRINSICS_KIND!r} or none")
        return RigCalibration.from_data({k: v for k, v in data.items() if k != "kind"})
