"""The rig config file (``configs/*.toml``): backend, cameras, capture defaults, simulator.

Relative paths in the file are relative to the file's own directory, so a config works
from any working directory. ``--set key=value`` overrides apply before validation. Numbers
are refused outside physically sensible ranges (:func:`strictdata.limited`), at load.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from calibration.model import IMAGE_PX, MAX_IMAGE_PX
from strictdata import limited


@dataclass(frozen=True)
class RigSection:
    """``[rig]``: which devices, where data and calibration live."""

    backend: str = "sim"  # a key of rig.backends.registry.BACKENDS: "sim" or "oak"
    name: str = "rig"
    data_root: str = "data/sessions"
    calibration: str = "data/calibrations/current.json"
    mcu_port: str = ""  # serial port / pyserial URL of the sync MCU (oak backend)
    oak_device_id: str = ""  # "" = the first OAK found
    oak_ffc4p_board_revision: int = limited(0, low=0, high=99)  # OAK-FFC-4P R7 -> 7; 0 = not set
    rs_socket: str = "CAM_A"
    gs_socket: str = "CAM_B"


@dataclass(frozen=True)
class CameraSection:
    """``[cameras.rs]`` / ``[cameras.gs]``: sensor mode and exposure."""

    sensor: str = ""  # e.g. "IMX378", "OV9282"; "" = as the backend reports
    width: int = limited(640, **IMAGE_PX)
    height: int = limited(400, **IMAGE_PX)
    exposure_us: float = limited(2_000.0, low=1.0, high=1e6, unit="us")
    iso_gain: float = limited(100.0, low=1.0, high=1e5)
    min_trigger_interval_us: float = limited(4_000.0, low=0.0, high=1e6, unit="us")  # GS
    frames_to_discard: int = limited(0, low=0, high=1000)


@dataclass(frozen=True)
class CamerasSection:
    """``[cameras]``."""

    rs: CameraSection = CameraSection()
    gs: CameraSection = CameraSection(exposure_us=1_000.0)


@dataclass(frozen=True)
class CaptureSection:
    """``[capture]``: session defaults (each overridable per session)."""

    fps: float = limited(30.0, low=0.1, high=1000.0, unit="fps")
    anchors: tuple[float, ...] = limited((0.0, 0.25, 0.5), low=0.0, high=1.0)  # of the height
    mode: str = "auto"  # "auto" | "per_frame" | "round_robin"
    output_size: int = limited(300, **IMAGE_PX)  # square output
    # (x, y, width, height) in undistorted RS pixels; () = centred
    crop: tuple[float, ...] = limited(
        (), low=-MAX_IMAGE_PX, high=MAX_IMAGE_PX, counts=(0, 4), note=" ([x, y, width, height])"
    )
    raw: bool = False  # also keep the raw full-size frames
    compress_pairs: bool = False  # deflate the output pairs: 27 % smaller, ~3x slower writes
    # A trigger whose frames have not arrived by then is a drop; a lost device that stays
    # lost for device_timeout_s ends the session.
    pair_timeout_ms: float = limited(500.0, low=1.0, high=60_000.0, unit="ms")
    device_timeout_s: float = limited(10.0, low=0.1, high=3600.0, unit="s")


@dataclass(frozen=True)
class RigConfig:
    """The whole config file."""

    rig: RigSection = RigSection()
    cameras: CamerasSection = CamerasSection()
    capture: CaptureSection = CaptureSection()
    sim: dict = field(default_factory=dict)  # the simulator's truth, validated by the sim backend
    base_dir: str = "."  # directory relative paths are resolved against

    def path(self, value: str) -> Path:
        """Resolve a path from the file against its directory."""
        path = Path(value).expanduser()
        joined = path if path.is_absolute() else Path(self.base_dir) / path
        return Path(os.path.normpath(joined))  # no symlink resolution: current.json stays a link

    @property
    def data_root(self) -> Path:
        """Where sessions are recorded."""
        return self.path(self.rig.data_root)

    @property
    def calibration_path(self) -> Path:
        """The calibration file in force."""
        return self.path(self.rig.calibration)
