"""Calibration of the rig: the timing model, the fits, the calibration files, registration.

The public API, loaded lazily so that ``import calibration.timing_model`` (which every
layer above needs) does not pull in OpenCV: a name below is imported from its module the
first time it is used (``from calibration import calibrate_intrinsics``).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "timing_model": (
        "OutputGeometry",
        "ReadoutDirection",
        "anchor_from_trigger_times",
        "anchor_row_from_delay",
        "gs_delay_for_row_us",
        "output_row_to_sensor_row",
        "sensor_row_to_output_row",
    ),
    "model": ("CameraIntrinsics", "ImuCalibration", "RigCalibration", "TimingCalibration"),
    "store": ("CalibrationStore", "StoreError", "load_calibration"),
    "geometry": ("SessionGeometry", "session_geometry"),
    "registration": ("OutputCrop", "RegistrationMaps", "build_maps"),
    "charuco": ("BoardSpec", "CalibrationInputError"),
    "intrinsics": ("IntrinsicsResult", "calibrate_intrinsics"),
    "homography": ("HomographyResult", "calibrate_homography"),
    "led_timing": ("TimingCalibrationError", "TimingResult", "fit_timing", "plan_sweep"),
    "imu": ("CameraIntervals", "GyroSamples", "ImuCalibrationError", "ImuFit", "calibrate_imu"),
    "frame_rotation": ("FrameRotation", "frame_rotation"),
    "distortion": ("distort_pixels", "undistort_pixels"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str) -> Any:
    """Import a public name from its module on first use."""
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'calibration' has no attribute {name!r}")
    return getattr(importlib.import_module(f"calibration.{module}"), name)
