"""``rig doctor``: bring-up checks on the live rig, each one measured, each failure with its fix.

The daemon runs them holding the MCU (:func:`run_doctor`). It drives the MCU directly with
short probe schedules and watches the frame bus, the MCU's trigger edges and its strobe
inputs:

- probe A: the RS line at the capture rate and the GS line at twice that (two GS edges per
  RS frame), then a stop: the RS must deliver one frame per RS edge and none after the stop
  (it follows FSIN, it does not free-run), at the RS line's interval (a half-period interval
  means the lines are swapped); the GS one frame per GS edge at a plausible latency; each
  frame's exposure window must come back on its strobe input; no sequence gaps.
- probe B: a longer period; the RS frame interval must follow it.
- probe C: the LED pulsed over the whole RS frame exposure (the GS exposing in its middle),
  against the same run without it: both cameras must see a lit spot (the LED is in view).

The analysis functions are pure: they take what a probe collected and return a :class:`Check`.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_protocol.messages import Channel, SetSchedule, StrobeEdge, TriggerEdge
from firmware_protocol.schedule import build_schedule
from rig.backends.base import Frame
from rig.engine.bus import CameraFrame, Topic
from rig.engine.ports import SyncPort
from rig.engine.schedule_run import RunPorts

TRIGGER_PULSE_US = 10.0
CLOCK_WAIT_S = 15.0  # at most, for the clock model to converge before the probes
PROBE_A_S = 1.5
PROBE_B_S = 1.0
PROBE_LED_S = 0.8
AFTER_STOP_S = 1.0  # frames still arriving after the stop (render and delivery latency)
BACKLOG_MAX_S = 15.0  # a loaded host may deliver a probe's frames this long after the stop
BACKLOG_QUIET_S = 0.5  # no frame of the probe for this long: its backlog is delivered
CHANGED_PERIOD_FACTOR = 1.25  # probe B's period against the capture period
INTERVAL_TOLERANCE = 0.01  # a locked RS frame interval is within 1 % of its trigger period
FOLLOW_RATIO = (0.9, 1.1)  # frames per trigger edge of a camera that follows its line
PLAUSIBLE_LATENCY_US = (0.0, 5_000.0)  # trigger edge to exposure start, before discards
STROBE_AGREEMENT_US = 300.0  # strobe rising edge against the frame's exposure start
OFFSET_TOLERANCE_US = 500.0  # measured latency against the calibration's
LED_MAX_DUTY = 0.8  # the LED pulse as a fraction of the period, at most
LED_BLOCK_PX = 4
LED_SPOT_SNR = 10.0  # the LED spot against the spread of the rest of the image
LED_SPOT_MIN_DN = 3.0
RS_STROBE_INPUT = 0  # the RS exposure-active output goes to strobe input 0, the GS to 1
GS_STROBE_INPUT = 1


@dataclass(frozen=True)
class Check:
    """One line of the checklist: pass/fail, what was measured, and the fix when it fails."""

    name: str
    ok: bool
    measured: dict[str, Any]
    fix: str = ""


@dataclass
class Probe:
    """What one probe schedule produced: frames at their exposure start, edges, strobes."""

    period_us: float
    start_us: float
    stop_us: float
    frames: dict[str, list[tuple[float, Frame]]] = field(
        default_factory=lambda: {"rs": [], "gs": []}
    )
    edges: dict[int, list[float]] = field(default_factory=lambda: {Channel.RS: [], Channel.GS: []})
    strobes: dict[int, list[float]] = field(default_factory=dict)  # rising edges per input
    unplaced: dict[str, int] = field(default_factory=lambda: {"rs": 0, "gs": 0})  # no clock
    clock_uncertainty_us: float = 0.0  # how far a frame's placement on the MCU clock may be off

    def times(self, camera: str, *, until_us: float | None = None) -> list[float]:
        """Exposure-start times of a camera's frames (up to ``until_us``)."""
        return [t for t, _ in self.frames[camera] if until_us is None or t <= until_us]


class StrobeTap:
    """Collects the MCU's strobe edges while a probe runs (the daemon feeds it every event)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._edges: list[StrobeEdge] | None = None

    def feed(self, message: object) -> None:
        """An MCU event; strobe edges are kept while collecting."""
        if isinstance(message, StrobeEdge):
            with self._lock:
                if self._edges is not None:
                    self._edges.append(message)

    def start(self) -> None:
        """Collect from now on."""
        with self._lock:
            self._edges = []

    def stop(self) -> list[StrobeEdge]:
        """Stop collecting; return what came."""
        with self._lock:
            edges, self._edges = self._edges or [], None
        return edges


@dataclass(frozen=True)
class DoctorInputs:
    """What the daemon knows beyond the run ports."""

    ports: RunPorts
    strobes: StrobeTap
    link_stats: dict[str, int]
    cameras: dict[str, dict[str, Any]]  # per camera: lost, fps (the daemon's readers)
    last_run_check: str  # the run-check fault the last session ended on, "" if none


def run_doctor(inputs: DoctorInputs) -> list[Check]:
    """Run every check on the live rig (the caller holds the MCU); return the checklist."""
    ports = inputs.ports
    context = ports.context
    period_us = 1e6 / context.config.capture.fps
    ports.sync.wait_converged(CLOCK_WAIT_S)
    checks = [mcu_check(inputs), *camera_checks(inputs)]
    probe_a = run_probe(
        inputs, _schedule(ports, period_us, (0.25 * period_us, 0.75 * period_us)), PROBE_A_S
    )
    changed_us = period_us * CHANGED_PERIOD_FACTOR
    probe_b = run_probe(inputs, _schedule(ports, changed_us, (0.25 * changed_us,)), PROBE_B_S)
    cal = context.calibration.timing
    checks += [
        rs_follows_fsin(probe_a, probe_b, cal.rs_latency_us),
        gs_follows_trigger(probe_a, context.config.cameras.gs.frames_to_discard, cal.gs_latency_us),
        lines_not_swapped(probe_a),
        strobes_wired(probe_a),
        led_in_view(inputs),
        drops_and_throughput(probe_a),
        timing_offsets(probe_a, cal.rs_latency_us, cal.gs_latency_us, inputs.last_run_check),
    ]
    return checks


# -- probes --------------------------------------------------------------------------------


def _schedule(
    ports: RunPorts,
    period_us: float,
    gs_offsets_us: tuple[float, ...],
    led: tuple[float, float] | None = None,
) -> SetSchedule:
    return build_schedule(
        tick_hz=ports.sync.info.capabilities.tick_hz,
        period_us=period_us,
        rs_pulse_us=TRIGGER_PULSE_US,
        gs_pulse_us=TRIGGER_PULSE_US,
        gs_offsets_us=gs_offsets_us,
        led_pulse_us=led[1] if led else 0.0,
        led_offsets_us=(led[0],) if led else (),
    )


def run_probe(inputs: DoctorInputs, schedule: SetSchedule, duration_s: float) -> Probe:
    """Run ``schedule`` for ``duration_s``, stop, and keep watching for ``AFTER_STOP_S``."""
    ports = inputs.ports
    sync = ports.sync
    tick_us = 1e6 / sync.info.capabilities.tick_hz
    subscription = ports.bus.subscribe({Topic.FRAME, Topic.EDGE})
    inputs.strobes.start()
    collected: list[tuple[Topic, Any]] = []
    try:
        start_us = sync.run_schedule(schedule) * tick_us
        _collect(subscription.drain, collected, duration_s)
        sync.stop()
        stop_us = sync.device_us_at(time.monotonic_ns()) or start_us + duration_s * 1e6
        _collect(subscription.drain, collected, AFTER_STOP_S)
        _collect_backlog(subscription.drain, collected, sync, stop_us)
    finally:
        subscription.close()
        strobes = inputs.strobes.stop()
    probe = Probe(schedule.rs_period_ticks * tick_us, start_us, stop_us)
    probe.clock_uncertainty_us = sync.estimate().uncertainty_us
    earliest_us = start_us - probe.period_us / 2  # frames of earlier runs are not the probe's
    for topic, item in collected:
        if topic is Topic.FRAME:
            assert isinstance(item, CameraFrame)
            device_us = sync.device_us_at(item.frame.host_time_ns)
            if device_us is None:  # the clock model lost convergence for a moment
                probe.unplaced[item.camera] += 1
            elif device_us >= earliest_us:
                probe.frames[item.camera].append((device_us, item.frame))
        elif isinstance(item, TriggerEdge) and item.channel in probe.edges:
            probe.edges[item.channel].append(item.device_time_ticks * tick_us)
    for edge in strobes:
        if edge.rising:
            probe.strobes.setdefault(edge.input, []).append(edge.device_time_ticks * tick_us)
    return probe


def _collect(
    drain: Callable[[float], list[tuple[Topic, Any]]], into: list, duration_s: float
) -> None:
    deadline = time.monotonic() + duration_s
    while (left := deadline - time.monotonic()) > 0:
        into.extend(drain(min(left, 0.05)))


def _collect_backlog(
    drain: Callable[[float], list[tuple[Topic, Any]]],
    into: list,
    sync: SyncPort,
    stop_us: float,
) -> None:
    """Keep collecting while frames exposed before the stop still arrive (a loaded host).

    Frames exposed after the stop (a free-running RS) do not hold the probe open.
    """
    deadline = time.monotonic() + BACKLOG_MAX_S
    while time.monotonic() < deadline:
        items = drain(BACKLOG_QUIET_S)
        into.extend(items)
        late = [
            item
            for topic, item in items
            if topic is Topic.FRAME
            and (device_us := sync.device_us_at(item.frame.host_time_ns)) is not None
            and device_us < stop_us
        ]
        if not late:
            return


# -- measurements ----------------------------------------------------------------------------


def frame_interval_us(frames: list[tuple[float, Frame]]) -> float | None:
    """Median time between consecutive frames, per sequence step (None: under 3 frames)."""
    steps = [
        (t1 - t0) / (f1.sequence - f0.sequence)
        for (t0, f0), (t1, f1) in zip(frames, frames[1:], strict=False)
        if f1.sequence > f0.sequence
    ]
    return statistics.median(steps) if len(steps) >= 2 else None


def latencies_us(
    frame_times_us: list[float],
    edges_us: list[float],
    period_us: float,
    expected_latency_us: float = 0.0,
) -> list[float]:
    """Each frame's exposure start minus the trigger edge that made it.

    The edge is the one nearest to where the frame's expected latency puts it (within half
    a period): frames are placed on the MCU clock through the clock model, so a short
    latency can measure slightly negative, and "the latest edge before the frame" would
    then be the previous trigger.
    """
    edges = np.sort(np.asarray(edges_us, dtype=np.float64))
    out = []
    if not len(edges):
        return out
    for t in frame_times_us:
        made_at = t - expected_latency_us
        i = int(np.searchsorted(edges, made_at))
        nearest = min(
            (j for j in (i - 1, i) if 0 <= j < len(edges)), key=lambda j: abs(edges[j] - made_at)
        )
        if abs(edges[nearest] - made_at) < period_us / 2:
            out.append(float(t - edges[nearest]))
    return out


def _unplaced_fix(probe: Probe, camera: str) -> str:
    """The fix when a camera's frames came but none could be placed on the MCU clock."""
    if probe.frames[camera] or not probe.unplaced[camera]:
        return ""
    return (
        f"{probe.unplaced[camera]} {camera.upper()} frames came but none could be placed on the "
        "MCU clock (the clock model was not converged): see the mcu check"
    )


def _median(values: list[float]) -> float | None:
    return round(statistics.median(values), 1) if values else None


def _ratio(frames: int, edges: int) -> float | None:
    return round(frames / edges, 3) if edges else None


# -- checks -----------------------------------------------------------------------------------


def mcu_check(inputs: DoctorInputs) -> Check:
    """The MCU: found, versions, boot id, clock model converged, no events lost."""
    sync = inputs.ports.sync
    info = sync.info
    estimate = sync.estimate()
    lost = inputs.link_stats.get("events_lost", 0)
    measured = {
        "port": info.port,
        "protocol_version": info.protocol_version,
        "firmware_version": info.firmware_version,
        "boot_id": f"{info.boot_id:08x}",
        "clock_converged": estimate.converged,
        "clock_uncertainty_us": round(estimate.uncertainty_us, 2),
        "events_lost": lost,
    }
    fix = ""
    if not estimate.converged:
        fix = (
            f"the clock model has not converged ({estimate.reason}): check the USB link "
            "(rig mcu ping), use a direct USB port"
        )
    elif lost:
        fix = (
            f"{lost} MCU events were lost on the link: use a direct USB port and a short cable, "
            "and lower the event rate (fewer anchors, no strobes)"
        )
    return Check("mcu", not fix, measured, fix)


def camera_checks(inputs: DoctorInputs) -> list[Check]:
    """Each camera: found, sensor name, mode, serial (from the calibration), delivering."""
    context = inputs.ports.context
    out = []
    for name, sensor, intr in (
        ("rs", context.rs_sensor, context.calibration.rs),
        ("gs", context.gs_sensor, context.calibration.gs),
    ):
        status = inputs.cameras.get(name, {})
        lost = status.get("lost", "")
        measured = {
            "sensor": sensor.name,
            "mode": f"{sensor.width}x{sensor.height}",
            "serial": intr.serial,
            "lost": lost,
        }
        fix = (
            f"the {name.upper()} camera is lost ({lost}): check its cable and power" if lost else ""
        )
        out.append(Check(f"{name}_camera", not fix, measured, fix))
    return out


def rs_follows_fsin(probe_a: Probe, probe_b: Probe, rs_latency_us: float) -> Check:
    """Frames stop when the triggers stop; the interval follows a changed period; FSYNC INPUT."""
    rs_edges = probe_a.edges[Channel.RS]
    last_edge_us = max(rs_edges) if rs_edges else probe_a.stop_us
    after = [
        t for t in probe_a.times("rs") if t > last_edge_us + rs_latency_us + probe_a.period_us / 2
    ]
    interval_b = frame_interval_us(probe_b.frames["rs"])
    follows_b = (
        interval_b is not None
        and abs(interval_b - probe_b.period_us) <= INTERVAL_TOLERANCE * probe_b.period_us
    )
    fsync = sorted({str(f.extra["fsync"]) for _, f in probe_a.frames["rs"] if "fsync" in f.extra})
    measured = {
        "frames": len(probe_a.frames["rs"]),
        "frames_after_triggers_stopped": len(after),
        "interval_us": _round(frame_interval_us(probe_a.frames["rs"])),
        "period_us": round(probe_a.period_us, 1),
        "changed_period_us": round(probe_b.period_us, 1),
        "changed_interval_us": _round(interval_b),
        "fsync": fsync or "not reported by this backend",
    }
    fix = ""
    if unplaced := _unplaced_fix(probe_a, "rs"):
        fix = unplaced
    elif not probe_a.frames["rs"]:
        fix = (
            "no RS frames under trigger: check the FSIN wire to the RS module (1.8 V logic, "
            "level shifter, common ground), and that the RS runs in continuous FSIN sync"
        )
    elif len(after) > 1 or not follows_b:
        fix = (
            "the RS free-runs: its frames go on without triggers or do not follow a changed "
            "period, so it ignores FSIN. Check the FSIN wire to the RS module (1.8 V, common "
            "ground), that the RS is on its own FSIN net (set rig.oak_ffc4p_board_revision on "
            "an OAK-FFC-4P), and that the sensor runs in continuous FSIN sync"
        )
    elif fsync and fsync != ["INPUT"]:
        fix = f"the RS frames report frame-sync mode {', '.join(fsync)}, not INPUT"
    return Check("rs_follows_fsin", not fix, measured, fix)


def gs_follows_trigger(probe: Probe, frames_to_discard: int, gs_latency_us: float) -> Check:
    """One GS frame per GS edge, at a plausible latency after it."""
    gs_edges = probe.edges[Channel.GS]
    times = probe.times("gs")
    latency = _median(latencies_us(times, gs_edges, probe.period_us, gs_latency_us))
    ratio = _ratio(len(times) + probe.unplaced["gs"], len(gs_edges))
    low, high = PLAUSIBLE_LATENCY_US
    low -= round(probe.clock_uncertainty_us, 1)
    high += frames_to_discard * probe.period_us + round(probe.clock_uncertainty_us, 1)
    measured = {
        "frames": len(times),
        "frames_not_placed": probe.unplaced["gs"],
        "edges": len(gs_edges),
        "frames_per_edge": ratio,
        "latency_us": latency,
        "plausible_latency_us": [low, high],
    }
    fix = ""
    if unplaced := _unplaced_fix(probe, "gs"):
        fix = unplaced
    elif not times:
        fix = (
            f"no GS frames for {len(gs_edges)} GS trigger edges: check the GS trigger wire "
            "(1.8 V logic, common ground) and that the GS runs in snapshot mode"
        )
    elif ratio is None or not FOLLOW_RATIO[0] <= ratio <= FOLLOW_RATIO[1]:
        fix = (
            f"{len(times)} GS frames for {len(gs_edges)} GS edges, not one per edge: the GS "
            "sees another line's pulses (check the wiring and that the FSIN nets are split) or "
            "misses triggers (GS min_trigger_interval_us, exposure)"
        )
    elif latency is None or not low <= latency <= high:
        fix = (
            f"GS latency {latency} us is outside {low:g}..{high:g} us: check the GS trigger wiring"
        )
    return Check("gs_follows_trigger", not fix, measured, fix)


def lines_not_swapped(probe: Probe) -> Check:
    """The RS frame interval follows the RS line (probe A's GS line runs at twice its rate)."""
    interval = frame_interval_us(probe.frames["rs"])
    gs_frames = len(probe.frames["gs"])
    rs_edges, gs_edges = len(probe.edges[Channel.RS]), len(probe.edges[Channel.GS])
    measured = {
        "rs_interval_us": _round(interval),
        "rs_line_period_us": round(probe.period_us, 1),
        "gs_line_period_us": round(probe.period_us / 2, 1),
        "gs_frames": gs_frames,
        "rs_edges": rs_edges,
        "gs_edges": gs_edges,
    }
    rs_on_gs_line = interval is not None and abs(interval - probe.period_us / 2) < abs(
        interval - probe.period_us
    )
    gs_on_rs_line = bool(gs_frames) and abs(gs_frames - rs_edges) < abs(gs_frames - gs_edges)
    fix = ""
    if interval is None:
        fix = "too few RS frames to tell which line the RS follows (see rs_follows_fsin)"
    elif rs_on_gs_line or gs_on_rs_line:
        fix = (
            "the trigger lines are swapped: the RS follows the GS line"
            if rs_on_gs_line
            else "the GS follows the RS line"
        ) + ": swap the two trigger wires at the MCU (RS line to the RS FSIN, GS line to the GS)"
    return Check("lines_not_swapped", not fix, measured, fix)


def strobes_wired(probe: Probe) -> Check:
    """Each camera's exposure windows come back on its strobe input, at its frames' times."""
    measured: dict[str, Any] = {}
    problems = []
    for camera, strobe_input in (("rs", RS_STROBE_INPUT), ("gs", GS_STROBE_INPUT)):
        times = probe.times(camera)
        rising = np.sort(np.asarray(probe.strobes.get(strobe_input, []), dtype=np.float64))
        errors = [_nearest_distance_us(rising, t) for t in times] if len(rising) else []
        agreement = _median(errors)
        measured[camera] = {
            "strobe_input": strobe_input,
            "windows": len(rising),
            "frames": len(times),
            "median_disagreement_us": agreement,
        }
        if not times:
            continue
        if len(rising) < FOLLOW_RATIO[0] * len(times):
            problems.append(
                f"{camera.upper()}: {len(rising)} exposure windows on strobe input "
                f"{strobe_input} for {len(times)} frames"
            )
        elif agreement is None or agreement > STROBE_AGREEMENT_US:
            problems.append(
                f"{camera.upper()}: exposure windows {agreement} us away from the frames' "
                "exposure starts"
            )
    fix = ""
    if problems:
        fix = (
            "; ".join(problems)
            + ": wire each camera's STROBE (exposure-active) output to its MCU strobe input "
            f"(RS to {RS_STROBE_INPUT}, GS to {GS_STROBE_INPUT}), 1.8 V to 3.3 V through the "
            "level shifter, common ground"
        )
    return Check("strobes_wired", not fix, measured, fix)


def led_in_view(inputs: DoctorInputs) -> Check:
    """The LED, pulsed inside the GS exposure, lights an RS band and the GS frame."""
    ports = inputs.ports
    if not ports.sync.info.capabilities.has_led:
        return Check("led_in_view", False, {"has_led": False}, "this MCU has no LED output")
    context = ports.context
    cal = context.calibration.timing
    period_us = 1e6 / context.config.capture.fps
    e_rs = context.config.cameras.rs.exposure_us
    # The GS exposes while the middle RS rows do: GS edge = RS edge + L_rs + mid row - L_gs;
    # one LED pulse covers the whole RS frame's exposure, so the LED lights whatever row
    # it is imaged on, and the GS exposure with it.
    mid_row_us = cal.rs_latency_us + (cal.rows_read_out - 1) / 2 * cal.line_time_us
    gs_offset_us = mid_row_us - cal.gs_latency_us
    frame_exposure_us = (cal.rows_read_out - 1) * cal.line_time_us + e_rs
    pulse_us = min(frame_exposure_us, LED_MAX_DUTY * period_us)
    led_offset_us = cal.rs_latency_us
    dark = run_probe(inputs, _schedule(ports, period_us, (gs_offset_us,)), PROBE_LED_S)
    lit = run_probe(
        inputs, _schedule(ports, period_us, (gs_offset_us,), (led_offset_us, pulse_us)), PROBE_LED_S
    )
    return led_check(dark, lit)


def led_check(dark: Probe, lit: Probe) -> Check:
    """Compare LED-lit frames with dark ones: each camera must see a lit spot."""
    if not all(dark.frames[c] and lit.frames[c] for c in ("rs", "gs")):
        return Check(
            "led_in_view",
            False,
            {c: len(lit.frames[c]) for c in ("rs", "gs")},
            "no frames to look for the LED in (see the checks above)",
        )
    measured: dict[str, Any] = {}
    missing = []
    for camera in ("rs", "gs"):
        spot_dn, noise_dn = led_spot_dn(
            [f.image for _, f in lit.frames[camera]], [f.image for _, f in dark.frames[camera]]
        )
        seen = spot_dn >= max(LED_SPOT_SNR * noise_dn, LED_SPOT_MIN_DN)
        measured[camera] = {"spot_dn": round(spot_dn, 2), "noise_dn": round(noise_dn, 2)}
        if not seen:
            missing.append(camera.upper())
    fix = ""
    if missing:
        fix = (
            f"the LED is not seen by the {' and '.join(missing)} camera: put it in view of both "
            "cameras (through the beam splitter), powered, bright enough for the exposure, and "
            "keep the rig still during the check; the timing calibration needs it"
        )
    return Check("led_in_view", not fix, measured, fix)


def led_spot_dn(lit: list[np.ndarray], dark: list[np.ndarray]) -> tuple[float, float]:
    """Brightest block of the lit-minus-dark mean image, and the blocks' noise (DN).

    Blocks of ``LED_BLOCK_PX`` pixels square average the sensor noise away; the noise is the
    robust spread of all blocks (most of the image does not see the LED).
    """
    diff = _gray_mean(lit) - _gray_mean(dark)
    n = LED_BLOCK_PX
    h, w = (diff.shape[0] // n) * n, (diff.shape[1] // n) * n
    blocks = diff[:h, :w].reshape(h // n, n, w // n, n).mean(axis=(1, 3))
    noise = 1.4826 * float(np.median(np.abs(blocks - np.median(blocks))))
    return float(blocks.max() - np.median(blocks)), noise


def _gray_mean(images: list[np.ndarray]) -> np.ndarray:
    mean = np.mean([image.astype(np.float64) for image in images], axis=0)
    return mean.mean(axis=2) if mean.ndim == 3 else mean


def drops_and_throughput(probe: Probe) -> Check:
    """No sequence gaps, every trigger delivered, and the USB throughput at this rate."""
    duration_s = max((probe.stop_us - probe.start_us) / 1e6, 1e-3)
    measured: dict[str, Any] = {}
    problems = []
    for camera, channel in (("rs", Channel.RS), ("gs", Channel.GS)):
        frames = [f for _, f in probe.frames[camera]]
        sequences = sorted(f.sequence for f in frames)
        gaps = sum(b - a - 1 for a, b in zip(sequences, sequences[1:], strict=False) if b > a + 1)
        edges = len(probe.edges[channel])
        megabytes = sum(f.image.nbytes for f in frames) / 1e6
        measured[camera] = {
            "frames": len(frames),
            "edges": edges,
            "sequence_gaps": gaps,
            "fps": round(len(frames) / duration_s, 1),
            "usb_mb_per_s": round(megabytes / duration_s, 1),
        }
        if gaps:
            problems.append(f"{camera.upper()} lost {gaps} frames (sequence gaps)")
    fix = ""
    if problems:
        fix = (
            "; ".join(problems)
            + ": use a USB3 port and cable (no hub), or lower the fps or the resolution"
        )
    return Check("drops_and_throughput", not fix, measured, fix)


def timing_offsets(
    probe: Probe, rs_latency_us: float, gs_latency_us: float, last_run_check: str
) -> Check:
    """Each camera's measured trigger latency against the calibration's (late frames)."""
    measured: dict[str, Any] = {}
    problems = []
    for camera, channel, calibrated in (
        ("rs", Channel.RS, rs_latency_us),
        ("gs", Channel.GS, gs_latency_us),
    ):
        latency = _median(
            latencies_us(probe.times(camera), probe.edges[channel], probe.period_us, calibrated)
        )
        offset = None if latency is None else round(latency - calibrated, 1)
        measured[camera] = {
            "latency_us": latency,
            "calibrated_latency_us": calibrated,
            "offset_us": offset,
        }
        if offset is not None and abs(offset) > OFFSET_TOLERANCE_US:
            problems.append(
                f"{camera.upper()} frames arrive {offset / 1000:+.2f} ms from the calibration's "
                "predicted time"
            )
    if last_run_check:
        measured["last_session_ended_on"] = last_run_check
    fix = ""
    if problems:
        fix = "; ".join(problems) + ": the timing calibration is off: run rig calibrate timing"
    return Check("timing_calibration", not fix, measured, fix)


def _nearest_distance_us(sorted_us: np.ndarray, t_us: float) -> float:
    i = int(np.searchsorted(sorted_us, t_us))
    return float(np.min(np.abs(sorted_us[max(i - 1, 0) : i + 1] - t_us)))


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 1)
