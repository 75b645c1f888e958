"""The sensor types an OAK rig uses: shutter, colour, readout modes and supported triggers.

The static mode table follows the Luxonis sensor docs (docs/hardware.md); a connected
device's reported modes take precedence (see ``rig.backends.oak.camera``).
"""

from __future__ import annotations

from dataclasses import dataclass

from calibration.timing_model import ReadoutDirection
from rig.backends.base import ConfigurationRefusedError, SensorInfo, ShutterType, TriggerMode


@dataclass(frozen=True)
class SensorMode:
    """One sensor readout mode: output size equals the rows/columns read out."""

    width: int
    height: int
    min_fps: float
    max_fps: float


@dataclass(frozen=True)
class SensorModel:
    """Static facts about a sensor type and the trigger modes its depthai driver supports."""

    name: str
    shutter: ShutterType
    color: bool
    trigger_modes: frozenset[TriggerMode]
    modes: tuple[SensorMode, ...]
    snapshot_broken_sizes: tuple[tuple[int, int], ...] = ()


_RS_MODES = (  # Luxonis sensor docs; a connected device's reported modes take precedence
    SensorMode(1920, 1080, 1.0, 60.0),
    SensorMode(3840, 2160, 1.0, 30.0),
    SensorMode(4056, 3040, 1.0, 30.0),
)
_RS_TRIGGERS = frozenset({TriggerMode.FREE_RUN, TriggerMode.CONTINUOUS_SYNC})

SENSORS: dict[str, SensorModel] = {
    "IMX378": SensorModel("IMX378", ShutterType.ROLLING, True, _RS_TRIGGERS, _RS_MODES),
    "IMX477": SensorModel("IMX477", ShutterType.ROLLING, True, _RS_TRIGGERS, _RS_MODES),
    "OV9282": SensorModel(
        "OV9282",
        ShutterType.GLOBAL,
        False,
        frozenset(TriggerMode),
        (
            SensorMode(1280, 800, 1.0, 120.0),
            SensorMode(1280, 720, 1.0, 120.0),
            SensorMode(640, 400, 1.0, 120.0),
        ),
        snapshot_broken_sizes=((640, 400),),  # luxonis/depthai-core#897: no frames at 400P
    ),
    "AR0234": SensorModel(
        "AR0234",
        ShutterType.GLOBAL,
        True,
        frozenset(TriggerMode),  # Luxonis "Frame Synchronization": continuous and snapshot
        (SensorMode(1920, 1200, 1.0, 60.0),),
    ),
}


def sensor_model(sensor_name: str) -> SensorModel:
    """Return the model of a sensor by name (case-insensitive); refuse unknown sensors."""
    try:
        return SENSORS[sensor_name.upper()]
    except KeyError:
        raise ConfigurationRefusedError(
            f"unknown sensor {sensor_name!r}; supported: {', '.join(SENSORS)}"
        ) from None


def sensor_info(
    sensor_name: str,
    width: int,
    height: int,
    readout_direction: ReadoutDirection = ReadoutDirection.TOP_DOWN,
) -> SensorInfo:
    """SensorInfo for a sensor in the mode of the given size (rows read out = mode height)."""
    model = sensor_model(sensor_name)
    return SensorInfo(
        name=model.name,
        shutter=model.shutter,
        width=width,
        height=height,
        rows_read_out=height,
        readout_direction=readout_direction,
        color=model.color,
    )
