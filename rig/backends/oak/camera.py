"""The CameraBackend of one sensor on one socket of an OAK device (depthai 3.x).

The RS sensor (IMX378 / IMX477) runs in continuous FSIN sync (``FrameSyncMode.INPUT``, pulses
at exactly the configured rate); the GS sensor (OV9282 / AR0234) runs in snapshot mode
(``setExternalTrigger``), one frame per trigger edge. Both are driven by the sync MCU.
"""

from __future__ import annotations

import datetime
import time
from dataclasses import replace
from typing import Any

from calibration.timing_model import ReadoutDirection
from rig.backends.base import (
    CameraConfig,
    CameraError,
    CameraNotFoundError,
    ConfigurationRefusedError,
    DisconnectedError,
    Frame,
    NoFramesError,
    SensorInfo,
    TriggerMode,
)
from rig.backends.oak.device import DepthaiDevice
from rig.backends.oak.errors import depthai_errors, map_depthai_error, no_frames_message
from rig.backends.oak.frames import ExposurePoint, frame_from_imgframe
from rig.backends.oak.planning import DepthaiCameraPlan, apply_plan_to_control, plan_camera
from rig.backends.oak.sensors import SensorMode, sensor_info, sensor_model

NO_FRAMES_TIMEOUT_S = 1.5
OUTPUT_QUEUE_SIZE = 8  # non-blocking: when the host falls behind the oldest frames are dropped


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
        self._config: CameraConfig | None = None  # what the plan was made from
        self._device_modes: tuple[SensorMode, ...] | None = None
        self._info: SensorInfo | None = None
        self._node: Any = None
        self._queue: Any = None
        self._control_queue: Any = None
        self._armed_at_s: float | None = None
        self._last_frame_s: float | None = None
        self._to_discard = 0

    @property
    def configured(self) -> bool:
        """Whether configure() built this camera's nodes (its plan is set)."""
        return self.plan is not None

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
                sensorFps=plan.sensor_fps,
            )
            apply_plan_to_control(node.initialControl, plan)
            frame_type = getattr(dai.ImgFrame.Type, plan.frame_type)
            output = node.requestOutput((plan.width, plan.height), frame_type, fps=plan.output_fps)
            self._queue = output.createOutputQueue(maxSize=OUTPUT_QUEUE_SIZE, blocking=False)
            self._control_queue = node.inputControl.createInputQueue()
        except RuntimeError as error:
            raise map_depthai_error(error, f"configuring {self.socket}") from error
        self._node = node
        self.plan, self._config = plan, config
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

    def set_controls(self, exposure_us: float, iso_gain: float) -> None:
        """Change the manual exposure and ISO, live when the pipeline runs (a CameraControl
        on the input control queue), else from the next start; refused as ``configure``
        would refuse them."""
        import depthai as dai

        if self._config is None:
            raise ConfigurationRefusedError(f"{self.socket}: configure() before set_controls()")
        config = replace(self._config, exposure_us=exposure_us, iso_gain=iso_gain)
        plan = plan_camera(config, self.sensor, self.socket, self._device_modes)
        if self.device.running:
            control = dai.CameraControl()
            control.setManualExposure(plan.manual_exposure_us, plan.iso)
            self._send_control(control)
        self.plan, self._config = plan, config

    def _send_control(self, control: Any) -> None:
        try:
            self._control_queue.send(control)
        except depthai_errors() as error:
            raise map_depthai_error(error, f"controlling {self.socket}") from error

    def get_frame(self, timeout_s: float) -> Frame | None:
        """Next frame, None on timeout; NoFramesError / DisconnectedError as documented."""
        if self._armed_at_s is None or self.plan is None or self._info is None:
            raise CameraError(f"{self.socket}: start() before get_frame()")
        deadline = time.monotonic() + timeout_s
        while True:
            remaining_s = max(0.0, deadline - time.monotonic())
            try:
                img = self._queue.get(datetime.timedelta(seconds=remaining_s))
            except depthai_errors() as error:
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
        self.plan = self._config = None
        self.device.detach(self)
