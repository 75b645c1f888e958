"""The control commands: a typed request and reply per command, and the table that serves them.

The wire format is one JSON object per request (``command`` plus its arguments) and per
reply (the reply's fields); :mod:`rig.daemon.control` carries it. Arguments are checked
against the request type (unknown arguments and wrong types are refused with a message),
then by the request's own rules (bounds, arguments that go together): the daemon checks
every request with :func:`parse_request`, and the CLI checks with it too before sending,
so a raw client and the CLI get the same message. The CLI's option ranges use the bounds
declared here. The module imports nothing heavy: the CLI imports it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import TYPE_CHECKING, Any

from strictdata import ConfigError, from_dict

if TYPE_CHECKING:
    from rig.engine.session import SessionSummary
    from rig.preview.hub import PreviewStarted, PreviewStatus, PreviewStopped

MIN_PAIRS = 1
MIN_DURATION_S = 0.1
MIN_VIEWS = 3
MIN_CAPTURE_TIMEOUT_S = 1.0
MIN_PULSE_US = 1.0
MIN_CHECK_DURATION_S = 1.0
MIN_PINGS = 1
MIN_CAMERA_CONTROL = 1.0  # exposure_us and iso_gain (the config's own lower bounds)
PREVIEW_SUFFIX = ".rrd"


def at_least(what: str, value: float | None, minimum: float) -> None:
    """ValueError unless ``value`` (None: not given) is a finite number >= ``minimum``."""
    if value is not None and not (math.isfinite(value) and value >= minimum):
        raise ValueError(f"{what} must be at least {minimum:g}, got {value!r}")


# -- requests ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Ping:
    """Is the daemon there?"""


@dataclass(frozen=True)
class Status:
    """Everything `rig status` shows."""


@dataclass(frozen=True)
class SessionStart:
    """Start recording (None: the config's default)."""

    scene: str
    anchors: tuple[float, ...] | None = None
    tags: dict | None = None
    duration_s: float | None = None
    pairs: int | None = None
    raw: bool | None = None
    mode: str | None = None

    def __post_init__(self) -> None:
        if self.duration_s is None and self.pairs is None:
            raise ValueError(
                "a session needs an end: give pairs or duration_s, or both "
                "(rig session start --pairs N / --duration S)"
            )
        at_least("pairs", self.pairs, MIN_PAIRS)
        at_least("duration_s", self.duration_s, MIN_DURATION_S)
        if self.anchors is not None:
            if not self.anchors:
                raise ValueError(
                    "anchors needs at least one fraction (leave it out for the config's)"
                )
            if not all(math.isfinite(a) for a in self.anchors):
                raise ValueError(f"anchors must be finite fractions, got {list(self.anchors)}")


@dataclass(frozen=True)
class SessionStop:
    """Stop the running session."""


@dataclass(frozen=True)
class Sessions:
    """List the recorded sessions."""


@dataclass(frozen=True)
class PreviewStart:
    """Attach a preview client: a file sink at ``save_path``, else a gRPC server."""

    save_path: str | None = None
    align: bool = False
    rate_hz: float | None = None
    grpc_port: int | None = None
    marker_dictionary: str | None = None

    def __post_init__(self) -> None:
        if self.save_path is not None:
            path = PurePath(self.save_path)
            if not path.is_absolute() or path.suffix != PREVIEW_SUFFIX:
                raise ValueError(
                    f"save_path must be an absolute path to a {PREVIEW_SUFFIX} file, "
                    f"got {self.save_path!r}"
                )
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number, got {self.rate_hz!r}")
        if self.grpc_port is not None and not 1 <= self.grpc_port <= 65535:
            raise ValueError(f"grpc_port must be 1..65535, got {self.grpc_port}")


@dataclass(frozen=True)
class PreviewStatusRequest:
    """A preview client's counters and metrics; renews its lease."""

    preview_id: str


@dataclass(frozen=True)
class PreviewStop:
    """Detach a preview client."""

    preview_id: str


@dataclass(frozen=True)
class _LedPulse:
    """The LED pulse width an LED run fires."""

    pulse_us: float = 200.0

    def __post_init__(self) -> None:
        at_least("pulse_us", self.pulse_us, MIN_PULSE_US)


@dataclass(frozen=True)
class CalibrateTiming(_LedPulse):
    """Run the LED timing sweep, fit and verify."""


@dataclass(frozen=True)
class TimingPlanRequest(_LedPulse):
    """The LED sweep calibrate_timing would run now (nothing is run)."""


@dataclass(frozen=True)
class VerifyTiming(_LedPulse):
    """Verify the timing of the calibration in force with the LED (no sweep)."""


@dataclass(frozen=True)
class CaptureViews:
    """Capture still board views for intrinsics / homography calibration."""

    views: int
    capture_timeout_s: float = 120.0

    def __post_init__(self) -> None:
        at_least("views", self.views, MIN_VIEWS)
        at_least("capture_timeout_s", self.capture_timeout_s, MIN_CAPTURE_TIMEOUT_S)


@dataclass(frozen=True)
class Doctor:
    """Bring-up checks on the live rig (see rig.daemon.doctor)."""


@dataclass(frozen=True)
class HardwareCheck:
    """The first-day hardware checks on the live rig (see rig.daemon.hardware_check)."""

    duration_s: float = 30.0
    loopback: bool = False
    rs_input: int = 0
    gs_input: int = 1
    pings: int = 200

    def __post_init__(self) -> None:
        at_least("duration_s", self.duration_s, MIN_CHECK_DURATION_S)
        at_least("rs_input", self.rs_input, 0)
        at_least("gs_input", self.gs_input, 0)
        at_least("pings", self.pings, MIN_PINGS)
        if self.loopback and self.rs_input == self.gs_input:
            raise ValueError(
                f"rs_input and gs_input are both {self.rs_input}: with loopback each line "
                "loops back to its own input"
            )


@dataclass(frozen=True)
class CameraSet:
    """Change the cameras' exposure and gain live; the daemon's config follows."""

    rs_exposure_us: float | None = None
    rs_iso_gain: float | None = None
    gs_exposure_us: float | None = None
    gs_iso_gain: float | None = None

    def __post_init__(self) -> None:
        given = {k: v for k, v in dataclasses.asdict(self).items() if v is not None}
        if not given:
            raise ValueError(
                "camera_set needs at least one of rs_exposure_us, rs_iso_gain, gs_exposure_us, "
                "gs_iso_gain"
            )
        for name, value in given.items():
            at_least(name, value, MIN_CAMERA_CONTROL)

    def settings(self) -> dict[str, dict[str, float]]:
        """The values given, by camera: {"rs": {"exposure_us": ...}, ...}."""
        out: dict[str, dict[str, float]] = {}
        for name, value in dataclasses.asdict(self).items():
            if value is not None:
                camera, key = name.split("_", 1)
                out.setdefault(camera, {})[key] = value
        return out


@dataclass(frozen=True)
class ReloadCalibration:
    """Load the calibration in force again (after rig calibrate put a new one in force)."""


@dataclass(frozen=True)
class CalibrationStatusRequest:
    """What the calibration in force has and lacks, how old and how stale each part is."""


@dataclass(frozen=True)
class SimScene:
    """Switch what the simulated cameras see: "board", "led" or "room"."""

    scene: str


@dataclass(frozen=True)
class SimImuTruthRequest:
    """The simulated IMU's newest gyroscope samples as they truly were (tests compare the
    recorded sample times with it)."""


@dataclass(frozen=True)
class Shutdown:
    """Stop a running session, then stop serving."""


REQUESTS: dict[str, type] = {
    "ping": Ping,
    "status": Status,
    "session_start": SessionStart,
    "session_stop": SessionStop,
    "sessions": Sessions,
    "preview_start": PreviewStart,
    "preview_status": PreviewStatusRequest,
    "preview_stop": PreviewStop,
    "calibrate_timing": CalibrateTiming,
    "timing_plan": TimingPlanRequest,
    "verify_timing": VerifyTiming,
    "capture_views": CaptureViews,
    "doctor": Doctor,
    "hardware_check": HardwareCheck,
    "camera_set": CameraSet,
    "reload_calibration": ReloadCalibration,
    "calibration_status": CalibrationStatusRequest,
    "sim_scene": SimScene,
    "sim_imu_truth": SimImuTruthRequest,
    "shutdown": Shutdown,
}

# -- replies ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Empty:
    """A reply with nothing but ``ok``."""


@dataclass(frozen=True)
class StatusReply:
    """Devices, clock, cameras, calibration, fault, disk and sessions."""

    backend: str
    mcu: dict
    clock: dict
    cameras: dict
    calibration_id: str  # "" = none in force
    calibration_missing: str  # what it lacks and the commands that supply it ("" = complete)
    fault: str
    data_root: str
    disk_free_gb: float
    session: SessionSummary | None
    last_session: SessionSummary | None
    # The MCU run outside a session (calibration, view capture) and where it is: what,
    # step, done, total, unit, elapsed_s (rig.engine.progress); None when there is none.
    activity: dict | None = None
    # The board's IMU: name, rates, reports received, last error; or {"absent": why}.
    imu: dict = field(default_factory=dict)


@dataclass(frozen=True)
class CameraSettings:
    """The exposure and gain each camera runs with now (reply to ``camera_set``)."""

    cameras: dict  # {"rs": {"exposure_us": ..., "iso_gain": ...}, "gs": {...}}


@dataclass(frozen=True)
class SessionList:
    """The sessions under the data root."""

    sessions: list[dict] = field(default_factory=list)


@dataclass(frozen=True)
class TimingVerified:
    """The LED verification of a timing: RS band row and GS window (see rig.engine.led_sweep)."""

    verify_anchor_row: float
    verify_measured_row: float
    verify_gs_plateau_dn: float
    verify_gs_start_fraction: float
    verify_gs_end_fraction: float
    verify_gs_latency_error_us: float
    verify_gs_exposure_error_us: float
    verify_gs_ok: bool
    pulse_us: float
    calibration_id: str


@dataclass(frozen=True)
class TimingCalibrated:
    """The LED sweep's fit, its verification and the raw samples."""

    line_time_us: float
    line_time_uncertainty_us: float
    rs_latency_us: float
    rs_latency_uncertainty_us: float
    gs_latency_us: float
    gs_latency_uncertainty_us: float
    gs_exposure_us: float
    gs_exposure_uncertainty_us: float
    rs_residual_rms_rows: float
    pulse_us: float
    rs_exposure_us: float
    verify_anchor_row: float
    verify_measured_row: float
    verify_gs_latency_error_us: float
    verify_gs_exposure_error_us: float
    rs_samples: list[tuple[float, float]]
    gs_samples: list[tuple[float, float]]
    rows_read_out: int
    calibration_id: str  # the calibration in force the sweep ran with ("" = none)
    cameras: dict  # "rs"/"gs" -> serial and sensor mode the sweep ran on


@dataclass(frozen=True)
class ViewsCaptured:
    """Where the still views were written."""

    directory: str
    rs_dir: str
    gs_dir: str
    views: int
    pairs_seen: int
    cameras: dict  # "rs"/"gs" -> serial and sensor mode of the cameras that took them


@dataclass(frozen=True)
class CalibrationReloaded:
    """The calibration the daemon runs with now."""

    calibration_id: str  # "" = none in force
    missing: str  # "" = complete


@dataclass(frozen=True)
class CalibrationStatus:
    """The parts of the calibration in force (calibration.parts.part_status)."""

    calibration_id: str
    path: str
    complete: bool
    missing: str
    parts: list[dict]
    cameras: dict


@dataclass(frozen=True)
class SimImuTruth:
    """Each gyroscope sample's board time as stamped before jitter (ns) and its true MCU
    time (us), oldest first."""

    board_time_ns: list = field(default_factory=list)
    mcu_time_us: list = field(default_factory=list)


@dataclass(frozen=True)
class TimingPlan:
    """The schedule runs of the LED sweep, the frames they trigger and how long they take."""

    runs: int
    frames: int
    frame_rate_hz: float
    expected_s: float
    nominal_first: bool  # no timing in force: a first sweep on the nominal timing


@dataclass(frozen=True)
class SceneSwitched:
    """What the simulated cameras see now."""

    scene: str
    description: str


@dataclass(frozen=True)
class DoctorReport:
    """The checklist: each check's name, pass/fail, what it measured and its fix."""

    passed: bool
    checks: list[dict] = field(default_factory=list)


@dataclass(frozen=True)
class HardwareCheckReport:
    """The MCU and camera checks of rig hardware check, and what its report needs."""

    checks: list[dict]
    mcu: dict
    window: dict
    capture_write: dict  # the write rate the configured capture needs
    data_root: str
    calibration_id: str
    software: dict  # host and versions
    backend: str
    config: dict  # the config in force


if TYPE_CHECKING:
    Reply = (
        Empty
        | StatusReply
        | SessionSummary
        | SessionList
        | PreviewStarted
        | PreviewStatus
        | PreviewStopped
        | TimingVerified
        | TimingCalibrated
        | TimingPlan
        | ViewsCaptured
        | DoctorReport
        | HardwareCheckReport
        | CalibrationReloaded
        | CalibrationStatus
        | SceneSwitched
        | SimImuTruth
        | CameraSettings
    )

# -- the table --------------------------------------------------------------------------------


def parse_request(command: str, args: dict[str, Any]) -> object:
    """The typed request of ``command``; ValueError for an unknown command or bad arguments."""
    request_type = REQUESTS.get(command) if isinstance(command, str) else None
    if request_type is None:
        raise ValueError(f"unknown command {command!r}")
    try:
        return from_dict(request_type, args, command)
    except (ConfigError, OverflowError) as error:  # Overflow: an integer beyond a float
        raise ValueError(f"bad request: {error}") from None


class CommandTable:
    """Serves each command by the handler of its request type."""

    def __init__(self, handlers: Mapping[type, Callable[[Any], Reply]]) -> None:
        missing = [name for name, kind in REQUESTS.items() if kind not in handlers]
        if missing:
            raise TypeError(f"no handler for {', '.join(missing)}")
        self._handlers = dict(handlers)

    def handle(self, command: str, args: dict[str, Any]) -> dict[str, Any]:
        """Parse, run and encode one request (the reply's fields as a JSON-ready dict)."""
        request = parse_request(command, args)
        reply = self._handlers[type(request)](request)
        return dataclasses.asdict(reply)
