"""depthai 3.x backend for an OAK-FFC rig: a rolling-shutter and a global-shutter sensor, and
the board's IMU.

Modules by idea: ``sensors`` (sensor types and modes), ``planning`` (CameraConfig -> depthai
settings), ``fsin`` (trigger-net wiring checks), ``frames`` (ImgFrame -> Frame, timestamps),
``errors`` (depthai errors -> camera and IMU errors), ``device`` (one OAK and its pipeline),
``camera`` (the CameraBackend of one socket), ``imu`` (the ImuBackend of the board's IMU),
``depthai_api`` (every depthai attribute used).

Everything that needs no device is a pure function, tested without hardware. ``depthai`` is
imported lazily (1.2 s, 240 MB): never at module import. Facts used here are collected in
``docs/hardware.md``.
"""

from rig.backends.oak.camera import DepthaiCameraBackend
from rig.backends.oak.device import DepthaiDevice, list_devices
from rig.backends.oak.errors import map_depthai_error, no_frames_message
from rig.backends.oak.frames import ExposurePoint, frame_from_imgframe
from rig.backends.oak.fsin import check_fsin_wiring
from rig.backends.oak.imu import DepthaiImuBackend
from rig.backends.oak.planning import DepthaiCameraPlan, plan_camera
from rig.backends.oak.sensors import SENSORS, SensorMode, SensorModel, sensor_info, sensor_model

__all__ = [
    "SENSORS",
    "DepthaiCameraBackend",
    "DepthaiCameraPlan",
    "DepthaiDevice",
    "DepthaiImuBackend",
    "ExposurePoint",
    "SensorMode",
    "SensorModel",
    "check_fsin_wiring",
    "frame_from_imgframe",
    "list_devices",
    "map_depthai_error",
    "no_frames_message",
    "plan_camera",
    "sensor_info",
    "sensor_model",
]
