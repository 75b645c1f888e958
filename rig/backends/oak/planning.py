"""From a CameraConfig to concrete depthai settings, refusing impossible combinations.

The plan is a pure function of the config, the sensor and the socket (tested without
hardware); ``apply_plan_to_control`` writes it into a depthai CameraControl.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from rig.backends.base import CameraConfig, ConfigurationRefusedError, TriggerMode
from rig.backends.oak.sensors import SensorMode, SensorModel, sensor_model

if TYPE_CHECKING:
    import depthai

ISO_RANGE = (100, 1600)  # "usual range 100..1600" (depthai CameraControl.setManualExposure)
MIN_EXPOSURE_US = 1.0
SOCKET_NAMES = ("CAM_A", "CAM_B", "CAM_C", "CAM_D", "CAM_E", "CAM_F", "CAM_G", "CAM_H")


@dataclass(frozen=True)
class DepthaiCameraPlan:
    """The concrete depthai settings for one camera, derived from a CameraConfig."""

    socket: str
    sensor: str
    width: int
    height: int
    fps: float  # the trigger rate (continuous sync) or the capture rate
    sensor_fps: float  # the rate the sensor runs at (snapshot: the mode's maximum)
    output_fps: float | None  # the output's fps cap; None = uncapped (snapshot)
    trigger_mode: TriggerMode
    frame_sync_mode: str  # a CameraControl.FrameSyncMode name, always set explicitly
    frame_type: str  # the ImgFrame.Type requested: GRAY8 from a mono sensor, NV12 from colour
    trigger_burst_frames: int  # setExternalTrigger(numFramesBurst, ...); 0 = not snapshot
    trigger_discard_frames: int  # setExternalTrigger(..., numFramesDiscard)
    host_discard_frames: int  # frames dropped on the host after start (non-snapshot modes)
    manual_exposure_us: int  # 0 = auto exposure
    iso: int

    @property
    def frame_period_us(self) -> float:
        """Frame period at the configured rate, in microseconds."""
        return 1e6 / self.fps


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
        # Snapshot triggers may come closer than one capture period (anchors 0.5 then 0.0
        # are half a period apart): the sensor runs at its fastest, the output is not capped.
        sensor_fps=mode.max_fps if snapshot else config.fps,
        output_fps=None if snapshot else config.fps,
        trigger_mode=config.trigger_mode,
        frame_sync_mode=_frame_sync_mode(config.trigger_mode),
        frame_type="NV12" if model.color else "GRAY8",
        trigger_burst_frames=1 + config.frames_to_discard if snapshot else 0,
        trigger_discard_frames=config.frames_to_discard if snapshot else 0,
        host_discard_frames=0 if snapshot else config.frames_to_discard,
        manual_exposure_us=exposure_us,
        iso=iso,
    )


def _frame_sync_mode(trigger_mode: TriggerMode) -> str:
    """The FrameSyncMode of a trigger mode; never depthai's default (AUTO in 3.12).

    AUTO may make a sensor drive FSYNC (on the OAK-FFC-4P's CAM_B/CAM_C pair) against the
    MCU: both triggered modes take FSIN as an input, a free-running sensor ignores it.
    """
    return "OFF" if trigger_mode is TriggerMode.FREE_RUN else "INPUT"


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
    """Refuse a trigger mode the sensor's depthai driver lacks (here: snapshot on an RS)."""
    if config.trigger_mode in model.trigger_modes:
        return
    supported = " and ".join(sorted(mode.value for mode in model.trigger_modes))
    raise ConfigurationRefusedError(
        f"{model.name} ({model.shutter.value} shutter) supports only {supported}, not "
        f"{config.trigger_mode.value} triggering; use trigger_mode=CONTINUOUS_SYNC with FSIN "
        "pulses at the configured fps, or put an OV9282 / AR0234 on this socket for snapshot "
        "mode"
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


def apply_plan_to_control(control: depthai.CameraControl, plan: DepthaiCameraPlan) -> None:
    """Write a plan's sync mode, trigger and manual exposure into a CameraControl."""
    import depthai as dai

    control.setFrameSyncMode(getattr(dai.CameraControl.FrameSyncMode, plan.frame_sync_mode))
    if plan.trigger_burst_frames:
        control.setExternalTrigger(plan.trigger_burst_frames, plan.trigger_discard_frames)
    if plan.manual_exposure_us:
        control.setManualExposure(plan.manual_exposure_us, plan.iso)
