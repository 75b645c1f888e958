"""The camera backend protocol the daemon uses for any camera (simulated or depthai).

Start here: :class:`CameraBackend` is what every backend implements; :class:`CameraConfig`
is what the daemon asks of a camera, :class:`Frame` what it gets back (with the
:class:`SensorInfo` of the sensor that took it); :class:`TriggerMode` says how frames are
started. A backend is opened, configured, started, read frame by frame, stopped and closed.
Errors are typed so the daemon can tell "no such camera" from "armed but silent".

The backends: ``rig.backends.sim`` (the simulated rig) and ``rig.backends.oak`` (depthai),
named in a config through ``rig.backends.registry``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from calibration.timing_model import ReadoutDirection

__all__ = [
    "CameraBackend",
    "CameraConfig",
    "CameraError",
    "CameraNotFoundError",
    "ConfigurationRefusedError",
    "DisconnectedError",
    "Frame",
    "NoFramesError",
    "SensorInfo",
    "ShutterType",
    "TriggerMode",
]


@runtime_checkable
class CameraBackend(Protocol):
    """Protocol every camera backend implements.

    ``get_frame`` raises NoFramesError when armed for triggers but nothing has arrived for
    the backend's no-frames limit, and DisconnectedError when the camera went away.
    """

    def open(self) -> SensorInfo:
        """Connect to the camera and return its sensor info; raises CameraNotFoundError."""
        ...

    def configure(self, config: CameraConfig) -> None:
        """Apply a configuration; raises ConfigurationRefusedError naming the bad value."""
        ...

    def set_controls(self, exposure_us: float, iso_gain: float) -> None:
        """Change exposure and gain live (from the next frame on); raises
        ConfigurationRefusedError naming a value the sensor refuses."""
        ...

    def start(self) -> None:
        """Start streaming (or wait for triggers in a triggered mode)."""
        ...

    def get_frame(self, timeout_s: float) -> Frame | None:
        """Next frame or None after ``timeout_s``; NoFramesError if armed but silent too long."""
        ...

    def stop(self) -> None:
        """Stop streaming; frames already delivered stay valid."""
        ...

    def close(self) -> None:
        """Release the camera. Safe to call twice."""
        ...


class ShutterType(enum.Enum):
    """How the sensor exposes its rows."""

    ROLLING = "rolling"
    GLOBAL = "global"


class TriggerMode(enum.Enum):
    """How frames are started: free-running, continuous FSIN sync, or one per edge."""

    FREE_RUN = "free_run"
    CONTINUOUS_SYNC = "continuous_sync"  # FSIN pulses at the configured rate (IMX378)
    SNAPSHOT = "snapshot"  # one frame per trigger edge (OV9282, AR0234)


@dataclass(frozen=True)
class SensorInfo:
    """Static facts about the sensor in its configured mode."""

    name: str
    shutter: ShutterType
    width: int
    height: int
    rows_read_out: int
    readout_direction: ReadoutDirection
    color: bool


@dataclass(frozen=True)
class CameraConfig:
    """What the daemon asks of a camera. Zero exposure or gain means "leave as is"."""

    width: int
    height: int
    fps: float
    exposure_us: float
    iso_gain: float = 100.0
    trigger_mode: TriggerMode = TriggerMode.FREE_RUN
    frames_to_discard: int = 0  # first frames of a burst known to be bad


@dataclass
class Frame:
    """One delivered frame.

    ``image`` is (H, W) for mono or (H, W, 3) for colour, uint8, and may be a view into
    the backend's buffer (not copied). ``sequence`` increases by one per frame the sensor
    produced, so a gap means frames were dropped. Timestamps: ``device_time_ns`` on the
    camera's clock at the exposure point named by ``timestamp_reference``; ``host_time_ns``
    the same instant on the host monotonic clock.
    """

    image: np.ndarray
    sequence: int
    device_time_ns: int
    host_time_ns: int
    exposure_us: float
    sensor: SensorInfo
    timestamp_reference: str = "exposure_start"
    bad: bool = False  # the sensor flagged this frame as corrupt (e.g. irregular FSIN)
    # Non-empty: the sensor exposed this frame but its pixels were lost on the way to the
    # host, and why (e.g. "host_behind": the host fell behind a bounded queue); no image.
    lost: str = ""
    extra: dict = field(default_factory=dict)


class CameraError(Exception):
    """Base class of every camera error."""


class CameraNotFoundError(CameraError):
    """The requested camera (serial, socket, sensor) is not connected."""


class ConfigurationRefusedError(CameraError):
    """The camera refused a configuration; the message names the value and the fix."""


class NoFramesError(CameraError):
    """The camera is armed for external triggering but delivers no frames."""


class DisconnectedError(CameraError):
    """The camera went away while in use."""
