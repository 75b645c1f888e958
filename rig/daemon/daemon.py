"""The rig daemon: owns the sync MCU and both cameras, serves the control API.

Start it with ``rig daemon --config FILE``. It opens the devices of the config's
backend, checks that the calibration in force belongs to these cameras, keeps the clock
model converged, reads both cameras continuously and hands frames and trigger events to
the session being recorded (one at a time).
"""

from __future__ import annotations

import shutil
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from calibration.model import RigCalibration
from capture_sessions.store import list_sessions
from firmware_protocol.link import EventRecord
from firmware_protocol.messages import TriggerEdge
from rig.backends.base import (
    CameraBackend,
    CameraConfig,
    CameraError,
    DisconnectedError,
    Frame,
    NoFramesError,
    SensorInfo,
    TriggerMode,
)
from rig.backends.registry import Devices, open_devices
from rig.config import RigConfig
from rig.daemon.control import ControlServer
from rig.daemon.sync import SyncController
from rig.engine.session import SessionRequest, SessionRun
from rig.preview.hub import PreviewHub
from strictdata import ConfigError


class CalibrationMismatchError(ConfigError):
    """The calibration in force was made for other cameras or another sensor mode."""


def check_calibration(calibration: RigCalibration, rs: SensorInfo, gs: SensorInfo) -> None:
    """Refuse a calibration whose image sizes do not match the cameras' sensor modes."""
    for name, intr, sensor in (("RS", calibration.rs, rs), ("GS", calibration.gs, gs)):
        if (intr.width_px, intr.height_px) != (sensor.width, sensor.height):
            raise CalibrationMismatchError(
                f"calibration {calibration.calibration_id} is for a {intr.width_px}x"
                f"{intr.height_px} {name} image ({intr.sensor_mode or 'unknown mode'}), but the "
                f"{name} camera delivers {sensor.width}x{sensor.height} ({sensor.name}); "
                "calibrate this sensor mode (rig calibrate) or select the matching calibration"
            )


class _CameraReader:
    """Reads one camera continuously; frames go to the session's pairer."""

    def __init__(self, name: str, camera: CameraBackend, daemon: RigDaemon) -> None:
        self.name = name
        self.camera = camera
        self.daemon = daemon
        self.frame_times: deque[float] = deque(maxlen=600)
        self.lost: str = ""
        self.last_error: str = ""
        self._thread = threading.Thread(target=self._run, name=f"read-{name}", daemon=True)
        self._thread.start()

    def fps(self) -> float:
        """Frames per second over the last two seconds."""
        now = time.monotonic()
        return sum(1 for t in self.frame_times if now - t < 2.0) / 2.0

    def _run(self) -> None:
        while not self.daemon.closing.is_set():
            try:
                frame = self.camera.get_frame(0.05)
            except DisconnectedError as error:
                if not self.lost:
                    self.lost = str(error)
                    self.daemon.report_fault(f"{self.name} camera lost: {error}")
                time.sleep(0.05)
                continue
            except NoFramesError as error:
                self.last_error = str(error)  # armed with no session triggering: expected
                time.sleep(0.1)
                continue
            except CameraError as error:
                self.last_error = str(error)
                time.sleep(0.1)
                continue
            self.lost = ""
            if frame is None:
                continue
            self.frame_times.append(time.monotonic())
            session = self.daemon.session
            pairer = session.pairer if session is not None else None
            if pairer is not None:
                pairer.add_frame(self.name, frame)
            self.daemon.preview.offer_frame(self.name, frame)
            for tap in self.daemon.frame_taps:
                tap(self.name, frame)


class RigDaemon:
    """The running daemon; :meth:`serve` blocks until shutdown."""

    def __init__(self, config: RigConfig) -> None:
        self.config = config
        self.calibration = RigCalibration.load(config.calibration_path)
        self.closing = threading.Event()
        self.session: SessionRun | None = None
        self.last_session: dict[str, Any] | None = None
        self.fault = ""
        self.fault_device_us: float | None = None
        self._lock = threading.Lock()
        self._mcu_reset_pending = False
        self.preview = PreviewHub(self)
        self.frame_taps: list[Callable[[str, Frame], None]] = []  # calibration runs
        self.mcu_busy = ""  # what holds the MCU outside sessions ("timing calibration")
        self.devices: Devices = open_devices(config)
        try:
            self.rs_sensor = self.devices.rs_camera.open()
            self.gs_sensor = self.devices.gs_camera.open()
            check_calibration(self.calibration, self.rs_sensor, self.gs_sensor)
            self._configure_cameras()
            self.sync = SyncController(self.devices.mcu_port, self._on_event, self._on_reset)
        except BaseException:
            self.devices.close()
            raise
        self.readers = [
            _CameraReader("rs", self.devices.rs_camera, self),
            _CameraReader("gs", self.devices.gs_camera, self),
        ]

    def _configure_cameras(self) -> None:
        cams = self.config.cameras
        fps = self.config.capture.fps
        for camera, section, mode in (
            (self.devices.rs_camera, cams.rs, TriggerMode.CONTINUOUS_SYNC),
            (self.devices.gs_camera, cams.gs, TriggerMode.SNAPSHOT),
        ):
            camera.configure(
                CameraConfig(
                    section.width,
                    section.height,
                    fps,
                    section.exposure_us,
                    section.iso_gain,
                    mode,
                    section.frames_to_discard,
                )
            )
            camera.start()

    # -- device callbacks --------------------------------------------------------------

    def _on_event(self, event: EventRecord) -> None:
        message = event.message
        session = self.session
        pairer = session.pairer if session is not None else None
        if pairer is not None and isinstance(message, TriggerEdge):
            # Counters are reset at every schedule start, so MCU frame indices are the run's.
            pairer.add_edge(
                message.channel, message.frame_index, message.slot, message.device_time_ticks
            )
        if isinstance(message, TriggerEdge):
            self.preview.offer_edge(message)

    def _on_reset(self, reason: str) -> None:
        with self._lock:
            self._mcu_reset_pending = True
        self.report_fault(f"mcu reset ({reason})")

    def report_fault(self, fault: str) -> None:
        """Record a device fault; a running session pauses on it."""
        with self._lock:
            if not self.fault:
                self.fault = fault
                sync = getattr(self, "sync", None)
                self.fault_device_us = sync.device_us_at(time.monotonic_ns()) if sync else None

    def recover_fault(self) -> bool:
        """Try to clear the current fault; True once the devices work again."""
        with self._lock:
            reset_pending = self._mcu_reset_pending
        if reset_pending:
            try:
                self.sync.rehandshake()
            except Exception:  # not back yet
                return False
            with self._lock:
                self._mcu_reset_pending = False
        if any(reader.lost for reader in self.readers):
            return False
        with self._lock:
            self.fault = ""
            self.fault_device_us = None
        return True

    # -- sessions ------------------------------------------------------------------------

    def start_session(self, request: SessionRequest) -> dict[str, Any]:
        """Start recording; refuse if one is running or the plan is infeasible."""
        with self._lock:
            if self.session is not None:
                raise RuntimeError(
                    f"session {self.session.session_id} is recording; stop it first "
                    "(rig session stop)"
                )
            if self.fault:
                raise RuntimeError(f"the rig has a device fault: {self.fault}")
            if self.mcu_busy:
                raise RuntimeError(f"the MCU is busy ({self.mcu_busy}); wait for it to finish")
            session = SessionRun(self, request)
            self.session = session
        self.preview.pause_alignment()  # an aligning preview hands the MCU over
        session.start()
        return session.summary()

    def stop_session(self) -> dict[str, Any]:
        """Ask the running session to stop; returns at once."""
        session = self.session
        if session is None:
            raise RuntimeError("no session is recording")
        session.stop()
        return session.summary()

    def session_ended(self, session: SessionRun) -> None:
        """Called by a session when it has closed its files."""
        with self._lock:
            if self.session is session:
                self.session = None
            self.last_session = session.summary()

    def _with_mcu(self, what: str, run: Callable[[object], dict[str, Any]]) -> dict[str, Any]:
        """Run a calibration capture that needs the MCU and the frames (no session)."""
        from rig.engine.led_sweep import FrameTap

        with self._lock:
            if self.session is not None or self.mcu_busy:
                raise RuntimeError(
                    f"the MCU is busy ({self.mcu_busy or 'a session is recording'}); "
                    f"stop that before {what}"
                )
            if self.fault:
                raise RuntimeError(f"the rig has a device fault: {self.fault}")
            self.mcu_busy = what
        self.preview.pause_alignment()
        tap = FrameTap()
        self.frame_taps.append(tap)
        try:
            return run(tap)
        finally:
            self.frame_taps.remove(tap)
            self.mcu_busy = ""

    def calibrate_timing(self, pulse_us: float) -> dict[str, Any]:
        """Run the LED timing sweep (no session may be recording); return the fit."""
        from dataclasses import asdict

        from rig.engine.led_sweep import run_led_sweep

        outcome = self._with_mcu(
            "timing calibration", lambda tap: run_led_sweep(self, tap, pulse_us=pulse_us)
        )
        return {
            **asdict(outcome.result),
            "pulse_us": pulse_us,
            "rs_exposure_us": self.config.cameras.rs.exposure_us,
            "verify_anchor_row": outcome.verify_anchor_row,
            "verify_measured_row": outcome.verify_measured_row,
            "rs_samples": outcome.rs_samples,
            "gs_samples": outcome.gs_samples,
            "rows_read_out": self.rs_sensor.rows_read_out,
            "calibration_id": self.calibration.calibration_id,
        }

    def capture_views(self, views: int, timeout_s: float) -> dict[str, Any]:
        """Capture still board views for intrinsics / homography calibration."""
        import datetime

        from rig.engine.view_capture import capture_views

        stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
        out_dir = self.config.calibration_path.parent / "captures" / stamp
        return self._with_mcu(
            "view capture", lambda tap: capture_views(self, tap, views, out_dir, timeout_s)
        )

    # -- status and control --------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """Everything `rig status` shows."""
        info = self.sync.info
        data_root = self.config.data_root
        data_root.mkdir(parents=True, exist_ok=True)
        usage = shutil.disk_usage(data_root)
        session = self.session
        return {
            "backend": self.devices.backend,
            "mcu": {**info.as_dict(), "link": dict(self.sync.link.stats.__dict__)},
            "clock": self.sync.estimate().as_dict(),
            "cameras": {
                reader.name: {
                    "sensor": sensor.name,
                    "size": f"{sensor.width}x{sensor.height}",
                    "fps": reader.fps(),
                    "lost": reader.lost,
                    "last_error": reader.last_error,
                }
                for reader, sensor in zip(
                    self.readers, (self.rs_sensor, self.gs_sensor), strict=True
                )
            },
            "calibration_id": self.calibration.calibration_id,
            "fault": self.fault,
            "data_root": str(data_root),
            "disk_free_gb": round(usage.free / 1e9, 2),
            "session": session.summary() if session else None,
            "last_session": self.last_session,
        }

    def handle(self, command: str, args: dict) -> dict:
        """Dispatch one control request."""
        if command == "ping":
            return {}
        if command == "status":
            return self.status()
        if command == "session_start":
            request = SessionRequest(
                scene=args["scene"],
                anchors=tuple(float(a) for a in args.get("anchors") or self.config.capture.anchors),
                tags=dict(args.get("tags") or {}),
                duration_s=args.get("duration_s"),
                pairs=args.get("pairs"),
                raw=bool(args.get("raw", self.config.capture.raw)),
                mode=args.get("mode") or "",
            )
            return self.start_session(request)
        if command == "session_stop":
            return self.stop_session()
        if command == "sessions":
            return {"sessions": [s.__dict__ for s in list_sessions(self.config.data_root)]}
        if command.startswith("preview_"):
            return self.preview.handle(command, args)
        if command == "calibrate_timing":
            return self.calibrate_timing(float(args.get("pulse_us", 200.0)))
        if command == "capture_views":
            return self.capture_views(int(args["views"]), float(args.get("capture_timeout_s", 120)))
        if command == "shutdown":
            threading.Thread(target=self.shutdown, daemon=True).start()
            return {}
        raise ValueError(f"unknown command {command!r}")

    def serve(self, socket_path: Path, on_ready=None) -> None:
        """Serve the control socket until shutdown (SIGTERM/SIGINT or a shutdown request)."""
        server = ControlServer(socket_path, self.handle)
        self._server = server
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(
                sig, lambda *_: threading.Thread(target=self.shutdown, daemon=True).start()
            )
        if on_ready is not None:
            on_ready()
        try:
            server.serve_forever(poll_interval=0.2)
        finally:
            server.server_close()
            self.close()

    def shutdown(self) -> None:
        """Stop a running session (keeping what it recorded), then stop serving."""
        session = self.session
        if session is not None:
            session.stop("daemon shut down")
            session.ended.wait(timeout=30)
        server = getattr(self, "_server", None)
        if server is not None:
            server.shutdown()

    def close(self) -> None:
        """Release every device."""
        self.closing.set()
        self.preview.close()
        try:
            self.sync.close()
        finally:
            self.devices.close()
