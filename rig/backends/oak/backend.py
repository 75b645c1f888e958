"""depthai 3.x backend for an OAK-FFC rig: a rolling-shutter and a global-shutter sensor.

The RS sensor (IMX378 / IMX477) runs in continuous FSIN sync (``FrameSyncMode.INPUT``, pulses at
exactly the configured rate); the GS sensor (OV9282 / AR0234) runs in snapshot mode
(``setExternalTrigger``), one frame per trigger edge. Both are driven by the sync MCU.

Everything that needs no device is a pure function (configuration plan, FSIN wiring check,
timestamp arithmetic, error mapping, sensor info, frame conversion) so it is tested without
hardware. ``depthai`` is imported lazily (1.2 s, 240 MB): never at module import.

Facts used here are collected in ``docs/hardware.md``.
Timestamps: depthai stamps a frame at MIPI start of frame, i.e. at the end of the exposure (of
the first row, for RS); ``getTimestamp()`` is on the host steady clock (``time.monotonic_ns``
on Linux), ``getTimestampDevice()`` on the device clock. Both come as ``datetime.timedelta``,
so their resolution is 1 us.
"""

from __future__ import annotations

import contextlib
import datetime
import enum
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from rig.backends.base import (
    CameraConfig,
    CameraError,
    CameraNotFoundError,
    ConfigurationRefusedError,
    DisconnectedError,
    Frame,
    NoFramesError,
    ReadoutDirection,
    SensorInfo,
    ShutterType,
    TriggerMode,
)

if TYPE_CHECKING:
    import depthai

# Every depthai attribute path this module touches; tests resolve each on the installed package.
DEPTHAI_ATTRIBUTES_USED: tuple[str, ...] = (
    "BoardConfig.GPIO",
    "BoardConfig.GPIO.Direction.OUTPUT",
    "BoardConfig.GPIO.Level.LOW",
    "CameraBoardSocket",
    "CameraControl",
    "CameraControl.FrameSyncMode.INPUT",
    "CameraControl.setExternalTrigger",
    "CameraControl.setFrameSyncMode",
    "CameraControl.setManualExposure",
    "CameraExposureOffset.END",
    "Device",
    "Device.Config",
    "Device.getAllAvailableDevices",
    "Device.getAllConnectedDevices",
    "Device.getCameraSensorNames",
    "Device.getConnectedCameraFeatures",
    "Device.isClosed",
    "Device.close",
    "Device.readCalibration2",
    "CalibrationHandler.getEepromData",
    "EepromData.boardName",
    "EepromData.boardRev",
    "CameraFeatures.socket",
    "CameraFeatures.configs",
    "CameraSensorConfig.width",
    "CameraSensorConfig.height",
    "CameraSensorConfig.minFps",
    "CameraSensorConfig.maxFps",
    "DeviceInfo.getDeviceId",
    "DeviceInfo.state",
    "ImgFrame.Type.NV12",
    "ImgFrame.getExposureTime",
    "ImgFrame.getFrame",
    "ImgFrame.getCvFrame",
    "ImgFrame.getHeight",
    "ImgFrame.getSensitivity",
    "ImgFrame.getSequenceNum",
    "ImgFrame.getTimestamp",
    "ImgFrame.getTimestampDevice",
    "ImgFrame.getType",
    "ImgFrame.getWidth",
    "MessageQueue.get",
    "MessageQueue.QueueException",
    "InputQueue.send",
    "Node.Input.createInputQueue",
    "Node.Output.createOutputQueue",
    "Pipeline",
    "Pipeline.create",
    "Pipeline.isRunning",
    "Pipeline.remove",
    "Pipeline.start",
    "Pipeline.stop",
    "node.Camera",
    "node.Camera.build",
    "node.Camera.initialControl",
    "node.Camera.inputControl",
    "node.Camera.requestOutput",
)

NO_FRAMES_TIMEOUT_S = 1.5
OUTPUT_QUEUE_SIZE = 8  # non-blocking: when the host falls behind the oldest frames are dropped
ISO_RANGE = (100, 1600)  # "usual range 100..1600" (depthai CameraControl.setManualExposure)
MIN_EXPOSURE_US = 1.0
SOCKET_NAMES = ("CAM_A", "CAM_B", "CAM_C", "CAM_D", "CAM_E", "CAM_F", "CAM_G", "CAM_H")

# OAK-FFC-4P (board "DD2090"): CAM_A/CAM_D share the FSIN_4LANE net, CAM_B/CAM_C FSIN_2LANE.
# A MyriadX GPIO (FSIN_MODE_SELECT) ties the two nets together when high: GPIO 6 up to R5,
# GPIO 38 from R6 (pulled up, i.e. tied, by default on R7). Source: Luxonis "OAK-FFC-4P FSIN"
# docs and the Luxonis FSYNC GPIO script (FSIN_2LANE = GPIO 41 = COM_AUX_IO2, FSIN_4LANE =
# GPIO 40 up to R5 / 42 from R6).
FFC4P_BOARD_NAME = "DD2090"
FSIN_GROUPS = {
    "CAM_A": "FSIN_4LANE",
    "CAM_D": "FSIN_4LANE",
    "CAM_B": "FSIN_2LANE",
    "CAM_C": "FSIN_2LANE",
}
FSIN_NET_NOTES = {
    "FSIN_4LANE": "net FSIN_4LANE, MyriadX GPIO 40 up to R5 / GPIO 42 from R6",
    "FSIN_2LANE": "net FSIN_2LANE, MyriadX GPIO 41 = COM_AUX_IO2",
}


class ExposurePoint(enum.Enum):
    """Instant of the exposure a timestamp refers to (for RS: of the first row read out)."""

    START = "exposure_start"
    MIDDLE = "exposure_middle"
    END = "exposure_end"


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
        frozenset({TriggerMode.FREE_RUN, TriggerMode.SNAPSHOT}),  # continuous: "strange"
        (SensorMode(1920, 1200, 1.0, 60.0),),
    ),
}


@dataclass(frozen=True)
class DepthaiCameraPlan:
    """The concrete depthai settings for one camera, derived from a CameraConfig."""

    socket: str
    sensor: str
    width: int
    height: int
    fps: float
    trigger_mode: TriggerMode
    frame_sync_input: bool  # CameraControl.setFrameSyncMode(FrameSyncMode.INPUT)
    trigger_burst_frames: int  # setExternalTrigger(numFramesBurst, ...); 0 = not snapshot
    trigger_discard_frames: int  # setExternalTrigger(..., numFramesDiscard)
    host_discard_frames: int  # frames dropped on the host after start (non-snapshot modes)
    manual_exposure_us: int  # 0 = auto exposure
    iso: int

    @property
    def frame_period_us(self) -> float:
        """Frame period at the configured rate, in microseconds."""
        return 1e6 / self.fps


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


def plan_camera(
    config: CameraConfig,
    sensor_name: str,
    socket: str,
    device_modes: tuple[SensorMode, ...] | None = None,
) -> DepthaiCameraPlan:
    """Map a CameraConfig onto depthai settings, refusing impossible combinations.

    ``device_modes`` are the modes the connected device reports; without them the static
    table in SENSORS is used. The output size must equal a sensor mode, so the rows read out
    (and the RS line time) are known exactly rather than chosen by depthai.
    """
    model = sensor_model(sensor_name)
    if socket not in SOCKET_NAMES:
        raise ConfigurationRefusedError(
            f"unknown socket {socket!r}; use one of {', '.join(SOCKET_NAMES)}"
        )
    mode = _find_mode(model, config, device_modes or model.modes)
    _check_trigger(model, config)
    if config.trigger_mode is TriggerMode.SNAPSHOT and (mode.width, mode.height) in (
        model.snapshot_broken_sizes
    ):
        raise ConfigurationRefusedError(
            f"{model.name} delivers no snapshot frames at {mode.width}x{mode.height} "
            "(luxonis/depthai-core#897); use 1280x800 or 1280x720"
        )
    if not mode.min_fps <= config.fps <= mode.max_fps:
        raise ConfigurationRefusedError(
            f"fps {config.fps:g} is out of range for {model.name} at "
            f"{mode.width}x{mode.height}; use {mode.min_fps:g}..{mode.max_fps:g} fps"
        )
    exposure_us, iso = _check_exposure(model, config)
    if config.frames_to_discard < 0:
        raise ConfigurationRefusedError(
            f"frames_to_discard {config.frames_to_discard} is negative; use 0 or more"
        )
    snapshot = config.trigger_mode is TriggerMode.SNAPSHOT
    return DepthaiCameraPlan(
        socket=socket,
        sensor=model.name,
        width=mode.width,
        height=mode.height,
        fps=config.fps,
        trigger_mode=config.trigger_mode,
        frame_sync_input=config.trigger_mode is TriggerMode.CONTINUOUS_SYNC,
        trigger_burst_frames=1 + config.frames_to_discard if snapshot else 0,
        trigger_discard_frames=config.frames_to_discard if snapshot else 0,
        host_discard_frames=0 if snapshot else config.frames_to_discard,
        manual_exposure_us=exposure_us,
        iso=iso,
    )


def _find_mode(
    model: SensorModel, config: CameraConfig, modes: tuple[SensorMode, ...]
) -> SensorMode:
    for mode in modes:
        if (mode.width, mode.height) == (config.width, config.height):
            return mode
    sizes = ", ".join(f"{m.width}x{m.height}" for m in modes)
    raise ConfigurationRefusedError(
        f"resolution {config.width}x{config.height} is not a {model.name} sensor mode; "
        f"use one of {sizes} (crop/resize after capture)"
    )


def _check_trigger(model: SensorModel, config: CameraConfig) -> None:
    if config.trigger_mode in model.trigger_modes:
        return
    if config.trigger_mode is TriggerMode.SNAPSHOT:
        raise ConfigurationRefusedError(
            f"{model.name} (rolling shutter) supports only continuous FSIN sync, not snapshot "
            "triggering; use trigger_mode=CONTINUOUS_SYNC with FSIN pulses at the configured "
            "fps, or put an OV9282 / AR0234 on this socket for snapshot mode"
        )
    raise ConfigurationRefusedError(
        f"{model.name} does not support {config.trigger_mode.value} (continuous FSIN sync "
        "misbehaves on AR0234 per Luxonis); use trigger_mode=SNAPSHOT"
    )


def _check_exposure(model: SensorModel, config: CameraConfig) -> tuple[int, int]:
    if config.exposure_us == 0 and config.trigger_mode is TriggerMode.FREE_RUN:
        return 0, 0  # auto exposure, free-running bring-up only
    if config.exposure_us <= 0 or config.iso_gain <= 0:
        raise ConfigurationRefusedError(
            f"exposure_us={config.exposure_us:g} / iso_gain={config.iso_gain:g}: "
            "a manual exposure needs both, and triggered modes need a manual exposure (the "
            f"timing model needs it before arming); set exposure_us >= {MIN_EXPOSURE_US:g} "
            "and iso_gain in "
            f"{ISO_RANGE[0]}..{ISO_RANGE[1]}"
        )
    period_us = 1e6 / config.fps
    if config.exposure_us >= period_us:
        raise ConfigurationRefusedError(
            f"exposure {config.exposure_us:g} us is not shorter than the frame period "
            f"{period_us:.1f} us at {config.fps:g} fps; shorten the exposure or lower the fps"
        )
    if config.exposure_us < MIN_EXPOSURE_US:
        raise ConfigurationRefusedError(
            f"exposure {config.exposure_us:g} us is below {MIN_EXPOSURE_US:g} us; lengthen it"
        )
    if not ISO_RANGE[0] <= config.iso_gain <= ISO_RANGE[1]:
        raise ConfigurationRefusedError(
            f"iso_gain {config.iso_gain:g} is out of range for {model.name}; "
            f"use {ISO_RANGE[0]}..{ISO_RANGE[1]}"
        )
    return round(config.exposure_us), round(config.iso_gain)


def fsin_group(socket: str) -> str:
    """FSIN net a socket's sensor is wired to on the OAK-FFC-4P (else the socket itself)."""
    return FSIN_GROUPS.get(socket, socket)


def parse_board_revision(board_rev: str) -> int | None:
    """Revision number from an EEPROM board revision such as "R7M1E7" (None if unparsable)."""
    if len(board_rev) >= 2 and board_rev[0] == "R" and board_rev[1].isdigit():
        return int(board_rev[1])
    return None


def fsin_split_gpio(board_revision: int) -> int:
    """MyriadX GPIO that ties FSIN_4LANE to FSIN_2LANE on an OAK-FFC-4P of this revision."""
    return 6 if board_revision <= 5 else 38


def check_fsin_wiring(
    plans: list[DepthaiCameraPlan], board_name: str, board_revision: int | None, split: bool
) -> None:
    """Refuse camera plans whose external triggers would reach each other's sensors.

    Two triggered sensors on one FSIN net get each other's pulses; on an OAK-FFC-4P the two
    nets are tied unless ``split`` (FSIN_MODE_SELECT driven low at boot) is configured.
    """
    triggered = [p for p in plans if p.trigger_mode is not TriggerMode.FREE_RUN]
    for i, first in enumerate(triggered):
        for second in triggered[i + 1 :]:
            if fsin_group(first.socket) == fsin_group(second.socket):
                raise ConfigurationRefusedError(
                    f"{first.socket} and {second.socket} share the FSIN net "
                    f"{fsin_group(first.socket)}, so each would see the other's trigger "
                    "pulses; put the RS on CAM_A or CAM_D and the GS on CAM_B or CAM_C"
                )
    if len(triggered) > 1 and board_name == FFC4P_BOARD_NAME and not split:
        rev = "<R number on the board>" if board_revision is None else board_revision
        raise ConfigurationRefusedError(
            "OAK-FFC-4P: FSIN_4LANE and FSIN_2LANE may be tied together (FSIN_MODE_SELECT, "
            "GPIO 6 up to R5, GPIO 38 from R6, pulled up on R7); open the device with "
            f"DepthaiDevice(ffc4p_board_revision={rev}) so the backend drives it low"
        )


def apply_plan_to_control(control: depthai.CameraControl, plan: DepthaiCameraPlan) -> None:
    """Write a plan's sync mode, trigger and manual exposure into a CameraControl."""
    import depthai as dai

    if plan.frame_sync_input:
        control.setFrameSyncMode(dai.CameraControl.FrameSyncMode.INPUT)
    if plan.trigger_burst_frames:
        control.setExternalTrigger(plan.trigger_burst_frames, plan.trigger_discard_frames)
    if plan.manual_exposure_us:
        control.setManualExposure(plan.manual_exposure_us, plan.iso)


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
    if img.getType() == dai.ImgFrame.Type.NV12 and not sensor.color:
        image = img.getFrame()[: img.getHeight(), : img.getWidth()]  # the Y plane, a view
    else:
        image = img.getCvFrame()  # BGR (H, W, 3) for colour, or converted grey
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
        },
    )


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


def list_devices() -> list[str]:
    """Describe every OAK device visible to depthai ("<id> (<state>)")."""
    import depthai as dai

    return [
        f"{info.getDeviceId()} ({info.state.name})" for info in dai.Device.getAllConnectedDevices()
    ]


class DepthaiDevice:
    """One OAK device and its pipeline, shared by the camera backends on its sockets.

    depthai 3 builds a pipeline once: every backend on the device is configured before the
    first ``start()``, which starts the pipeline for all of them. After a stop, close and
    open the backends again to reconfigure. ``ffc4p_board_revision`` (an OAK-FFC-4P's "R7"
    = 7) makes the device boot with FSIN_MODE_SELECT driven low, splitting the FSIN nets of
    CAM_A/CAM_D and CAM_B/CAM_C so the RS and GS can be triggered at different times.
    """

    def __init__(self, device_id: str | None = None, ffc4p_board_revision: int | None = None):
        self.device_id = device_id
        self.ffc4p_board_revision = ffc4p_board_revision
        self.board_name = ""
        self.board_revision: int | None = None
        self._device: Any = None
        self._pipeline: Any = None
        self._users: list[DepthaiCameraBackend] = []
        self._stopped: set[int] = set()

    @property
    def pipeline(self) -> Any:
        """The dai.Pipeline bound to the open device."""
        if self._pipeline is None:
            raise CameraError("device is not open; call open() first")
        return self._pipeline

    @property
    def running(self) -> bool:
        """True while the pipeline runs."""
        return self._pipeline is not None and self._pipeline.isRunning()

    def attach(self, backend: DepthaiCameraBackend) -> Any:
        """Open the device if needed, register a backend and return the dai.Device."""
        if self._device is None:
            self._open()
        if backend not in self._users:
            self._users.append(backend)
        return self._device

    def _open(self) -> None:
        import depthai as dai

        available = dai.Device.getAllAvailableDevices()
        matches = [i for i in available if self.device_id in (None, i.getDeviceId())]
        if not matches:
            wanted = self.device_id or "any OAK device"
            found = ", ".join(list_devices()) or "none"
            raise CameraNotFoundError(f"{wanted} not available; devices found: {found}")
        config = dai.Device.Config()
        if self.ffc4p_board_revision is not None:
            gpio = fsin_split_gpio(self.ffc4p_board_revision)
            config.board.gpio[gpio] = dai.BoardConfig.GPIO(
                dai.BoardConfig.GPIO.Direction.OUTPUT, dai.BoardConfig.GPIO.Level.LOW
            )
        try:
            self._device = dai.Device(config, matches[0])
            self._read_board()
            self._pipeline = dai.Pipeline(self._device)
        except RuntimeError as error:
            self.close()
            raise map_depthai_error(error, f"opening {matches[0].getDeviceId()}") from error
        if self.ffc4p_board_revision not in (None, self.board_revision):
            detected = (self.board_name, self.board_revision)
            self.close()
            raise ConfigurationRefusedError(
                f"ffc4p_board_revision={self.ffc4p_board_revision} but the device reports "
                f"board {detected[0]} rev {detected[1]}; pass the detected revision"
            )

    def _read_board(self) -> None:
        try:
            eeprom = self._device.readCalibration2().getEepromData()
        except RuntimeError:  # no calibration flashed: board unknown
            return
        self.board_name = eeprom.boardName
        self.board_revision = parse_board_revision(eeprom.boardRev)

    def check_wiring(self, plans: list[DepthaiCameraPlan]) -> None:
        """Refuse plans whose triggers would collide on this board's FSIN nets."""
        split = self.ffc4p_board_revision is not None
        check_fsin_wiring(plans, self.board_name, self.board_revision, split)

    def plans(self, excluding: DepthaiCameraBackend) -> list[DepthaiCameraPlan]:
        """Plans of the other configured backends on this device."""
        return [u.plan for u in self._users if u is not excluding and u.plan is not None]

    def start(self, backend: DepthaiCameraBackend) -> None:
        """Start the pipeline (once) when every attached backend is configured."""
        if self.running:
            self._stopped.discard(id(backend))
            return
        unconfigured = [u.socket for u in self._users if u.plan is None]
        if unconfigured:
            raise ConfigurationRefusedError(
                f"configure {', '.join(unconfigured)} before starting: depthai builds the "
                "pipeline for all cameras of a device at once"
            )
        if self._stopped:
            raise ConfigurationRefusedError(
                "the pipeline was stopped; close() and open() the cameras to start again"
            )
        try:
            self.pipeline.start()
        except RuntimeError as error:
            raise map_depthai_error(error, "starting the pipeline") from error

    def stop(self, backend: DepthaiCameraBackend) -> None:
        """Stop the pipeline once every attached backend has asked to stop."""
        self._stopped.add(id(backend))
        if self.running and all(id(u) in self._stopped for u in self._users):
            self.pipeline.stop()

    def detach(self, backend: DepthaiCameraBackend) -> None:
        """Unregister a backend; close the device when none is left."""
        if backend in self._users:
            self._users.remove(backend)
        if not self._users:
            self.close()

    def close(self) -> None:
        """Stop the pipeline and close the device. Safe to call twice, even if unplugged."""
        with contextlib.suppress(RuntimeError):  # a vanished device cannot be closed cleanly
            if self._pipeline is not None and self._pipeline.isRunning():
                self._pipeline.stop()
            if self._device is not None and not self._device.isClosed():
                self._device.close()
        self._device = self._pipeline = None
        self._stopped.clear()


class DepthaiCameraBackend:
    """CameraBackend for one sensor on one socket of an OAK device (see module docstring).

    Pass the same DepthaiDevice to the RS and GS backends when both sensors sit on one board.
    ``no_frames_timeout_s`` bounds how long a triggered camera may stay silent after start
    (and, in continuous sync, between frames) before NoFramesError.
    """

    def __init__(
        self,
        socket: str,
        sensor: str,
        device: DepthaiDevice | None = None,
        exposure_point: ExposurePoint = ExposurePoint.START,
        readout_direction: ReadoutDirection = ReadoutDirection.TOP_DOWN,
        no_frames_timeout_s: float = NO_FRAMES_TIMEOUT_S,
    ):
        self.socket = socket
        self.sensor = sensor_model(sensor).name
        self.device = device or DepthaiDevice()
        self.exposure_point = exposure_point
        self.readout_direction = readout_direction
        self.no_frames_timeout_s = no_frames_timeout_s
        self.plan: DepthaiCameraPlan | None = None
        self._device_modes: tuple[SensorMode, ...] | None = None
        self._info: SensorInfo | None = None
        self._node: Any = None
        self._queue: Any = None
        self._control_queue: Any = None
        self._armed_at_s: float | None = None
        self._last_frame_s: float | None = None
        self._to_discard = 0

    def open(self) -> SensorInfo:
        """Connect and check that the expected sensor is on the socket."""
        import depthai as dai

        device = self.device.attach(self)
        try:
            names = {s.name: n.upper() for s, n in device.getCameraSensorNames().items()}
            features = device.getConnectedCameraFeatures()
        except RuntimeError as error:
            raise map_depthai_error(error, f"reading sensors of {self.socket}") from error
        found = names.get(self.socket)
        if found != self.sensor:
            listing = ", ".join(f"{s}={n}" for s, n in sorted(names.items())) or "none"
            self.close()
            raise CameraNotFoundError(
                f"expected {self.sensor} on {self.socket}, found {found or 'nothing'}; "
                f"sensors connected: {listing}"
            )
        socket = getattr(dai.CameraBoardSocket, self.socket)
        configs = next((f.configs for f in features if f.socket == socket), [])
        modes = tuple(SensorMode(c.width, c.height, c.minFps, c.maxFps) for c in configs)
        self._device_modes = modes or None
        default = (self._device_modes or sensor_model(self.sensor).modes)[0]
        self._info = sensor_info(self.sensor, default.width, default.height, self.readout_direction)
        return self._info

    def configure(self, config: CameraConfig) -> None:
        """Build this camera's pipeline nodes; only before the device's pipeline starts."""
        import depthai as dai

        if self.device.running:
            raise ConfigurationRefusedError(
                f"{self.socket}: the pipeline is running; stop(), close() and open() first"
            )
        plan = plan_camera(config, self.sensor, self.socket, self._device_modes)
        self.device.check_wiring([*self.device.plans(excluding=self), plan])
        pipeline = self.device.pipeline
        if self._node is not None:
            pipeline.remove(self._node)
        try:
            node = pipeline.create(dai.node.Camera).build(
                getattr(dai.CameraBoardSocket, plan.socket),
                sensorResolution=(plan.width, plan.height),
                sensorFps=plan.fps,
            )
            apply_plan_to_control(node.initialControl, plan)
            output = node.requestOutput(
                (plan.width, plan.height), dai.ImgFrame.Type.NV12, fps=plan.fps
            )
            self._queue = output.createOutputQueue(maxSize=OUTPUT_QUEUE_SIZE, blocking=False)
            self._control_queue = node.inputControl.createInputQueue()
        except RuntimeError as error:
            raise map_depthai_error(error, f"configuring {self.socket}") from error
        self._node = node
        self.plan = plan
        self._info = sensor_info(self.sensor, plan.width, plan.height, self.readout_direction)

    def start(self) -> None:
        """Start the device pipeline if needed and arm this camera's no-frames watchdog."""
        if self.plan is None:
            raise ConfigurationRefusedError(f"{self.socket}: configure() before start()")
        self.device.start(self)
        if self.plan.manual_exposure_us:
            # Luxonis' snapshot example sends manual exposure at runtime, as the initial
            # control did not always take effect in trigger mode.
            import depthai as dai

            control = dai.CameraControl()
            control.setManualExposure(self.plan.manual_exposure_us, self.plan.iso)
            self._send_control(control)
        self._armed_at_s = time.monotonic()
        self._last_frame_s = None
        self._to_discard = self.plan.host_discard_frames

    def _send_control(self, control: Any) -> None:
        try:
            self._control_queue.send(control)
        except RuntimeError as error:
            raise map_depthai_error(error, f"controlling {self.socket}") from error

    def get_frame(self, timeout_s: float) -> Frame | None:
        """Next frame, None on timeout; NoFramesError / DisconnectedError as documented."""
        import depthai as dai

        if self._armed_at_s is None or self.plan is None or self._info is None:
            raise CameraError(f"{self.socket}: start() before get_frame()")
        deadline = time.monotonic() + timeout_s
        while True:
            remaining_s = max(0.0, deadline - time.monotonic())
            try:
                img = self._queue.get(datetime.timedelta(seconds=remaining_s))
            except (RuntimeError, dai.MessageQueue.QueueException) as error:
                raise map_depthai_error(error, f"reading {self.socket}") from error
            if img is None:
                if not self.device.running:
                    raise DisconnectedError(f"{self.socket}: the depthai pipeline stopped")
                self._check_silence(self.plan, self._armed_at_s)
                return None
            self._last_frame_s = time.monotonic()
            if self._to_discard > 0:
                self._to_discard -= 1
                continue
            return frame_from_imgframe(
                img, self._info, self.exposure_point, self.plan.trigger_discard_frames
            )

    def _check_silence(self, plan: DepthaiCameraPlan, armed_at_s: float) -> None:
        if plan.trigger_mode is TriggerMode.FREE_RUN:
            return
        if self._last_frame_s is not None and plan.trigger_mode is TriggerMode.SNAPSHOT:
            return  # snapshot: silence after frames means the MCU paused, not a fault
        since_s = armed_at_s if self._last_frame_s is None else self._last_frame_s
        waited_s = time.monotonic() - since_s
        if waited_s >= self.no_frames_timeout_s:
            raise NoFramesError(no_frames_message(plan, waited_s))

    def stop(self) -> None:
        """Stop this camera; the device pipeline stops when all its cameras stopped."""
        self._armed_at_s = None
        self.device.stop(self)

    def close(self) -> None:
        """Release this camera (and the device when it was the last). Safe to call twice."""
        self._armed_at_s = None
        self._node = self._queue = self._control_queue = None
        self.plan = None
        self.device.detach(self)
