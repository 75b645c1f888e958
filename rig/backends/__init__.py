"""Camera backends: the protocol every camera implements, and the backends a config can name.

Read ``base`` first (the camera protocol, Frame, SensorInfo, TriggerMode, the errors), then
``registry`` (the backends by name and ``open_devices``). The backends themselves are the
subpackages ``sim`` (the simulated rig) and ``oak`` (Luxonis OAK through depthai), imported
only when used.
"""

from rig.backends.base import (
    CameraBackend,
    CameraConfig,
    CameraError,
    CameraNotFoundError,
    ConfigurationRefusedError,
    DisconnectedError,
    Frame,
    NoFramesError,
    SensorInfo,
    ShutterType,
    TriggerMode,
)
from rig.backends.registry import BACKENDS, Backend, Devices, backend_named, open_devices

__all__ = [
    "BACKENDS",
    "Backend",
    "CameraBackend",
    "CameraConfig",
    "CameraError",
    "CameraNotFoundError",
    "ConfigurationRefusedError",
    "Devices",
    "DisconnectedError",
    "Frame",
    "NoFramesError",
    "SensorInfo",
    "ShutterType",
    "TriggerMode",
    "backend_named",
    "open_devices",
]
