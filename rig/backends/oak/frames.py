"""depthai ImgFrame -> Frame: image view, sequence and timestamps on both clocks.

depthai stamps a frame at MIPI start of frame, i.e. at the end of the exposure (of the first
row, for RS); ``getTimestamp()`` is on the host steady clock (``time.monotonic_ns`` on
Linux), ``getTimestampDevice()`` on the device clock. Both come as ``datetime.timedelta``,
so their resolution is 1 us.
"""

from __future__ import annotations

import datetime
import enum
from typing import TYPE_CHECKING

import numpy as np

from rig.backends.base import Frame, SensorInfo

if TYPE_CHECKING:
    import depthai


class ExposurePoint(enum.Enum):
    """Instant of the exposure a timestamp refers to (for RS: of the first row read out)."""

    START = "exposure_start"
    MIDDLE = "exposure_middle"
    END = "exposure_end"


def timedelta_to_ns(value: datetime.timedelta) -> int:
    """Exact integer nanoseconds of a timedelta (depthai timestamps have 1 us resolution)."""
    return ((value.days * 86_400 + value.seconds) * 1_000_000 + value.microseconds) * 1000


_POINT_FRACTION = {ExposurePoint.START: 0.0, ExposurePoint.MIDDLE: 0.5, ExposurePoint.END: 1.0}


def shift_exposure_point_ns(
    time_ns: int, exposure_us: float, from_point: ExposurePoint, to_point: ExposurePoint
) -> int:
    """Move a timestamp from one exposure point to another, given the exposure time."""
    delta = _POINT_FRACTION[to_point] - _POINT_FRACTION[from_point]
    return time_ns + round(delta * exposure_us * 1000)


def device_to_host_offset_ns(host_time_ns: int, device_time_ns: int) -> int:
    """Offset to add to device-clock times to get host-monotonic times (from one frame)."""
    return host_time_ns - device_time_ns


def luma_plane(img: depthai.ImgFrame) -> np.ndarray:
    """The Y plane of a GRAY8 or NV12 frame as an (H, W) view of the frame's buffer.

    Rows lie ``getStride()`` bytes apart, which exceeds the width when the device pads its
    buffers. ``getData()`` is a view of the buffer, so nothing is copied (``getFrame()``
    copies).
    """
    width, height, stride = img.getWidth(), img.getHeight(), img.getStride()
    return img.getData()[: height * stride].reshape(height, stride)[:, :width]


def frame_from_imgframe(
    img: depthai.ImgFrame, sensor: SensorInfo, point: ExposurePoint, discarded_per_trigger: int
) -> Frame:
    """Convert an ImgFrame to a Frame stamped at ``point`` on both clocks.

    The raw depthai stamp (CameraExposureOffset.END, the MIPI start of frame) is read
    explicitly and shifted by the frame's own exposure time.
    """
    import depthai as dai

    exposure_us = timedelta_to_ns(img.getExposureTime()) / 1000
    host_end_ns = timedelta_to_ns(img.getTimestamp(dai.CameraExposureOffset.END))
    device_end_ns = timedelta_to_ns(img.getTimestampDevice(dai.CameraExposureOffset.END))
    host_ns = shift_exposure_point_ns(host_end_ns, exposure_us, ExposurePoint.END, point)
    device_ns = shift_exposure_point_ns(device_end_ns, exposure_us, ExposurePoint.END, point)
    if not sensor.color and img.getType() in (dai.ImgFrame.Type.GRAY8, dai.ImgFrame.Type.NV12):
        image = luma_plane(img)
    else:
        image = img.getCvFrame()  # BGR (H, W, 3)
    return Frame(
        image=image,
        sequence=img.getSequenceNum(),
        device_time_ns=device_ns,
        host_time_ns=host_ns,
        exposure_us=exposure_us,
        sensor=sensor,
        timestamp_reference=point.value,
        extra={
            "iso": img.getSensitivity(),
            "device_to_host_offset_ns": device_to_host_offset_ns(host_ns, device_ns),
            "frames_discarded_per_trigger": discarded_per_trigger,
            "fsync": img.getFsync().name,  # the frame-sync mode it was taken in (rig doctor)
        },
    )
