"""A rig calibration: both cameras' intrinsics, the GS->RS homography and the RS/GS timing.

Stored as one human-readable JSON file per calibration, never overwritten (the store of
the calibration issue keeps them versioned); the daemon records ``calibration_id`` in
every session and builds its registration maps from the one in force.

A new rig is calibrated part by part (:data:`PARTS`), so a calibration may be partial: a
part not calibrated yet is None (:meth:`RigCalibration.missing_parts`). Only a complete
calibration registers pairs and places anchors; ``parts`` records when and on which
cameras each part was made (:mod:`calibration.parts`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from strictdata import ConfigError, from_dict, to_dict

SCHEMA_VERSION = 1
PARTS = ("rs_intrinsics", "gs_intrinsics", "homography", "timing")


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole + radial-tangential (OpenCV order k1, k2, p1, p2, k3) model of one camera."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    serial: str = ""  # camera serial or socket; "" = unknown
    sensor_mode: str = ""  # e.g. "IMX378 1920x1080"

    @property
    def camera_matrix(self) -> np.ndarray:
        """3x3 K."""
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )


@dataclass(frozen=True)
class TimingCalibration:
    """RS/GS timing (docs/timing-model.md, "Anchor formula"), all in MCU microseconds.

    Zero uncertainty means "not measured". Which image row is read first is the camera's
    (SensorInfo), not this."""

    line_time_us: float  # tau: between exposure starts of consecutive sensor rows
    rs_latency_us: float  # L_rs: RS trigger edge to exposure start of readout row 0
    gs_latency_us: float  # L_gs: GS trigger edge to exposure start
    rows_read_out: int  # R, in sensor rows

    def __post_init__(self) -> None:
        if not self.line_time_us > 0:
            raise ValueError(f"line_time_us must be positive, got {self.line_time_us}")
        if self.rows_read_out < 1:
            raise ValueError(f"rows_read_out must be at least 1, got {self.rows_read_out}")

    line_time_uncertainty_us: float = 0.0  # 0 = not measured
    rs_latency_uncertainty_us: float = 0.0
    gs_latency_uncertainty_us: float = 0.0


@dataclass(frozen=True)
class RigCalibration:
    """Everything the daemon needs to register pairs and place anchors (None: not yet)."""

    calibration_id: str
    created_utc: str
    method: str  # "simulator truth", "charuco+led sweep", ...
    rs: CameraIntrinsics | None
    gs: CameraIntrinsics | None
    homography_gs_to_rs: tuple[tuple[float, float, float], ...] | None
    timing: TimingCalibration | None
    software_version: str = ""
    residuals: dict = field(default_factory=dict)  # e.g. {"homography_rms_px": 0.12}
    rig_name: str = ""  # the config's rig.name; "" = unknown
    board: dict = field(default_factory=dict)  # the ChArUco board used (BoardSpec.as_dict)
    sources: dict = field(default_factory=dict)  # ids of the calibrations combined into this
    parts: dict = field(default_factory=dict)  # part -> when and on which cameras it was made

    @property
    def homography(self) -> np.ndarray:
        """The GS->RS homography as a 3x3 array."""
        if self.homography_gs_to_rs is None:
            raise ValueError(f"calibration {self.calibration_id} has no homography yet")
        return np.array(self.homography_gs_to_rs, dtype=np.float64)

    def part(self, name: str) -> object | None:
        """The value of part ``name`` (one of :data:`PARTS`), None if not calibrated."""
        return {
            "rs_intrinsics": self.rs,
            "gs_intrinsics": self.gs,
            "homography": self.homography_gs_to_rs,
            "timing": self.timing,
        }[name]

    def missing_parts(self) -> list[str]:
        """The parts not calibrated yet, in calibration order."""
        return [name for name in PARTS if self.part(name) is None]

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form with the schema version."""
        return {"schema_version": SCHEMA_VERSION, **to_dict(self)}

    def save(self, path: str | Path) -> Path:
        """Write to ``path`` (refuses to overwrite an existing calibration)."""
        path = Path(path)
        if path.exists():
            raise FileExistsError(f"{path} exists; calibrations are never overwritten")
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.as_dict(), indent=1) + "\n")
        tmp.rename(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> RigCalibration:
        """Read a calibration file; ConfigError naming the file and the problem."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"calibration file {path} does not exist") from None
        except json.JSONDecodeError as error:
            raise ConfigError(f"calibration file {path} is not valid JSON: {error}") from None
        version = data.pop("schema_version", None)
        if version != SCHEMA_VERSION:
            raise ConfigError(
                f"calibration file {path} has schema version {version}, expected "
                f"{SCHEMA_VERSION}; recalibrate or convert it"
            )
        calibration = from_dict(cls, data, "calibration")
        h = calibration.homography_gs_to_rs
        if h is not None and np.asarray(h).shape != (3, 3):
            raise ConfigError(f"calibration file {path}: homography_gs_to_rs must be 3x3")
        return calibration
