"""Running the LED timing sweep on the rig (``rig calibrate timing --live``).

The daemon drives the MCU through the schedules of :func:`calibration.led_timing.plan_sweep`
in the schedule-run loop, collects both cameras' frames, attributes each frame to the LED
delay of its RS frame, fits the timing, and then verifies it (:func:`verify_timing`).

The verification commands the middle anchor with the timing under test and cycles three
LED pulses over the frames:

- at the GS mid-exposure: the RS band must be centred on the anchor row, and the GS frame
  sees the whole pulse (its plateau brightness);
- centred on the predicted start and on the predicted end of the GS exposure window: each
  GS frame must see half the plateau. A GS latency that is off by ``e`` moves the window
  by ``e`` under the pulse and changes that fraction by ``e / w`` (pulse width ``w``), which
  the RS check cannot see: the anchor delay subtracts exactly the latency that the mid
  pulse adds back.

A GS window that disagrees with the timing by more than ``GS_TOLERANCE_US`` fails it.

On a new rig (no timing in force) the sweep is planned on the nominal timing
(:func:`calibration.nominal.nominal_timing`: the longest line time that fits the frame)
with a wide GS window, run once to find the band and the GS trapezoid, and then again on
that first fit (:func:`run_led_sweep` with ``nominal_guess``).
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass

import numpy as np

from calibration.led_timing import (
    TRIGGER_PULSE_US,
    SweepStep,
    TimingCalibrationError,
    TimingResult,
    band_centroid_row,
    fit_timing,
    frame_brightness,
    plan_sweep,
)
from calibration.model import TimingCalibration
from calibration.timing_model import gs_delay_for_row_us, image_row_to_readout_row
from firmware_protocol.messages import SetSchedule
from firmware_protocol.schedule import build_schedule
from rig.backends.base import Frame
from rig.engine.pairing import Pairer
from rig.engine.progress import Progress
from rig.engine.schedule_run import ClientBase, RunPorts, SegmentOutcome, run_schedule

SETTLE_FRAMES = 2  # frames after a START before the LED delays are trusted
DARK_FRAMES = 8
VERIFY_CYCLES = 4  # frames of each verification pulse
VERIFY_ATTEMPTS = 3  # runs of the verification when every frame of a pulse was lost
GS_TOLERANCE_US = 8.0  # largest disagreement of the GS window edges with the timing
START_LEAD_S = 0.1  # the schedule starts this long after it is sent
DELIVERY_QUIET_S = 1.0  # no frame for this long after a stop: the missing ones will not come
COLLECT_SPARE_PERIODS = 2  # a run triggers this many RS periods beyond the frames it needs
COLLECT_SPARE_S = 0.15
RUN_OVERHEAD_S = 0.2  # per run beyond its triggers (stop, last frames): 0.02-0.4 s on the sim

# The verification's LED pulses, in the order they cycle over the frames.
MID, WINDOW_START, WINDOW_END = 0, 1, 2
VERIFY_PULSES = (MID, WINDOW_START, WINDOW_END)
VERIFY_FRAMES = SETTLE_FRAMES + len(VERIFY_PULSES) * VERIFY_CYCLES


@dataclass(frozen=True)
class Verification:
    """What the verification measured, against what the timing under test predicts."""

    anchor_row: float  # commanded (readout rows)
    measured_row: float  # centre of the RS band lit at the GS mid-exposure
    gs_plateau_dn: float  # GS brightness of the whole pulse
    gs_start_fraction: float  # of the pulse centred on the predicted window start (0.5)
    gs_end_fraction: float  # of the pulse centred on the predicted window end (0.5)
    gs_latency_error_us: float  # predicted minus measured window start
    gs_exposure_error_us: float  # predicted minus measured window length

    def gs_failure(self) -> str:
        """Why the GS window disagrees with the timing ("" if it agrees)."""
        if max(abs(self.gs_latency_error_us), abs(self.gs_exposure_error_us)) <= GS_TOLERANCE_US:
            return ""
        return (
            f"verification: the GS exposure window is not where the timing puts it (GS "
            f"latency off by {self.gs_latency_error_us:+.1f} us, exposure off by "
            f"{self.gs_exposure_error_us:+.1f} us; tolerance {GS_TOLERANCE_US:g} us): the GS "
            "fit is wrong; check the GS trigger and run the sweep again"
        )


@dataclass(frozen=True)
class SweepOutcome:
    """The fit, the verification and the raw samples (for the report)."""

    result: TimingResult
    verification: Verification
    rs_samples: list[tuple[float, float]]
    gs_samples: list[tuple[float, float]]


def trigger_duration_s(frames: int, period_s: float) -> float:
    """How long a run that needs ``frames`` RS frames triggers (from the schedule's send)."""
    return START_LEAD_S + (frames + COLLECT_SPARE_PERIODS) * period_s + COLLECT_SPARE_S


@dataclass(frozen=True)
class SweepPlan:
    """The schedule runs of a timing calibration: each one's step name and frames needed."""

    runs: tuple[tuple[str, int], ...]
    period_s: float  # the RS frame period the runs trigger at

    @property
    def frames(self) -> int:
        """RS frames the runs need in all."""
        return sum(frames for _, frames in self.runs)

    def run_s(self, frames: int) -> float:
        """Expected length of one run: its triggers, the stop and the last frames' delivery."""
        return trigger_duration_s(frames, self.period_s) + RUN_OVERHEAD_S

    @property
    def expected_s(self) -> float:
        """Expected length of the whole calibration (no verification run repeated)."""
        return sum(self.run_s(frames) for _, frames in self.runs)


class _FrameCollector(ClientBase):
    """Collects the frames of a schedule run that triggers ``frames`` RS periods.

    After the stop it waits until both cameras delivered that many frames of this run
    (:meth:`delivered`): a camera that delivers late (a loaded host) only makes it longer,
    and a frame that never comes (a dropped one) ends the wait once no frame of its camera
    has come for ``DELIVERY_QUIET_S`` (the RS free-runs after the stop: its frames do not
    keep a wait for a GS frame going).
    """

    def __init__(self, ports: RunPorts, frames: int, period_s: float) -> None:
        self._ports = ports
        self.wanted = frames
        self.duration_s = trigger_duration_s(frames, period_s)
        self.frames: list[tuple[str, Frame]] = []
        self.start_ticks = 0
        self._start_us = 0.0
        self._started_s = 0.0
        self._counts = {"rs": 0, "gs": 0}
        self.lost = 0  # frames the host queue lost (their notices)
        self._last_frame_s = dict.fromkeys(self._counts, time.monotonic())

    def started(self, start_ticks: int, pairer: Pairer) -> None:
        """Time the run from here."""
        self.start_ticks = start_ticks
        self._start_us = start_ticks * 1e6 / self._ports.sync.info.capabilities.tick_hz
        self._started_s = time.monotonic()

    def on_frame(self, camera: str, frame: Frame) -> None:
        """Keep a frame of this run (exposed after its start: not one of an earlier run
        delivered late) and count it; count a lost one's notice apart."""
        self._last_frame_s[camera] = time.monotonic()
        if frame.lost:
            self.lost += 1
            return
        device_us = self._ports.sync.device_us_at(frame.host_time_ns)
        if device_us is None or device_us >= self._start_us:
            self.frames.append((camera, frame))  # off the clock: kept, and counted as such
        if device_us is not None and device_us >= self._start_us:
            self._counts[camera] += 1

    def check(self, pairer: Pairer) -> SegmentOutcome | None:
        """Done once the run's frames were triggered."""
        if time.monotonic() - self._started_s >= self.duration_s:
            return SegmentOutcome.DONE
        return None

    def delivered(self) -> bool:
        """True once each camera delivered the run's frames, or its frames stopped coming."""
        now_s = time.monotonic()
        return all(
            count >= self.wanted or now_s - self._last_frame_s[camera] > DELIVERY_QUIET_S
            for camera, count in self._counts.items()
        )


def _collect(ports: RunPorts, schedule: SetSchedule, frames: int) -> _FrameCollector:
    """Run ``schedule`` for ``frames`` RS periods; the collector holds its start ticks, the
    frames and how many the host lost."""
    period_s = schedule.rs_period_ticks / ports.sync.info.capabilities.tick_hz
    collector = _FrameCollector(ports, frames, period_s)
    result = run_schedule(
        ports,
        schedule,
        collector,
        deadline_us=ports.context.pair_deadline_us,
        settled=collector.delivered,
        run_checks=False,  # the sweep measures the latencies the late-frame check relies on
    )
    if result.outcome is SegmentOutcome.PAUSED:
        raise TimingCalibrationError(f"a device fault stopped the sweep: {ports.faults.current}")
    if result.stop_error:
        raise TimingCalibrationError(f"the MCU did not stop: {result.stop_error}")
    return collector


def _frame_index(
    ports: RunPorts, frame: Frame, start_ticks: int, schedule: SetSchedule, latency_us: float
) -> int | None:
    tick_us = 1e6 / ports.sync.info.capabilities.tick_hz
    device_us = ports.sync.device_us_at(frame.host_time_ns)
    if device_us is None:
        return None
    period_us = schedule.rs_period_ticks * tick_us
    return round((device_us - latency_us - start_ticks * tick_us) / period_us)


def _sensor_row(ports: RunPorts, image_row: float | None) -> float | None:
    """Readout-order row of an image row (a bottom-up sensor reads the last image row first)."""
    if image_row is None:
        return None
    sensor = ports.context.rs_sensor
    return image_row_to_readout_row(image_row, sensor.height, sensor.readout_direction)


def _mean_frames(frames: list[Frame]) -> np.ndarray:
    return np.mean([f.image.astype(np.float64) for f in frames], axis=0)


def _period_us(ports: RunPorts) -> float:
    return 1e6 / ports.context.config.capture.fps


def dark_frames(ports: RunPorts, gs_offset_us: float) -> dict[str, np.ndarray]:
    """Mean RS and GS frames with the LED off."""
    schedule = build_schedule(
        tick_hz=ports.sync.info.capabilities.tick_hz,
        period_us=_period_us(ports),
        rs_pulse_us=TRIGGER_PULSE_US,
        gs_pulse_us=TRIGGER_PULSE_US,
        gs_offsets_us=(gs_offset_us,),
    )
    frames = _collect(ports, schedule, DARK_FRAMES).frames
    return {name: _mean_frames([f for n, f in frames if n == name]) for name in ("rs", "gs")}


# The first sweep on the nominal timing: its RS delays span the longest plausible readout,
# so a short true line time lights only the first part of them: three times as many.
NOMINAL_RS_POINTS = 96
NOMINAL_GS_MARGIN_US = 800.0  # GS window margin
NOMINAL_GS_STEP_US = 20.0
NOMINAL_PLAN = {
    "rs_points": NOMINAL_RS_POINTS,
    "gs_margin_us": NOMINAL_GS_MARGIN_US,
    "gs_step_us": NOMINAL_GS_STEP_US,
}
FIRST_SWEEP = "first sweep, nominal timing"
SWEEP = "sweep"


def sweep_plan(ports: RunPorts, *, pulse_us: float, nominal_guess: bool) -> SweepPlan:
    """The runs :func:`run_led_sweep` plans: per sweep its dark frames and steps, then the
    verification (a sweep's length does not depend on its guesses, so the sweep on the
    first sweep's fit has as many steps as one planned on the calibration in force)."""
    guess = ports.context.calibration.timing
    sweeps = [(FIRST_SWEEP, _plan(ports, guess, pulse_us, **NOMINAL_PLAN))] if nominal_guess else []
    sweeps.append((SWEEP, _plan(ports, guess, pulse_us)))
    runs = []
    for name, steps in sweeps:
        runs.append((f"{name}: dark frames", DARK_FRAMES))
        runs += [
            (f"{name}: step {number}/{len(steps)}", SETTLE_FRAMES + step.schedule.led_count)
            for number, step in enumerate(steps, 1)
        ]
    runs.append(("verifying", VERIFY_FRAMES))
    return SweepPlan(tuple(runs), _period_us(ports) / 1e6)


def run_led_sweep(
    ports: RunPorts,
    *,
    pulse_us: float = 200.0,
    nominal_guess: bool = False,
    progress: Progress | None = None,
) -> SweepOutcome:
    """Sweep, fit and verify; TimingCalibrationError when the LED is not seen or the fit fails.

    The working calibration only provides the guesses the sweep is planned around; with
    ``nominal_guess`` (no timing calibrated yet) a first, wider sweep finds them. Each
    schedule run (dark frames, a sweep step, the verification) is a step of ``progress``.
    """
    progress = progress or Progress("timing calibration")
    context = ports.context
    guess: TimingCalibration = context.calibration.timing
    rows = context.rs_sensor.rows_read_out
    first_steps = _plan(ports, guess, pulse_us, **NOMINAL_PLAN) if nominal_guess else []
    progress.plan(len(sweep_plan(ports, pulse_us=pulse_us, nominal_guess=nominal_guess).runs))
    if first_steps:
        first = _sweep_and_fit(ports, first_steps, guess, pulse_us, progress, FIRST_SWEEP)
        guess = TimingCalibration(
            first.result.line_time_us, first.result.rs_latency_us, first.result.gs_latency_us, rows
        )
    steps = _plan(ports, guess, pulse_us)
    outcome = _sweep_and_fit(ports, steps, guess, pulse_us, progress, SWEEP)
    result = outcome.result
    fitted = TimingCalibration(
        result.line_time_us, result.rs_latency_us, result.gs_latency_us, rows
    )
    verification = verify_timing(
        ports, fitted, result.gs_exposure_us, pulse_us, outcome.dark, progress
    )
    failure = verification.gs_failure()
    if failure:
        raise TimingCalibrationError(failure)
    return SweepOutcome(result, verification, outcome.rs_samples, outcome.gs_samples)


@dataclass(frozen=True)
class _Fit:
    """One sweep's fit, samples and dark frames."""

    result: TimingResult
    rs_samples: list[tuple[float, float]]
    gs_samples: list[tuple[float, float]]
    dark: dict[str, np.ndarray]


def _plan(
    ports: RunPorts, guess: TimingCalibration, pulse_us: float, **plan_options: float | int
) -> list[SweepStep]:
    """The sweep planned on ``guess`` for this rig's frame rate, sensor and exposures."""
    context = ports.context
    cams = context.config.cameras
    return plan_sweep(
        fps=context.config.capture.fps,
        tick_hz=ports.sync.info.capabilities.tick_hz,
        rows=context.rs_sensor.rows_read_out,
        line_time_guess_us=guess.line_time_us,
        rs_latency_guess_us=guess.rs_latency_us,
        gs_latency_guess_us=guess.gs_latency_us,
        rs_exposure_us=cams.rs.exposure_us,
        gs_exposure_us=cams.gs.exposure_us,
        pulse_us=pulse_us,
        **plan_options,
    )


def _sweep_and_fit(
    ports: RunPorts,
    steps: list[SweepStep],
    guess: TimingCalibration,
    pulse_us: float,
    progress: Progress,
    name: str,
) -> _Fit:
    """Run the sweep ``steps`` (planned on ``guess``) and fit it."""
    e_rs = ports.context.config.cameras.rs.exposure_us
    progress.step(f"{name}: dark frames")
    dark = dark_frames(ports, steps[0].gs_offset_us)
    rs_samples: list[tuple[float, float]] = []
    gs_samples: list[tuple[float, float]] = []
    for number, step in enumerate(steps, 1):
        progress.step(f"{name}: step {number}/{len(steps)}")
        n = step.schedule.led_count
        run = _collect(ports, step.schedule, SETTLE_FRAMES + n)
        for camera, frame in run.frames:
            # Exposure start after the RS edge: the GS also waits for its own offset.
            latency = (
                guess.rs_latency_us if camera == "rs" else step.gs_offset_us + guess.gs_latency_us
            )
            f = _frame_index(ports, frame, run.start_ticks, step.schedule, latency)
            if f is None or f < SETTLE_FRAMES:
                continue
            delay = step.led_delays_us[f % n]
            if camera == "rs":
                row = _sensor_row(ports, band_centroid_row(frame.image, dark["rs"]))
                if row is not None:
                    rs_samples.append((delay, row))
            else:
                gs_samples.append(
                    (delay - step.gs_offset_us, frame_brightness(frame.image, dark["gs"]))
                )
        if number == 1 and not rs_samples:
            raise TimingCalibrationError(
                f"no RS frame of the first sweep step showed the LED band ({len(run.frames)} "
                "frames came): is the LED in view of the RS camera, powered, and bright "
                "enough for the exposure?"
            )
    result = fit_timing(rs_samples, gs_samples, pulse_us, e_rs)
    return _Fit(result, rs_samples, gs_samples, dark)


def verify_timing(
    ports: RunPorts,
    timing: TimingCalibration,
    gs_exposure_us: float,
    pulse_us: float,
    dark: dict[str, np.ndarray] | None = None,
    progress: Progress | None = None,
) -> Verification:
    """Command the middle anchor with ``timing``; measure the RS band and the GS window.

    ``dark`` (mean LED-off frames) is measured first when not given. A run in which every
    frame of one of the three pulses was lost (a busy host) is run again, up to
    ``VERIFY_ATTEMPTS`` runs in all, each a step of ``progress``.
    """
    progress = progress or Progress("timing verification")
    caps = ports.sync.info.capabilities
    e_rs = ports.context.config.cameras.rs.exposure_us
    rows = timing.rows_read_out
    anchor_row = (rows - 1) / 2
    delay_us = gs_delay_for_row_us(anchor_row, timing, e_rs, gs_exposure_us)
    window_start_us = delay_us + timing.gs_latency_us
    window_end_us = window_start_us + gs_exposure_us
    gs_mid_us = window_start_us + gs_exposure_us / 2
    if dark is None:
        progress.step("verification: dark frames")
        dark = dark_frames(ports, delay_us)
    led_us = {  # pulse starts; each pulse is centred on its instant
        MID: gs_mid_us - pulse_us / 2,
        WINDOW_START: window_start_us - pulse_us / 2,
        WINDOW_END: window_end_us - pulse_us / 2,
    }
    schedule = build_schedule(
        tick_hz=caps.tick_hz,
        period_us=_period_us(ports),
        rs_pulse_us=TRIGGER_PULSE_US,
        gs_pulse_us=TRIGGER_PULSE_US,
        gs_offsets_us=(delay_us,),
        led_pulse_us=pulse_us,
        led_offsets_us=tuple(led_us[k] for k in VERIFY_PULSES),
    )
    gs_delay_us = schedule.gs_offsets_ticks[0] * 1e6 / caps.tick_hz
    rs_rows: list[float] = []
    gs_dn: dict[int, list[float]] = {MID: [], WINDOW_START: [], WINDOW_END: []}
    frames_lost = 0
    rs_seen = collections.Counter()  # what became of the RS frames (for the error)
    for attempt in range(1, VERIFY_ATTEMPTS + 1):
        progress.step(
            "verifying" if attempt == 1 else f"verifying again ({attempt}/{VERIFY_ATTEMPTS})"
        )
        run = _collect(ports, schedule, VERIFY_FRAMES)
        frames_lost += run.lost
        for camera, frame in run.frames:
            latency = timing.rs_latency_us if camera == "rs" else gs_delay_us + timing.gs_latency_us
            f = _frame_index(ports, frame, run.start_ticks, schedule, latency)
            if camera == "rs":
                rs_seen["came"] += 1
                rs_seen["off the MCU clock" if f is None else "placed"] += 1
            if f is None or f < SETTLE_FRAMES:
                continue
            pulse = f % len(led_us)
            if camera == "gs":
                gs_dn[pulse].append(frame_brightness(frame.image, dark["gs"]))
            elif pulse == MID:
                rs_seen["at the mid pulse"] += 1
                row = _sensor_row(ports, band_centroid_row(frame.image, dark["rs"]))
                if row is not None:
                    rs_rows.append(row)
        if rs_rows and all(gs_dn.values()):
            break
    if not rs_rows or not all(gs_dn.values()):
        raise TimingCalibrationError(_unverified(rs_rows, gs_dn, frames_lost, rs_seen))
    plateau = float(np.median(gs_dn[MID]))
    if plateau <= 0:
        raise TimingCalibrationError("verification: the GS camera did not see the LED pulse")
    start_fraction = float(np.median(gs_dn[WINDOW_START])) / plateau
    end_fraction = float(np.median(gs_dn[WINDOW_END])) / plateau
    # The window starts earlier than predicted by e: the start pulse is (0.5 + e/w) inside.
    latency_error_us = (start_fraction - 0.5) * pulse_us
    end_error_us = (0.5 - end_fraction) * pulse_us
    return Verification(
        anchor_row=anchor_row,
        measured_row=float(np.median(rs_rows)),
        gs_plateau_dn=plateau,
        gs_start_fraction=start_fraction,
        gs_end_fraction=end_fraction,
        gs_latency_error_us=latency_error_us,
        gs_exposure_error_us=end_error_us - latency_error_us,
    )


def _unverified(
    rs_rows: list[float],
    gs_dn: dict[int, list[float]],
    frames_lost: int,
    rs_seen: collections.Counter,
) -> str:
    """Why the verification has nothing to compare, and what to do about it."""
    names = {MID: "mid-exposure", WINDOW_START: "window start", WINDOW_END: "window end"}
    missing = [f"no GS frame of the {names[p]} pulse" for p, dn in gs_dn.items() if not dn]
    if not rs_rows:
        counts = ", ".join(f"{n} {what}" for what, n in rs_seen.items())
        missing.insert(
            0, f"the LED band was not seen on the RS camera (frames: {counts or 'none'})"
        )
    runs = f"in {VERIFY_ATTEMPTS} runs"
    if frames_lost:
        return (
            f"verification: {', '.join(missing)} {runs}; the host lost {frames_lost} frames "
            "(host_behind): it is too busy to keep up. Close other programs (or lower the "
            "frame rate) and run the calibration again"
        )
    return (
        f"verification: {', '.join(missing)} {runs}: check that the LED is in view of both "
        "cameras and that the GS trigger is wired (rig doctor), then run the calibration again"
    )
