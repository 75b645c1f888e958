"""A rig calibration: both cameras' intrinsics, the GS->RS homography, the RS/GS timing and
(optionally) the board's IMU against the RS camera.

Stored as one human-readable JSON file per calibration, never overwritten (the store of
the calibration issue keeps them versioned); the daemon records ``calibration_id`` in
every session and builds its registration maps from the one in force.

A new rig is calibrated part by part (:data:`PARTS`), so a calibration may be partial: a
part not calibrated yet is None (:meth:`RigCalibration.missing_parts`). Only a complete
calibration registers pairs and places anchors; ``parts`` records when and on which
cameras each part was made (:mod:`calibration.parts`). The IMU part (:data:`OPTIONAL_PARTS`)
is not needed for a complete calibration: a board may have no IMU.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from strictdata import ConfigError, from_dict, in_file, limited, load_json, show, to_dict

SCHEMA_VERSION = 1
PARTS = ("rs_intrinsics", "gs_intrinsics", "homography", "timing")
OPTIONAL_PARTS = ("imu",)  # not needed for sessions (a board without an IMU records as well)
ALL_PARTS = PARTS + OPTIONAL_PARTS
CALIBRATION_FILE = "calibration file"  # how messages name a file of the store
MAX_IMAGE_PX = 16_384  # the widest or tallest image a sensor mode, output or crop may have
# The physically sensible ranges (strictdata.limited), shared with the config and simulator.
IMAGE_PX = {"low": 16, "high": MAX_IMAGE_PX, "unit": "px"}  # an image's width or height
FOCAL_PX = {"low": 1.0, "high": 1e6, "unit": "px"}
CENTRE_PX = {"low": -1e6, "high": 1e6, "unit": "px"}  # a principal point coordinate
LINE_TIME_US = {"low": 0.1, "high": 1000.0, "unit": "us"}
LATENCY_US = {"low": -1e6, "high": 1e6, "unit": "us"}  # a trigger latency, either way
UNCERTAINTY_US = {"low": 0.0, "high": 1e6, "unit": "us"}
DIST_NOTE = (
    " (the lens model is radial-tangential: k1, k2, p1, p2[, k3]; OpenCV's 8-, 12- and "
    "14-coefficient models are not supported)"
)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole + radial-tangential (OpenCV order k1, k2, p1, p2, k3) model of one camera."""

    width_px: int = limited(**IMAGE_PX)
    height_px: int = limited(**IMAGE_PX)
    fx_px: float = limited(**FOCAL_PX)
    fy_px: float = limited(**FOCAL_PX)
    cx_px: float = limited(**CENTRE_PX)
    cy_px: float = limited(**CENTRE_PX)
    dist: tuple[float, ...] = limited((0.0, 0.0, 0.0, 0.0, 0.0), counts=(4, 5), note=DIST_NOTE)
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

    line_time_us: float = limited(**LINE_TIME_US)  # tau: between consecutive rows' starts
    rs_latency_us: float = limited(**LATENCY_US)  # L_rs: RS trigger to readout row 0's start
    gs_latency_us: float = limited(**LATENCY_US)  # L_gs: GS trigger to its exposure start
    rows_read_out: int = limited(low=1, high=MAX_IMAGE_PX, unit="rows")  # R, in sensor rows

    def __post_init__(self) -> None:
        if not self.line_time_us > 0:
            raise ValueError(f"line_time_us must be positive, got {self.line_time_us}")
        if self.rows_read_out < 1:
            raise ValueError(f"rows_read_out must be at least 1, got {self.rows_read_out}")

    line_time_uncertainty_us: float = limited(0.0, **UNCERTAINTY_US)  # 0 = not measured
    rs_latency_uncertainty_us: float = limited(0.0, **UNCERTAINTY_US)
    gs_latency_uncertainty_us: float = limited(0.0, **UNCERTAINTY_US)


def check_rotation(matrix: np.ndarray, name: str) -> None:
    """ValueError unless ``matrix`` (3x3) is a rotation: orthonormal, determinant +1."""
    if matrix.shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 matrix, got shape {matrix.shape}")
    if np.abs(matrix @ matrix.T - np.eye(3)).max() > 1e-6 or np.linalg.det(matrix) < 0:
        raise ValueError(
            f"{name} is not a rotation (orthonormal, determinant +1): recalibrate it "
            "(rig calibrate imu) or restore the file"
        )


@dataclass(frozen=True)
class ImuCalibration:
    """The board's IMU against the RS camera (``rig calibrate imu``, docs/calibration.md).

    ``rs_from_imu`` turns a vector in IMU axes into RS camera axes (``v_rs = R @ v_imu``).
    ``time_offset_us`` is how late the IMU's recorded MCU times are: an IMU sample recorded at
    ``t`` was taken when the cameras' clock read ``t - time_offset_us``. The gyroscope reads
    ``gyro_bias_rad_s`` (IMU axes) at rest. Uncertainties are one standard error of the fit.
    """

    rs_from_imu: tuple[tuple[float, float, float], ...] = limited(
        low=-1.0, high=1.0, counts=(3,), note=" rows of 3 (a 3x3 rotation matrix)"
    )
    time_offset_us: float = limited(low=-1e6, high=1e6, unit="us")
    gyro_bias_rad_s: tuple[float, float, float] = limited(low=-1.0, high=1.0, unit="rad/s")
    rotation_uncertainty_deg: float = limited(0.0, low=0.0, high=180.0, unit="deg")
    time_offset_uncertainty_us: float = limited(0.0, **UNCERTAINTY_US)
    gyro_bias_uncertainty_rad_s: float = limited(0.0, low=0.0, high=1.0, unit="rad/s")
    imu_name: str = ""  # the IMU it was made on, as the session named it

    def __post_init__(self) -> None:
        check_rotation(np.asarray(self.rs_from_imu, dtype=np.float64), "rs_from_imu")

    @property
    def rotation(self) -> np.ndarray:
        """``rs_from_imu`` as a 3x3 array."""
        return np.asarray(self.rs_from_imu, dtype=np.float64)


@dataclass(frozen=True)
class RigCalibration:
    """Everything the daemon needs to register pairs and place anchors (None: not yet)."""

    calibration_id: str
    created_utc: str
    method: str  # "simulator truth", "charuco+led sweep", ...
    rs: CameraIntrinsics | None
    gs: CameraIntrinsics | None
    homography_gs_to_rs: tuple[tuple[float, float, float], ...] | None = limited(
        counts=(3,), note=" rows of 3 (a 3x3 matrix)"
    )
    timing: TimingCalibration | None
    software_version: str = ""
    residuals: dict = field(default_factory=dict)  # e.g. {"homography_rms_px": 0.12}
    rig_name: str = ""  # the config's rig.name; "" = unknown
    board: dict = field(default_factory=dict)  # the ChArUco board used (BoardSpec.as_dict)
    sources: dict = field(default_factory=dict)  # ids of the calibrations combined into this
    parts: dict = field(default_factory=dict)  # part -> when and on which cameras it was made
    imu: ImuCalibration | None = None  # optional (OPTIONAL_PARTS): files before it load

    @property
    def homography(self) -> np.ndarray:
        """The GS->RS homography as a 3x3 array."""
        if self.homography_gs_to_rs is None:
            raise ValueError(f"calibration {self.calibration_id} has no homography yet")
        return np.array(self.homography_gs_to_rs, dtype=np.float64)

    def part(self, name: str) -> object | None:
        """The value of part ``name`` (one of :data:`ALL_PARTS`), None if not calibrated."""
        return {
            "rs_intrinsics": self.rs,
            "gs_intrinsics": self.gs,
            "homography": self.homography_gs_to_rs,
            "timing": self.timing,
            "imu": self.imu,
        }[name]

    def missing_parts(self) -> list[str]:
        """The parts a complete calibration needs that are not calibrated yet, in order."""
        return [name for name in PARTS if self.part(name) is None]

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form with the schema version."""
        return {"schema_version": SCHEMA_VERSION, **to_dict(self)}

    def save(self, path: str | Path) -> Path:
        """Write to ``path``; refuses to overwrite, and to write what would not load."""
        return write_new_file(Path(path), self, RigCalibration.from_data)

    @classmethod
    def load(cls, path: str | Path) -> RigCalibration:
        """Read a calibration file; ConfigError naming the file, the key, the value, the fix."""
        data = load_json(path, CALIBRATION_FILE)
        with in_file(CALIBRATION_FILE, path):
            return cls.from_data(data)

    @classmethod
    def from_data(cls, data: dict[str, Any]) -> RigCalibration:
        """A calibration from its file form (one parsed JSON object); ConfigError naming the key."""
        check_schema_version(data)
        fields = {key: value for key, value in data.items() if key != "schema_version"}
        calibration = from_dict(cls, fields, "")
        for name, record in calibration.parts.items():
            if name not in ALL_PARTS:
                raise ConfigError(f"unknown key parts.{name}; known keys: {', '.join(ALL_PARTS)}")
            from_dict(PartRecord, record, f"parts.{name}")
        return calibration


@dataclass(frozen=True)
class PartCamera:
    """``parts.PART.cameras.CAMERA`` of a file: the camera a part was made on."""

    serial: str = ""
    sensor_mode: str = ""


@dataclass(frozen=True)
class PartRecord:
    """``parts.PART`` of a file (the schema :mod:`calibration.parts` reads it by)."""

    calibration_id: str = ""
    created_utc: str = ""
    cameras: dict[str, PartCamera] = field(default_factory=dict)


def write_new_file(path: Path, calibration: Any, load: Callable[[dict[str, Any]], Any]) -> Path:
    """Write ``calibration.as_dict()`` to the new file ``path``; refuses to overwrite, and
    (ConfigError) to write what ``load``, the loader of its file form, would refuse."""
    if path.exists():
        raise FileExistsError(f"{path} exists; calibrations are never overwritten")
    data = calibration.as_dict()
    with in_file("calibration", f"{calibration.calibration_id} not saved, as it would not load"):
        load(json.loads(json.dumps(data)))
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.rename(path)
    return path


def check_schema_version(data: dict[str, Any]) -> None:
    """ConfigError unless the file form ``data`` is of :data:`SCHEMA_VERSION`."""
    if "schema_version" not in data:
        raise ConfigError(
            f"missing key schema_version (expected {SCHEMA_VERSION}): not a calibration "
            "file, or one from before schema versions; recalibrate, or move it out of the store"
        )
    version = data["schema_version"]
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise ConfigError(
            f"schema version {show(version)} (schema_version), expected {SCHEMA_VERSION}; "
            "recalibrate or convert it"
        )
