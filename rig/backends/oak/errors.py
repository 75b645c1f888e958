"""depthai exceptions mapped onto the rig's camera and IMU errors, and the no-frames explanation."""

from __future__ import annotations

from rig.backends.base import (
    CameraError,
    CameraNotFoundError,
    DisconnectedError,
    TriggerMode,
)
from rig.backends.imu import ImuError
from rig.backends.oak.fsin import FSIN_GROUPS, FSIN_NET_NOTES, fsin_group
from rig.backends.oak.planning import DepthaiCameraPlan

_NOT_FOUND_MARKERS = (
    "no available devices",
    "cannot find any device",
    "x_link_device_not_found",
    "not detected on socket",
    "x_link_device_already_in_use",
    "x_link_insufficient_permissions",
)
_DISCONNECT_MARKERS = (
    "x_link_error",
    "x_link_communication",
    "x_link_timeout",
    "communication exception",
    "couldn't read data from stream",
    "couldn't write data to stream",
    "messagequeue was closed",
    "device was disconnected",
    "device already closed",
)


def depthai_errors() -> tuple[type[Exception], ...]:
    """What depthai raises at run time: RuntimeError (XLinkError and the other C++ errors)
    and MessageQueue.QueueException, an Exception of its own (a queue closed under a read or
    a send: the pipeline stopped, or the device went away)."""
    import depthai as dai

    return RuntimeError, dai.MessageQueue.QueueException


def map_depthai_error(error: BaseException, context: str) -> CameraError:
    """Translate a depthai exception into the rig's error types, keeping the original text."""
    text = str(error)
    lowered = text.lower()
    if any(marker in lowered for marker in _NOT_FOUND_MARKERS):
        hint = ""
        if "permission" in lowered:
            hint = " (install the Luxonis udev rules)"
        elif "already_in_use" in lowered:
            hint = " (another process holds the device)"
        return CameraNotFoundError(f"{context}: {text}{hint}")
    if any(marker in lowered for marker in _DISCONNECT_MARKERS):
        return DisconnectedError(
            f"{context}: device connection lost ({text}); check the USB3 cable, hub and power"
        )
    return CameraError(f"{context}: depthai error: {text}")


def map_depthai_imu_error(error: BaseException, context: str) -> ImuError:
    """The same translation for the IMU: an ImuError with the camera mapping's text and fix."""
    return ImuError(str(map_depthai_error(error, context)))


def no_frames_message(plan: DepthaiCameraPlan, waited_s: float) -> str:
    """Explain an armed camera that delivers no frames: wiring, voltage, sensor mode."""
    pin = f"FSIN pin of the {plan.socket} camera module"
    if plan.socket in FSIN_GROUPS:
        pin += f" ({FSIN_NET_NOTES[fsin_group(plan.socket)]} on the OAK-FFC-4P)"
    if plan.trigger_mode is TriggerMode.CONTINUOUS_SYNC:
        mode = (
            f"continuous FSIN sync needs pulses at exactly {plan.fps:g} Hz "
            "(irregular pulses give bad or no frames)"
        )
    else:
        mode = "snapshot needs a rising edge per frame"
    return (
        f"{plan.socket} ({plan.sensor}, {plan.trigger_mode.value}) armed but no frame for "
        f"{waited_s:.1f} s. Check: (1) wiring: the MCU trigger line must reach the {pin}, "
        "with a common ground to the OAK; (2) voltage: FSIN is 1.8 V logic, a 3.3 V MCU "
        "(e.g. RP2040) needs a level shifter, probe FSIN at the camera connector; (3) sensor "
        f"mode: {mode}; IMX378/IMX477 support only continuous sync, snapshot needs "
        "OV9282 or AR0234; (4) the MCU is armed and firing."
    )
