"""The rig daemon: owns the sync MCU and both cameras, serves the control API.

Start it with ``rig daemon --config FILE``. It opens the devices of the config's
backend, checks that the calibration in force belongs to these cameras, keeps the clock
model converged, and reads both cameras continuously, publishing frames and trigger
events to the frame bus. It builds the ports the runs are given (rig context, sync port,
bus, fault monitor, MCU lease) and starts the runs the control commands ask for
(:mod:`rig.daemon.commands`); one run drives the MCU at a time.

A new rig has no calibration, or a partial one: the daemon starts anyway and runs with
the nominal values of the missing parts (:mod:`calibration.nominal`) for the preview and
the calibration captures; a session needs a complete calibration. ``reload_calibration``
loads the calibration in force again (the calibrate commands call it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import shutil
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path

from calibration.model import RigCalibration
from calibration.nominal import nominal_intrinsics, nominal_timing, working_calibration
from calibration.parts import CameraIdentity, missing_message, part_status, require_complete
from capture_sessions.store import list_sessions
from firmware_protocol.link import EventRecord
from firmware_protocol.messages import ErrorEvent, McuErrorCode, TriggerEdge
from rig.backends.base import (
    CameraBackend,
    CameraConfig,
    CameraError,
    DisconnectedError,
    NoFramesError,
    SensorInfo,
    TriggerMode,
)
from rig.backends.imu import ImuBackend, ImuError, ImuInfo
from rig.backends.registry import Devices, open_devices
from rig.config import RigConfig
from rig.daemon import commands as cmd
from rig.daemon.control import ControlServer
from rig.daemon.doctor import DoctorInputs, StrobeTap, run_doctor
from rig.daemon.hardware_check import Options, run_hardware_check
from rig.daemon.sync import SyncController
from rig.engine.bus import CameraFrame, FrameBus, Topic
from rig.engine.camera_controls import camera_settings, check_feasible, with_camera_settings
from rig.engine.context import RigContext
from rig.engine.faults import FaultMonitor
from rig.engine.lease import Lease, McuLease
from rig.engine.led_sweep import run_led_sweep, sweep_plan, verify_timing
from rig.engine.progress import Progress
from rig.engine.schedule_run import RunPorts, is_run_check_fault
from rig.engine.session import SessionMode, SessionRequest, SessionRun, SessionSummary
from rig.engine.view_capture import capture_views
from rig.preview.hub import DEFAULT_RATE_HZ, PreviewHub
from rig.preview.metrics import DEFAULT_MARKER_DICTIONARY
from strictdata import ConfigError, to_dict

RS_TRAIN_PULSE_US = 10.0  # FSIN takes the rising edge; every run keeps the train's width


class CalibrationMismatchError(ConfigError):
    """The calibration in force was made for other cameras or another sensor mode."""


def check_calibration(calibration: RigCalibration, rs: SensorInfo, gs: SensorInfo) -> None:
    """Refuse a calibration whose image sizes do not match the cameras' sensor modes."""
    for name, intr, sensor in (("RS", calibration.rs, rs), ("GS", calibration.gs, gs)):
        if intr is not None and (intr.width_px, intr.height_px) != (sensor.width, sensor.height):
            raise CalibrationMismatchError(
                f"calibration {calibration.calibration_id} is for a {intr.width_px}x"
                f"{intr.height_px} {name} image ({intr.sensor_mode or 'unknown mode'}), but the "
                f"{name} camera delivers {sensor.width}x{sensor.height} ({sensor.name}); "
                "calibrate this sensor mode (rig calibrate) or select the matching calibration"
            )


def bring_up_cameras(
    cameras: list[tuple[CameraBackend, CameraConfig]], start_pulses: Callable[[], None]
) -> None:
    """Configure every camera, then start them all, then start the trigger pulses at once.

    An OAK builds one pipeline for all its cameras, so none may start before all are
    configured; and some sensors fault when no FSYNC arrives within about a second of being
    enabled, so the MCU's pulse train follows the start without delay (docs/hardware.md).
    """
    for camera, config in cameras:
        camera.configure(config)
    for camera, _ in cameras:
        camera.start()
    start_pulses()


def mcu_fault(event: ErrorEvent) -> str:
    """The device fault an MCU ERROR_EVENT stands for ("" for losses the host counts)."""
    if event.code == McuErrorCode.SCHEDULE_UNDERFLOW:
        return (
            f"the MCU started a run {event.detail} us late (SCHEDULE_UNDERFLOW), so none of "
            "its edges were produced; the run is repeated. If it recurs, the firmware's loop "
            "is stalled (USB writes, garbage collection): update the firmware"
        )
    if event.code == McuErrorCode.FIRMWARE_FAULT:
        return (
            f"the MCU firmware recovered from an exception ({event.detail} so far): it drove "
            "every output low and ended the run; report it with the firmware version"
        )
    return ""


def load_in_force(path: Path) -> RigCalibration | None:
    """The calibration in force at ``path``; None when there is none yet (a new rig)."""
    if not path.exists():
        return None
    return RigCalibration.load(path)


def camera_identity(camera: CameraBackend, sensor: SensorInfo) -> CameraIdentity:
    """The camera's serial (when its backend reports one) and sensor mode."""
    serial = getattr(camera, "serial", "")  # not every backend knows its camera's serial
    return CameraIdentity(serial, f"{sensor.name} {sensor.width}x{sensor.height}")


class _CameraReader:
    """Reads one camera continuously; frames go to the frame bus, losses to the fault monitor."""

    def __init__(
        self,
        name: str,
        camera: CameraBackend,
        bus: FrameBus,
        faults: FaultMonitor,
        closing: threading.Event,
    ) -> None:
        self.name = name
        self.camera = camera
        self._bus = bus
        self._faults = faults
        self._closing = closing
        self.frame_times: deque[float] = deque(maxlen=600)
        self.lost: str = ""
        self.last_error: str = ""
        self.host_behind = 0  # frames the camera exposed whose pixels the host queue lost
        self._thread = threading.Thread(target=self._run, name=f"read-{name}", daemon=True)
        self._thread.start()

    def fps(self) -> float:
        """Frames per second over the last two seconds."""
        now = time.monotonic()
        times = tuple(self.frame_times)  # one C-level copy: the reader thread appends meanwhile
        return sum(1 for t in times if now - t < 2.0) / 2.0

    def _run(self) -> None:
        while not self._closing.is_set():
            try:
                frame = self.camera.get_frame(0.05)
            except DisconnectedError as error:
                if not self.lost:
                    self.lost = str(error)
                    self._faults.report(f"{self.name} camera lost: {error}")
                time.sleep(0.05)
                continue
            except NoFramesError as error:
                self.last_error = str(error)  # armed with no run triggering: expected
                time.sleep(0.1)
                continue
            except CameraError as error:
                self.last_error = str(error)
                time.sleep(0.1)
                continue
            self.lost = ""
            if frame is None:
                continue
            if frame.lost:
                self.host_behind += 1
                self._bus.publish(Topic.LOST, CameraFrame(self.name, frame))
                continue
            self.frame_times.append(time.monotonic())
            self._bus.publish_frame(self.name, frame)


class _ImuReader:
    """Reads the board's IMU continuously; its reports go to the frame bus (``Topic.IMU``)."""

    def __init__(self, imu: ImuBackend, bus: FrameBus, closing: threading.Event) -> None:
        self.imu = imu
        self._bus = bus
        self._closing = closing
        self.reports = 0
        self.last_error = ""
        self._thread = threading.Thread(target=self._run, name="read-imu", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            self.imu.start()
        except ImuError as error:
            self.last_error = str(error)
            return
        while not self._closing.is_set():
            try:
                batch = self.imu.get_batch(0.25)
            except ImuError as error:
                self.last_error = str(error)
                time.sleep(0.5)
                continue
            if batch is not None:
                self.reports += 1
                self._bus.publish(Topic.IMU, batch)


class RigDaemon:
    """The running daemon; :meth:`serve` blocks until shutdown.

    ``sync`` (the MCU driver), ``devices`` (with ``devices.backend``) and ``calibration``
    (the one in force, None on a new rig; possibly partial) are the daemon's own; runs get
    :attr:`ports` instead, whose context holds the working calibration (nominal values
    for the missing parts).
    """

    def __init__(self, config: RigConfig) -> None:
        self.config = config
        self.calibration = load_in_force(config.calibration_path)
        self.closing = threading.Event()
        self.session: SessionRun | None = None
        self.last_session: SessionSummary | None = None
        self._session_lease: Lease | None = None
        self.last_run_check = ""  # the last run-check fault a session ended on
        self.activity: Progress | None = None  # the MCU run outside a session, if any
        self._lock = threading.Lock()
        self._mcu_reset_pending = threading.Event()
        self.bus = FrameBus()
        self.faults = FaultMonitor(self._recover_devices)
        self.mcu = McuLease()
        self.strobes = StrobeTap()
        self.devices: Devices = open_devices(config)
        try:
            self.rs_sensor = self.devices.rs_camera.open()
            self.gs_sensor = self.devices.gs_camera.open()
            self.imu_info, self.imu_absent = self._open_imu()  # before the cameras start
            if self.calibration is not None:
                check_calibration(self.calibration, self.rs_sensor, self.gs_sensor)
            self.sync = SyncController(
                self.devices.mcu_port, self._on_event, self._on_reset, self.devices.find_mcu_port
            )
            try:
                bring_up_cameras(self._camera_configs(), self._start_rs_train)
            except BaseException:
                self.sync.close()
                raise
        except BaseException:
            self.devices.close()
            raise
        self.faults.attach_clock(self.sync.device_us_at)
        self.cameras = {
            "rs": camera_identity(self.devices.rs_camera, self.rs_sensor),
            "gs": camera_identity(self.devices.gs_camera, self.gs_sensor),
        }
        self.readers = [
            _CameraReader("rs", self.devices.rs_camera, self.bus, self.faults, self.closing),
            _CameraReader("gs", self.devices.gs_camera, self.bus, self.faults, self.closing),
        ]
        self.imu_reader = (
            _ImuReader(self.devices.imu, self.bus, self.closing)
            if self.imu_info is not None and self.devices.imu is not None
            else None
        )
        self._install_calibration(self.calibration)
        self._commands = cmd.CommandTable(
            {
                cmd.Ping: lambda _: cmd.Empty(),
                cmd.Status: lambda _: self.status(),
                cmd.SessionStart: self._session_start,
                cmd.SessionStop: lambda _: self.stop_session(),
                cmd.Sessions: self._sessions,
                cmd.PreviewStart: self._preview_start,
                cmd.PreviewStatusRequest: lambda r: self.preview.client_status(r.preview_id),
                cmd.PreviewStop: lambda r: self.preview.stop_client(r.preview_id),
                cmd.CalibrateTiming: lambda r: self.calibrate_timing(r.pulse_us),
                cmd.TimingPlanRequest: lambda r: self.timing_plan(r.pulse_us),
                cmd.VerifyTiming: lambda r: self.verify_timing(r.pulse_us),
                cmd.CaptureViews: lambda r: self.capture_views(r.views, r.capture_timeout_s),
                cmd.Doctor: lambda _: self.doctor(),
                cmd.HardwareCheck: self.hardware_check,
                cmd.CameraSet: self.set_camera_controls,
                cmd.ReloadCalibration: lambda _: self.reload_calibration(),
                cmd.CalibrationStatusRequest: lambda _: self.calibration_status(),
                cmd.SimScene: lambda r: self.sim_scene(r.scene),
                cmd.SimImuTruthRequest: lambda _: self.sim_imu_truth(),
                cmd.Shutdown: self._shutdown_request,
            }
        )

    def _open_imu(self) -> tuple[ImuInfo | None, str]:
        """The board's IMU, or None and why there is none (the rig runs without it)."""
        imu = self.devices.imu
        if imu is None:
            return None, f"the {self.devices.backend} backend reads no IMU"
        try:
            return imu.open(), ""
        except ImuError as error:
            return None, str(error)

    def _imu_status(self) -> dict:
        """What ``rig status`` shows of the IMU."""
        if self.imu_info is None or self.imu_reader is None:
            return {"absent": self.imu_absent}
        info = self.imu_info
        return {
            "name": info.name,
            "gyro_rate_hz": info.gyro_rate_hz,
            "accel_rate_hz": info.accel_rate_hz,
            "reports": self.imu_reader.reports,
            "last_error": self.imu_reader.last_error,
            "calibrated": self.calibration is not None and self.calibration.imu is not None,
        }

    def _ports_for(self, config: RigConfig, calibration: RigCalibration | None) -> RunPorts:
        """The ports of runs with ``config`` and ``calibration`` (nominal where it lacks)."""
        rs, gs = self.rs_sensor, self.gs_sensor
        working = working_calibration(
            calibration,
            nominal_intrinsics(rs.width, rs.height, **self.cameras["rs"].as_dict()),
            nominal_intrinsics(gs.width, gs.height, **self.cameras["gs"].as_dict()),
            nominal_timing(rs.rows_read_out, config.capture.fps, config.cameras.rs.exposure_us),
        )
        return RunPorts(RigContext(config, working, rs, gs), self.sync, self.bus, self.faults)

    def _install_calibration(self, calibration: RigCalibration | None) -> None:
        """Run with ``calibration`` (the one in force): new ports and preview hub."""
        self.calibration = calibration
        self.ports = self._ports_for(self.config, calibration)
        self.preview = PreviewHub(
            self.ports,
            self.mcu,
            lambda: {reader.name: reader.fps() for reader in self.readers},
            self._session_drops,
        )

    def reload_calibration(self) -> cmd.CalibrationReloaded:
        """Load the calibration in force again; refused while a run holds the MCU.

        Preview clients are detached (the preview is rebuilt on the new calibration).
        """
        with self._lock:
            calibration = load_in_force(self.config.calibration_path)
            if calibration is not None:
                check_calibration(calibration, self.rs_sensor, self.gs_sensor)
            lease = self.mcu.acquire("the calibration is being reloaded")
            try:
                self.preview.close()
                self._install_calibration(calibration)
            finally:
                lease.release()
        return cmd.CalibrationReloaded(
            calibration_id=calibration.calibration_id if calibration else "",
            missing=missing_message(calibration),
        )

    def set_camera_controls(self, request: cmd.CameraSet) -> cmd.CameraSettings:
        """Apply exposure and gain live: checked against the config's limits, the sensors and
        the anchor plans first (nothing changes on a refusal); refused while a session
        records or a calibration holds the MCU. An aligning preview re-plans on them."""
        with self._lock:
            if self.session is not None:
                raise RuntimeError(
                    f"session {self.session.session_id} is recording with fixed camera settings; "
                    "stop it first (rig session stop)"
                )
            firm = self.mcu.firm_holder
            if firm:
                raise RuntimeError(f"the MCU is busy: {firm}; change the cameras after it")
            config = with_camera_settings(self.config, request.settings())
            ports = self._ports_for(config, self.calibration)
            check_feasible(ports)
            applied = []
            try:
                for reader in self.readers:
                    section = getattr(config.cameras, reader.name)
                    old = getattr(self.config.cameras, reader.name)
                    if (section.exposure_us, section.iso_gain) != (old.exposure_us, old.iso_gain):
                        reader.camera.set_controls(section.exposure_us, section.iso_gain)
                        applied.append((reader, old))
            except CameraError:
                for reader, old in applied:  # the other camera goes back: nothing half-applied
                    reader.camera.set_controls(old.exposure_us, old.iso_gain)
                raise
            self.config, self.ports = config, ports
            self.preview.use_ports(ports)
            return cmd.CameraSettings(camera_settings(config))

    def calibration_status(self) -> cmd.CalibrationStatus:
        """The parts of the calibration in force against the cameras the rig has now."""
        calibration = self.calibration
        return cmd.CalibrationStatus(
            calibration_id=calibration.calibration_id if calibration else "",
            path=str(self.config.calibration_path),
            complete=not missing_message(calibration),
            missing=missing_message(calibration),
            parts=part_status(calibration, self.cameras, datetime.datetime.now(datetime.UTC)),
            cameras={name: identity.as_dict() for name, identity in self.cameras.items()},
        )

    def sim_scene(self, scene: str) -> cmd.SceneSwitched:
        """Switch what the simulated cameras see (board, led, room); the sim backend only."""
        if self.devices.backend != "sim":
            raise ValueError(
                f"sim_scene needs the simulated rig; this is the {self.devices.backend} backend"
            )
        from rig.backends.sim.rig import SimRigConfig
        from rig.backends.sim.scenes import switch_scene

        description = switch_scene(
            self.devices.rs_camera.world, scene, SimRigConfig.from_dict(self.config.sim)
        )
        return cmd.SceneSwitched(scene=scene, description=description)

    def sim_imu_truth(self) -> cmd.SimImuTruth:
        """The simulated IMU's gyroscope truth (the sim backend only)."""
        if self.devices.backend != "sim":
            raise ValueError(
                f"sim_imu_truth needs the simulated rig; this is the {self.devices.backend} backend"
            )
        truth = list(self.devices.imu.truth)  # type: ignore[union-attr]
        return cmd.SimImuTruth([t.board_time_ns for t in truth], [t.mcu_us for t in truth])

    def _camera_configs(self) -> list[tuple[CameraBackend, CameraConfig]]:
        cams = self.config.cameras
        fps = self.config.capture.fps
        return [
            (
                camera,
                CameraConfig(
                    section.width,
                    section.height,
                    fps,
                    section.exposure_us,
                    section.iso_gain,
                    mode,
                    section.frames_to_discard,
                ),
            )
            for camera, section, mode in (
                (self.devices.rs_camera, cams.rs, TriggerMode.CONTINUOUS_SYNC),
                (self.devices.gs_camera, cams.gs, TriggerMode.SNAPSHOT),
            )
        ]

    def _start_rs_train(self) -> None:
        """Start the RS trigger train at the capture rate; it runs while the cameras are open.

        The GS line is pulsed too for the backend's ``wake_pulses_s`` (sensors that fault
        without a trigger soon after they start).
        """
        self.sync.start_rs_train(
            1e6 / self.config.capture.fps, RS_TRAIN_PULSE_US, self.devices.wake_pulses_s
        )

    # -- device callbacks --------------------------------------------------------------

    def _on_event(self, event: EventRecord) -> None:
        message = event.message
        self.strobes.feed(message)
        if isinstance(message, TriggerEdge):
            # Counters are reset at every schedule start, so MCU frame indices are the run's.
            self.bus.publish_edge(message)
        elif isinstance(message, ErrorEvent) and (fault := mcu_fault(message)):
            self.faults.report(fault)

    def _on_reset(self, reason: str) -> None:
        self._mcu_reset_pending.set()
        self.faults.report(f"mcu reset ({reason})")

    def _recover_devices(self) -> bool:
        """Handshake again after an MCU reset; True once no device is missing.

        A run-check fault (RS not locked to FSIN, frames missing the pairing window) is
        wiring or calibration: it does not recover while a session waits, so the session
        ends with it as the reason.
        """
        if self.session is not None and is_run_check_fault(self.faults.current):
            return False
        if self._mcu_reset_pending.is_set():
            try:
                self.sync.rehandshake()
                self._start_rs_train()  # the reset stopped it
            except Exception:  # not back yet
                return False
            self._mcu_reset_pending.clear()
        return not any(reader.lost for reader in self.readers)

    # -- sessions ------------------------------------------------------------------------

    def _session_start(self, request: cmd.SessionStart) -> SessionSummary:
        capture = self.config.capture
        modes = [m.value for m in SessionMode]
        if request.mode and request.mode not in modes:
            raise ValueError(f"mode must be one of {', '.join(modes)}, got {request.mode!r}")
        return self.start_session(
            SessionRequest(
                scene=request.scene,
                anchors=capture.anchors if request.anchors is None else request.anchors,
                tags=dict(request.tags or {}),
                duration_s=request.duration_s,
                pairs=request.pairs,
                raw=capture.raw if request.raw is None else request.raw,
                mode=SessionMode(request.mode) if request.mode else None,
            )
        )

    def start_session(self, request: SessionRequest) -> SessionSummary:
        """Start recording; refuse if the MCU is busy, a fault is set or the plan infeasible."""
        with self._lock:
            require_complete(self.calibration, "a session")
            self.faults.check_clear()
            lease = self.mcu.acquire("a session is starting", "stop it first (rig session stop)")
            try:
                session = SessionRun(self.ports, request, self._session_ended, imu=self.imu_info)
            except BaseException:
                lease.release()
                raise
            lease.holder = f"session {session.session_id} is recording"
            self.session, self._session_lease = session, lease
        session.start()
        return session.summary()

    def stop_session(self) -> SessionSummary:
        """Ask the running session to stop; returns at once."""
        session = self.session
        if session is None:
            raise RuntimeError("no session is recording")
        session.stop()
        return session.summary()

    def _session_ended(self, session: SessionRun) -> None:
        """Called by a session when it has closed its files."""
        with self._lock:
            if self.session is session:
                self.session = None
                if self._session_lease is not None:
                    self._session_lease.release()
                    self._session_lease = None
            self.last_session = session.summary()
            fault = self.faults.current
            if is_run_check_fault(fault):  # the session ended on it; later runs check again
                self.last_run_check = fault
                self.faults.clear()

    def _session_drops(self) -> int | None:
        session = self.session
        return session.drops if session is not None else None

    def _sessions(self, _: cmd.Sessions) -> cmd.SessionList:
        return cmd.SessionList([s.__dict__ for s in list_sessions(self.config.data_root)])

    # -- runs that need the MCU outside sessions -------------------------------------------

    @contextlib.contextmanager
    def _mcu_run(self, what: str, total: int = 0, unit: str = "run") -> Iterator[Progress]:
        """The MCU for a calibration capture (no session, no fault), and the run's progress
        (``rig status`` shows it while the run holds the MCU)."""
        self.faults.check_clear()
        with self.mcu.acquire(f"{what} is running"):
            progress = Progress(what, total, unit)
            self.activity = progress
            try:
                yield progress
            finally:
                self.activity = None

    def calibrate_timing(self, pulse_us: float) -> cmd.TimingCalibrated:
        """Run the LED timing sweep (no session may be recording); return the fit.

        Without a timing in force the sweep starts from the nominal timing and is run twice
        (the second on the first's fit).
        """
        with self._mcu_run("timing calibration") as progress:
            outcome = run_led_sweep(
                self.ports,
                pulse_us=pulse_us,
                nominal_guess=self._timing_unknown(),
                progress=progress,
            )
        result, verification = outcome.result, outcome.verification
        return cmd.TimingCalibrated(
            line_time_us=result.line_time_us,
            line_time_uncertainty_us=result.line_time_uncertainty_us,
            rs_latency_us=result.rs_latency_us,
            rs_latency_uncertainty_us=result.rs_latency_uncertainty_us,
            gs_latency_us=result.gs_latency_us,
            gs_latency_uncertainty_us=result.gs_latency_uncertainty_us,
            gs_exposure_us=result.gs_exposure_us,
            gs_exposure_uncertainty_us=result.gs_exposure_uncertainty_us,
            rs_residual_rms_rows=result.rs_residual_rms_rows,
            pulse_us=pulse_us,
            rs_exposure_us=self.config.cameras.rs.exposure_us,
            verify_anchor_row=verification.anchor_row,
            verify_measured_row=verification.measured_row,
            verify_gs_latency_error_us=verification.gs_latency_error_us,
            verify_gs_exposure_error_us=verification.gs_exposure_error_us,
            rs_samples=outcome.rs_samples,
            gs_samples=outcome.gs_samples,
            rows_read_out=self.ports.context.rs_sensor.rows_read_out,
            calibration_id=self._calibration_id(),
            cameras=self._camera_dicts(),
        )

    def _timing_unknown(self) -> bool:
        """No timing in force: the sweep is planned on the nominal timing, and run twice."""
        return self.calibration is None or self.calibration.timing is None

    def timing_plan(self, pulse_us: float) -> cmd.TimingPlan:
        """The LED sweep :meth:`calibrate_timing` would run now, and its expected length."""
        nominal = self._timing_unknown()
        plan = sweep_plan(self.ports, pulse_us=pulse_us, nominal_guess=nominal)
        return cmd.TimingPlan(
            runs=len(plan.runs),
            frames=plan.frames,
            frame_rate_hz=1.0 / plan.period_s,
            expected_s=plan.expected_s,
            nominal_first=nominal,
        )

    def _calibration_id(self) -> str:
        """The id of the calibration in force ("" on a new rig)."""
        return self.calibration.calibration_id if self.calibration else ""

    def _camera_dicts(self) -> dict[str, dict[str, str]]:
        return {name: identity.as_dict() for name, identity in self.cameras.items()}

    def verify_timing(self, pulse_us: float) -> cmd.TimingVerified:
        """Verify the calibration in force with the LED: RS band row and GS window."""
        calibration = self.calibration
        if calibration is None or calibration.timing is None:
            raise ValueError(f"nothing to verify: {missing_message(calibration)}")
        with self._mcu_run("timing verification", total=2) as progress:
            verification = verify_timing(
                self.ports,
                calibration.timing,
                self.config.cameras.gs.exposure_us,
                pulse_us,
                progress=progress,
            )
        return cmd.TimingVerified(
            verify_anchor_row=verification.anchor_row,
            verify_measured_row=verification.measured_row,
            verify_gs_plateau_dn=verification.gs_plateau_dn,
            verify_gs_start_fraction=verification.gs_start_fraction,
            verify_gs_end_fraction=verification.gs_end_fraction,
            verify_gs_latency_error_us=verification.gs_latency_error_us,
            verify_gs_exposure_error_us=verification.gs_exposure_error_us,
            verify_gs_ok=not verification.gs_failure(),
            pulse_us=pulse_us,
            calibration_id=calibration.calibration_id,
        )

    def capture_views(self, views: int, timeout_s: float) -> cmd.ViewsCaptured:
        """Capture still board views for intrinsics / homography calibration."""
        stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
        out_dir = self.config.calibration_path.parent / "captures" / stamp
        with self._mcu_run("view capture", total=views, unit="view") as progress:
            captured = capture_views(self.ports, views, out_dir, timeout_s, progress)
        return cmd.ViewsCaptured(**captured, cameras=self._camera_dicts())

    def doctor(self) -> cmd.DoctorReport:
        """Run the bring-up checks (no session may be recording); see rig.daemon.doctor."""
        with self._mcu_run("rig doctor", unit="step") as progress:
            try:
                checks = run_doctor(self._doctor_inputs(), progress)
            finally:
                self._start_rs_train()  # the probes stop it and change its period
        return cmd.DoctorReport(
            passed=all(c.ok for c in checks), checks=[dataclasses.asdict(c) for c in checks]
        )

    def _doctor_inputs(self) -> DoctorInputs:
        """What the doctor's and the hardware check's probes drive and watch."""
        return DoctorInputs(
            self.ports,
            self.strobes,
            dict(self.sync.link.stats.__dict__),
            {r.name: {"lost": r.lost, "fps": r.fps()} for r in self.readers},
            self.last_run_check,
            backends={r.name: r.camera for r in self.readers},
            imu=self.imu_info if self.imu_reader is not None else None,
            imu_absent=self.imu_absent,
        )

    def hardware_check(self, request: cmd.HardwareCheck) -> cmd.HardwareCheckReport:
        """The MCU and camera checks of rig hardware check; see rig.daemon.hardware_check."""
        options = Options(**dataclasses.asdict(request))
        with self._mcu_run("rig hardware check"):
            report = run_hardware_check(self._doctor_inputs(), lambda: self.sync.link, options)
        return cmd.HardwareCheckReport(
            **report, backend=self.devices.backend, config=to_dict(self.config)
        )

    # -- preview -------------------------------------------------------------------------

    def _preview_start(self, request: cmd.PreviewStart):
        return self.preview.start_client(
            save_path=request.save_path,
            align=request.align,
            rate_hz=request.rate_hz or DEFAULT_RATE_HZ,
            grpc_port=request.grpc_port,
            marker_dictionary=request.marker_dictionary or DEFAULT_MARKER_DICTIONARY,
        )

    # -- status and control --------------------------------------------------------------

    def status(self) -> cmd.StatusReply:
        """Everything `rig status` shows."""
        info = self.sync.info
        data_root = self.config.data_root
        data_root.mkdir(parents=True, exist_ok=True)
        usage = shutil.disk_usage(data_root)
        session = self.session
        context = self.ports.context
        activity = self.activity
        settings = camera_settings(self.config)
        return cmd.StatusReply(
            backend=self.devices.backend,
            mcu={
                **info.as_dict(),
                "link": dict(self.sync.link.stats.__dict__),
                "rs_train": self.sync.rs_train_status(),
            },
            clock=self.sync.estimate().as_dict(),
            cameras={
                reader.name: {
                    "sensor": sensor.name,
                    "size": f"{sensor.width}x{sensor.height}",
                    "fps": reader.fps(),
                    "lost": reader.lost,
                    "host_behind": reader.host_behind,
                    "last_error": reader.last_error,
                    **settings[reader.name],
                }
                for reader, sensor in zip(
                    self.readers, (context.rs_sensor, context.gs_sensor), strict=True
                )
            },
            calibration_id=self._calibration_id(),
            calibration_missing=missing_message(self.calibration),
            fault=self.faults.current,
            data_root=str(data_root),
            disk_free_gb=round(usage.free / 1e9, 2),
            session=session.summary() if session else None,
            last_session=self.last_session,
            activity=activity.snapshot().as_dict() if activity else None,
            imu=self._imu_status(),
        )

    def handle(self, command: str, args: dict) -> dict:
        """Serve one control request (see :mod:`rig.daemon.commands`)."""
        return self._commands.handle(command, args)

    def _shutdown_request(self, _: cmd.Shutdown) -> cmd.Empty:
        threading.Thread(target=self.shutdown, daemon=True).start()
        return cmd.Empty()

    def serve(self, socket_path: Path, on_ready: Callable[[], None] | None = None) -> None:
        """Serve the control socket until shutdown (SIGTERM/SIGINT or a shutdown request).

        ControlError (the devices closed) when the socket cannot be served.
        """
        try:
            server = ControlServer(socket_path, self.handle)
        except BaseException:
            self.close()
            raise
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
            with contextlib.suppress(Exception):  # the MCU may be gone; closing goes on
                self.sync.stop_rs_train()
            self.sync.close()
        finally:
            self.devices.close()
