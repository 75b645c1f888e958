"""``rig doctor``: bring-up checks on the live rig, each one measured, each failure with its fix.

The daemon runs them holding the MCU (:func:`run_doctor`). It drives the MCU directly with
short probe schedules and watches the frame bus, the MCU's trigger edges and its strobe
inputs:

- probe A: the RS line at the capture rate and the GS line at twice that (two GS edges per
  RS frame), then a stop of every line: the RS must deliver one frame per RS edge at the RS
  line's interval (a half-period interval means the lines are swapped); the GS one frame
  per GS edge at a plausible latency; each frame's exposure window must come back on its
  strobe input; no sequence gaps. (After the stop a sensor in continuous FSIN sync
  free-runs on its own clock: frames then are counted, not held against it.)
- probe B: a longer period; the RS frame interval must follow it (a free-running RS, one
  that ignores FSIN, keeps its own).
- probe C: the LED pulsed over the whole RS frame exposure (the GS exposing in its middle),
  against the same run without it: both cameras must see a lit spot (the LED is in view).

Each probe also records how the host kept up (:class:`HostLoad`): how busy its CPU was,
the frames delivered late, the frames a camera lost in its hand-off queue because the host
was behind (lost-frame notices on the bus, the backends' ``host_behind_drops``), and the
sequence gaps. A shortfall the host explains (the frames that came follow their own line,
and the host lost the rest or was loaded) is the host's (:attr:`Check.host`), not a wiring
fault: a camera whose trigger is not connected delivers no frames at all, and swapped lines
give frames on the other line's edges.

The analysis functions are pure: they take what a probe collected and return a :class:`Check`.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_protocol.messages import Channel, SetSchedule, StrobeEdge, TriggerEdge
from firmware_protocol.schedule import build_schedule
from rig.backends.base import Frame
from rig.backends.imu import ImuInfo
from rig.engine import host_load
from rig.engine.bus import CameraFrame, Topic
from rig.engine.ports import SyncPort
from rig.engine.progress import Progress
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
RELOCK_EDGES = 8  # probe B's first RS edges, while the RS re-locks to the new period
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
LATE_DELIVERY_US = 200_000.0  # a frame received this long after its exposure ended is late
HOST_LATE_FRACTION = 0.1  # of a camera's frames received late: the host fell behind
HOST_FIX = "close other programs (or lower capture.fps) and re-run rig doctor"
CAMERAS = (("rs", Channel.RS), ("gs", Channel.GS))
# The doctor's steps, as its progress names them; the LED's only with an LED output.
PROBE_STEPS = (
    "waiting for the clock model",
    "probe A: both trigger lines at the capture rate",
    "probe B: the RS at a longer period",
)
LED_STEPS = ("probe C: the LED off", "probe C: the LED on")


@dataclass(frozen=True)
class Check:
    """One line of the checklist: pass/fail, what was measured, and the fix when it fails.

    ``host`` marks a failure that is the host's (it could not keep up), not the rig's.
    """

    name: str
    ok: bool
    measured: dict[str, Any]
    fix: str = ""
    host: bool = False


def _per_camera(value: Any) -> dict[str, Any]:
    return {"rs": value, "gs": value}


@dataclass
class HostLoad:
    """How the host kept up while a probe ran: its CPU, and the frames it lost or was late with."""

    wall_s: float = 0.0
    cpu_busy_fraction: float | None = None  # of all cores, from /proc/stat over the probe
    load_per_core: float | None = None  # the 1-minute load average per core, at the end
    daemon_cpu_cores: float | None = None  # this process's CPU seconds per wall second
    # Frames lost in a hand-off queue because the host was behind: the backends' counters over
    # the probe, or the lost-frame notices of the probe's frames, whichever is more.
    host_behind_drops: dict[str, int] = field(default_factory=lambda: _per_camera(0))
    received: dict[str, int] = field(default_factory=lambda: _per_camera(0))  # any run's
    late: dict[str, int] = field(default_factory=lambda: _per_camera(0))  # > LATE_DELIVERY_US
    max_delivery_lag_us: dict[str, float | None] = field(default_factory=lambda: _per_camera(None))

    def busy(self) -> bool:
        """The host was too busy to keep up during the probe (``host_load.saturated``)."""
        return host_load.saturated(self.cpu_busy_fraction, self.load_per_core)

    def late_frames(self, camera: str) -> int:
        """The camera's frames received late, when they are a sign of a host behind (else 0)."""
        late = self.late.get(camera, 0)
        return late if late and late >= HOST_LATE_FRACTION * self.received.get(camera, 0) else 0

    def count_delivery(self, camera: str, lag_us: float) -> None:
        """A frame of ``camera`` received ``lag_us`` after its exposure ended."""
        self.received[camera] = self.received.get(camera, 0) + 1
        if lag_us > LATE_DELIVERY_US:
            self.late[camera] = self.late.get(camera, 0) + 1
        worst = self.max_delivery_lag_us.get(camera)
        self.max_delivery_lag_us[camera] = lag_us if worst is None else max(worst, lag_us)


@dataclass
class Probe:
    """What one probe schedule produced: frames at their exposure start, edges, strobes, and
    how the host kept up."""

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
    host: HostLoad = field(default_factory=HostLoad)

    def under_trigger(self, camera: str, settle_edges: int = 0) -> list[tuple[float, Frame]]:
        """A camera's frames exposed while the RS line pulsed (an RS in continuous FSIN
        sync free-runs before and after: those frames say nothing about the wiring), from
        its ``settle_edges``-th RS edge on (a train that started at a new period or phase
        gives unsynchronised frames while the sensor re-locks)."""
        edges = sorted(self.edges[Channel.RS])
        if len(edges) <= settle_edges:
            return self.frames[camera] if not edges else []
        first_us, last_us = edges[settle_edges], edges[-1] + self.period_us
        return [(t, frame) for t, frame in self.frames[camera] if first_us <= t <= last_us]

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
    # Per camera, its backend: its ``host_behind_drops`` (frames lost in its hand-off queue
    # because the host fell behind; a backend without one has 0) are read around each probe.
    backends: Mapping[str, object] = field(default_factory=dict)
    imu: ImuInfo | None = None  # the board's IMU (None: there is none, and why)
    imu_absent: str = ""


def run_doctor(inputs: DoctorInputs, progress: Progress | None = None) -> list[Check]:
    """Run every check on the live rig (the caller holds the MCU); return the checklist.

    Each step (the clock, probe A, probe B, probe C dark and lit) is a step of ``progress``.
    """
    progress = progress or Progress("rig doctor", unit="step")
    ports = inputs.ports
    context = ports.context
    led_steps = len(LED_STEPS) if ports.sync.info.capabilities.has_led else 0
    progress.plan(len(PROBE_STEPS) + led_steps)
    period_us = 1e6 / context.config.capture.fps
    progress.step(PROBE_STEPS[0])
    ports.sync.wait_converged(CLOCK_WAIT_S)
    checks = [mcu_check(inputs), *camera_checks(inputs)]
    progress.step(PROBE_STEPS[1])
    probe_a = run_probe(
        inputs, _schedule(ports, period_us, (0.25 * period_us, 0.75 * period_us)), PROBE_A_S
    )
    changed_us = period_us * CHANGED_PERIOD_FACTOR
    progress.step(PROBE_STEPS[2])
    probe_b = run_probe(inputs, _schedule(ports, changed_us, (0.25 * changed_us,)), PROBE_B_S)
    cal = context.calibration.timing
    checks += [
        rs_follows_fsin(probe_a, probe_b, cal.rs_latency_us),
        gs_follows_trigger(probe_a, context.config.cameras.gs.frames_to_discard, cal.gs_latency_us),
        lines_not_swapped(probe_a, cal.rs_latency_us, cal.gs_latency_us),
        strobes_wired(probe_a),
        led_in_view(inputs, progress),
        drops_and_throughput(probe_a),
        timing_offsets(probe_a, cal.rs_latency_us, cal.gs_latency_us, inputs.last_run_check),
    ]
    checks.append(host_kept_up({"A": probe_a, "B": probe_b}, checks))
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
    """Run ``schedule`` for ``duration_s``, stop, and keep watching for ``AFTER_STOP_S``.

    The probe also gets how the host kept up meanwhile (:class:`HostMeter`, each frame's
    delivery lag, the lost-frame notices).
    """
    ports = inputs.ports
    sync = ports.sync
    tick_us = 1e6 / sync.info.capabilities.tick_hz
    subscription = ports.bus.subscribe({Topic.FRAME, Topic.EDGE, Topic.LOST})
    received_ns: list[int] = []  # when each collected item was taken off the bus

    def drain(timeout_s: float) -> list[tuple[Topic, Any]]:
        items = subscription.drain(timeout_s)
        received_ns.extend([time.monotonic_ns()] * len(items))
        return items

    inputs.strobes.start()
    collected: list[tuple[Topic, Any]] = []
    meter = HostMeter(inputs.backends)
    try:
        start_us = sync.run_schedule(schedule) * tick_us
        _collect(drain, collected, duration_s)
        sync.stop_rs_train()  # every line: the RS frames must stop with the triggers
        stop_us = sync.device_us_at(time.monotonic_ns()) or start_us + duration_s * 1e6
        _collect(drain, collected, AFTER_STOP_S)
        _collect_backlog(drain, collected, sync, stop_us)
    finally:
        subscription.close()
        strobes = inputs.strobes.stop()
    probe = Probe(schedule.rs_period_ticks * tick_us, start_us, stop_us)
    probe.host = meter.stop()
    probe.clock_uncertainty_us = sync.estimate().uncertainty_us
    earliest_us = start_us - probe.period_us / 2  # frames of earlier runs are not the probe's
    timing = ports.context.calibration.timing
    readout_us = {"rs": (timing.rows_read_out - 1) * timing.line_time_us, "gs": 0.0}
    notices = _per_camera(0)  # lost-frame notices of the probe's frames
    for (topic, item), taken_ns in zip(collected, received_ns, strict=True):
        if topic in (Topic.FRAME, Topic.LOST):
            assert isinstance(item, CameraFrame)
            device_us = sync.device_us_at(item.frame.host_time_ns)
            if item.frame.lost:  # exposed, its pixels lost before the host
                if device_us is None or device_us >= earliest_us:
                    notices[item.camera] = notices.get(item.camera, 0) + 1
                continue
            exposed_us = readout_us.get(item.camera, 0.0) + item.frame.exposure_us
            lag_us = _delivery_lag_us(sync, item.frame, device_us, exposed_us, taken_ns)
            probe.host.count_delivery(item.camera, lag_us)
            if device_us is None:  # the clock model lost convergence for a moment
                probe.unplaced[item.camera] += 1
            elif device_us >= earliest_us:
                probe.frames[item.camera].append((device_us, item.frame))
        elif isinstance(item, TriggerEdge) and item.channel in probe.edges:
            probe.edges[item.channel].append(item.device_time_ticks * tick_us)
    for camera, count in notices.items():
        drops = probe.host.host_behind_drops
        drops[camera] = max(drops.get(camera, 0), count)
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


def _delivery_lag_us(
    sync: SyncPort, frame: Frame, device_us: float | None, exposed_us: float, taken_ns: int
) -> float:
    """How long after its exposure ended a frame was taken off the bus.

    On the MCU clock when the clock model places both (the frame's exposure start, the
    receive time), else on the host clock.
    """
    taken_us = sync.device_us_at(taken_ns) if device_us is not None else None
    if device_us is not None and taken_us is not None:
        return taken_us - (device_us + exposed_us)
    return (taken_ns - frame.host_time_ns) / 1000 - exposed_us


class HostMeter:
    """Measures the host while a probe runs: CPU, this process's CPU, backends' queue drops."""

    def __init__(self, backends: Mapping[str, object]) -> None:
        self._backends = backends
        self._drops = self._host_behind_drops()
        self._cpu = host_load.CpuMeter()
        self._process_s = time.process_time()
        self._wall_s = time.monotonic()

    def _host_behind_drops(self) -> dict[str, int]:
        # Backends without the counter (the OAK backend, older objects) lost none this way.
        return {
            name: int(getattr(backend, "host_behind_drops", 0) or 0)
            for name, backend in self._backends.items()
        }

    def stop(self) -> HostLoad:
        """What the host did since this meter started."""
        wall_s = max(time.monotonic() - self._wall_s, 1e-6)
        drops = self._host_behind_drops()
        load = HostLoad(wall_s=round(wall_s, 2))
        load.cpu_busy_fraction = self._cpu.busy_fraction()
        load.daemon_cpu_cores = round((time.process_time() - self._process_s) / wall_s, 2)
        load.load_per_core = host_load.load_per_core()
        for name, count in drops.items():
            load.host_behind_drops[name] = max(0, count - self._drops.get(name, 0))
        return load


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


def sequence_gaps(frames: list[tuple[float, Frame]]) -> int:
    """Frames missing between the sequence numbers of the frames that came."""
    sequences = sorted(f.sequence for _, f in frames)
    return sum(b - a - 1 for a, b in zip(sequences, sequences[1:], strict=False) if b > a + 1)


def line_matches(
    frame_times_us: list[float],
    own_edges_us: list[float],
    other_edges_us: list[float],
    latency_us: float = 0.0,
) -> tuple[int, int]:
    """How many frames an edge of their own line made, and how many the other line's.

    Each frame, moved back by its expected latency, counts for the line with the nearer
    edge. Frames the host lost or delivered late do not move the others: the frames that
    came still sit on their own line's edges, while swapped wires put them on the other's.
    """
    own = np.sort(np.asarray(own_edges_us, dtype=np.float64))
    other = np.sort(np.asarray(other_edges_us, dtype=np.float64))
    on_own = on_other = 0
    for t in frame_times_us:
        made_at = t - latency_us
        d_own = _nearest_distance_us(own, made_at) if len(own) else float("inf")
        d_other = _nearest_distance_us(other, made_at) if len(other) else float("inf")
        if d_own <= d_other:
            on_own += 1
        else:
            on_other += 1
    return on_own, on_other


def host_lost(probe: Probe, camera: str) -> int:
    """Frames of ``camera`` the host lost: its queue's drops or the sequence gaps, whichever
    is more (a queue drop is a gap too; frames the clock could not place leave gaps)."""
    gaps = max(0, sequence_gaps(probe.frames[camera]) - probe.unplaced[camera])
    return max(gaps, probe.host.host_behind_drops.get(camera, 0))


def host_evidence(probe: Probe, camera: str, *, with_gaps: bool = True) -> list[str]:
    """What says the host fell behind during the probe, for ``camera``; empty if nothing."""
    name = camera.upper()
    host = probe.host
    evidence = []
    drops = host.host_behind_drops.get(camera, 0)
    if drops:
        evidence.append(f"{drops} {name} frames lost in the host's queue")
    gaps = max(0, sequence_gaps(probe.frames[camera]) - probe.unplaced[camera])
    if with_gaps and gaps > drops:
        evidence.append(f"{gaps} {name} frames missing between sequence numbers")
    if late := host.late_frames(camera):
        evidence.append(
            f"{late} of {host.received[camera]} {name} frames received over "
            f"{LATE_DELIVERY_US / 1000:g} ms after their exposure"
        )
    if host.busy():
        evidence.append(_cpu_phrase(host))
    return evidence


def _cpu_phrase(host: HostLoad) -> str:
    if host.cpu_busy_fraction is not None:
        busy = f"CPU {_percent(host.cpu_busy_fraction):g} % busy during the probe"
    else:
        busy = f"load average {host.load_per_core:g} per core"
    if host.daemon_cpu_cores is not None:
        busy += f" ({host.daemon_cpu_cores:g} cores in the daemon)"
    return busy


def host_figures(probe: Probe, camera: str) -> dict[str, Any]:
    """The host's figures for one camera in a probe (a check's details)."""
    host = probe.host
    return {
        "cpu_busy_percent": _percent(host.cpu_busy_fraction),
        "daemon_cpu_cores": host.daemon_cpu_cores,
        "sequence_gaps": sequence_gaps(probe.frames[camera]),
        "host_queue_drops": host.host_behind_drops.get(camera, 0),
        "late_frames": host.late.get(camera, 0),
        "frames_received": host.received.get(camera, 0),
    }


def host_explains_shortfall(probe: Probe, camera: str, latency_us: float) -> list[str]:
    """The host's evidence when it explains ``camera`` delivering fewer frames than edges.

    It does when the frames that came follow their own line's edges and either the frames
    the host lost make up the shortfall or the host was loaded (a busy CPU, late frames).
    Empty when it does not: no frames at all with nothing lost (an unconnected trigger),
    frames on the other line's edges (swapped wires), or no sign of a host behind.
    """
    evidence = host_evidence(probe, camera)
    if not evidence:
        return []
    channel, other = (Channel.RS, Channel.GS) if camera == "rs" else (Channel.GS, Channel.RS)
    times = probe.times(camera)
    on_own, _ = line_matches(times, probe.edges[channel], probe.edges[other], latency_us)
    if times and on_own < FOLLOW_RATIO[0] * len(times):
        return []
    edges = len(probe.edges[channel])
    delivered = len(times) + probe.unplaced[camera]
    if edges and delivered + host_lost(probe, camera) >= FOLLOW_RATIO[0] * edges:
        return evidence
    loaded = probe.host.busy() or probe.host.late_frames(camera)
    return evidence if times and loaded else []


def host_loaded(probe: Probe, camera: str) -> bool:
    """The host shows it fell behind (its queue's drops, a busy CPU, late frames), beyond
    sequence gaps alone (which the USB link can make too)."""
    return bool(host_evidence(probe, camera, with_gaps=False))


def _host_fix(what: str, evidence: list[str]) -> str:
    return f"the host could not keep up: {what}; {', '.join(evidence)}: {HOST_FIX}"


def _shortfall(
    probe: Probe, camera: str, what: str, evidence: list[str]
) -> tuple[str, bool, dict[str, Any]]:
    """The fix, whether it is the host's, and the host's figures, for a shortfall the host
    side explains: the host's when it was loaded, else frames lost on their way to it."""
    figures = host_figures(probe, camera)
    if host_loaded(probe, camera):
        return _host_fix(what, evidence), True, figures
    fix = (
        f"{what}; {', '.join(evidence)}: the frames were lost on their way to the host, not "
        "at the trigger: see drops_and_throughput"
    )
    return fix, False, figures


def _percent(fraction: float | None) -> float | None:
    return None if fraction is None else round(100 * fraction, 1)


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
    """Frames come under trigger; the interval follows a changed period; FSYNC INPUT."""
    rs_edges = probe_a.edges[Channel.RS]
    last_edge_us = max(rs_edges) if rs_edges else probe_a.stop_us
    after = [
        t for t in probe_a.times("rs") if t > last_edge_us + rs_latency_us + probe_a.period_us / 2
    ]
    interval_b = frame_interval_us(probe_b.under_trigger("rs", RELOCK_EDGES))
    follows_b = (
        interval_b is not None
        and abs(interval_b - probe_b.period_us) <= INTERVAL_TOLERANCE * probe_b.period_us
    )
    fsync = sorted({str(f.extra["fsync"]) for _, f in probe_a.frames["rs"] if "fsync" in f.extra})
    measured = {
        "frames": len(probe_a.frames["rs"]),
        "frames_after_triggers_stopped": len(after),
        "interval_us": _round(frame_interval_us(probe_a.under_trigger("rs"))),
        "period_us": round(probe_a.period_us, 1),
        "changed_period_us": round(probe_b.period_us, 1),
        "changed_interval_us": _round(interval_b),
        "fsync": fsync or "not reported by this backend",
    }
    fix, host, figures = "", False, {}
    if unplaced := _unplaced_fix(probe_a, "rs"):
        fix = unplaced
    elif not probe_a.frames["rs"]:
        if evidence := host_explains_shortfall(probe_a, "rs", rs_latency_us):
            what = f"no RS frames came for {len(rs_edges)} RS edges"
            fix, host, figures = _shortfall(probe_a, "rs", what, evidence)
        else:
            fix = (
                "no RS frames under trigger: check the FSIN wire to the RS module (1.8 V logic, "
                "level shifter, common ground), and that the RS runs in continuous FSIN sync"
            )
    elif not follows_b and (evidence := host_explains_shortfall(probe_b, "rs", rs_latency_us)):
        # The frames that came sit on the RS edges: the host lost the others.
        what = (
            f"{len(probe_b.frames['rs'])} RS frames for {len(probe_b.edges[Channel.RS])} RS "
            "edges at the changed period, on the RS line's edges"
        )
        fix, host, figures = _shortfall(probe_b, "rs", what, evidence)
    elif not follows_b:
        fix = (
            "the RS free-runs: its frame interval does not follow a changed trigger "
            "period, so it ignores FSIN. Check the FSIN wire to the RS module (1.8 V, common "
            "ground), that the RS is on its own FSIN net (set rig.oak_ffc4p_board_revision on "
            "an OAK-FFC-4P), and that the sensor runs in continuous FSIN sync"
        )
    elif fsync and fsync != ["INPUT"]:
        fix = f"the RS frames report frame-sync mode {', '.join(fsync)}, not INPUT"
    if figures:
        measured["host"] = figures
    return Check("rs_follows_fsin", not fix, measured, fix, host=host)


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
    fix, host = "", False
    short = ratio is not None and ratio < FOLLOW_RATIO[0]
    evidence = host_explains_shortfall(probe, "gs", gs_latency_us) if short else []
    if unplaced := _unplaced_fix(probe, "gs"):
        fix = unplaced
    elif evidence:
        what = f"{len(times)} GS frames for {len(gs_edges)} GS edges, on the GS line's edges"
        fix, host, measured["host"] = _shortfall(probe, "gs", what, evidence)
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
    return Check("gs_follows_trigger", not fix, measured, fix, host=host)


def lines_not_swapped(
    probe: Probe, rs_latency_us: float = 0.0, gs_latency_us: float = 0.0
) -> Check:
    """The RS frame interval follows the RS line (probe A's GS line runs at twice its rate).

    A GS frame count nearer the RS line's edge count is the host's, not swapped wires, when
    the host explains the GS shortfall (the GS frames that came sit on the GS line's edges).
    """
    interval = frame_interval_us(probe.under_trigger("rs"))
    gs_frames = len(probe.frames["gs"])
    rs_edges, gs_edges = len(probe.edges[Channel.RS]), len(probe.edges[Channel.GS])
    rs_lines = line_matches(
        probe.times("rs"), probe.edges[Channel.RS], probe.edges[Channel.GS], rs_latency_us
    )
    gs_lines = line_matches(
        probe.times("gs"), probe.edges[Channel.GS], probe.edges[Channel.RS], gs_latency_us
    )
    measured: dict[str, Any] = {
        "rs_interval_us": _round(interval),
        "rs_line_period_us": round(probe.period_us, 1),
        "gs_line_period_us": round(probe.period_us / 2, 1),
        "gs_frames": gs_frames,
        "rs_edges": rs_edges,
        "gs_edges": gs_edges,
        "rs_frames_on_rs_gs_edges": list(rs_lines),
        "gs_frames_on_gs_rs_edges": list(gs_lines),
    }
    rs_on_gs_line = interval is not None and abs(interval - probe.period_us / 2) < abs(
        interval - probe.period_us
    )
    gs_on_rs_line = bool(gs_frames) and abs(gs_frames - rs_edges) < abs(gs_frames - gs_edges)
    fix, host = "", False
    if interval is None:
        if evidence := host_explains_shortfall(probe, "rs", rs_latency_us):
            what = f"{len(probe.frames['rs'])} RS frames for {rs_edges} RS edges"
            fix, host, measured["host"] = _shortfall(probe, "rs", what, evidence)
        else:
            fix = "too few RS frames to tell which line the RS follows (see rs_follows_fsin)"
    elif (
        gs_on_rs_line
        and not rs_on_gs_line
        and (evidence := host_explains_shortfall(probe, "gs", gs_latency_us))
    ):
        what = (
            f"{gs_frames} GS frames for {gs_edges} GS edges, all of them on the GS line's "
            "edges (no swapped wires seen)"
        )
        fix, host, measured["host"] = _shortfall(probe, "gs", what, evidence)
    elif rs_on_gs_line or gs_on_rs_line:
        fix = (
            "the trigger lines are swapped: the RS follows the GS line"
            if rs_on_gs_line
            else "the GS follows the RS line"
        ) + ": swap the two trigger wires at the MCU (RS line to the RS FSIN, GS line to the GS)"
    return Check("lines_not_swapped", not fix, measured, fix, host=host)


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


def led_in_view(inputs: DoctorInputs, progress: Progress) -> Check:
    """The LED, pulsed inside the GS exposure, lights an RS band and the GS frame (each of
    its two probes a step of ``progress``)."""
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
    progress.step(LED_STEPS[0])
    dark = run_probe(inputs, _schedule(ports, period_us, (gs_offset_us,)), PROBE_LED_S)
    progress.step(LED_STEPS[1])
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
    """No sequence gaps, every trigger delivered, and the USB throughput at this rate.

    Gaps are the host's when it shows it fell behind (its queue's drops, a busy CPU, late
    frames); without such signs they are the USB link's.
    """
    duration_s = max((probe.stop_us - probe.start_us) / 1e6, 1e-3)
    measured: dict[str, Any] = {}
    problems = []
    explained: list[list[str]] = []  # per problem, the host's evidence (empty: none)
    for camera, channel in CAMERAS:
        frames = [f for _, f in probe.frames[camera]]
        gaps = sequence_gaps(probe.frames[camera])
        edges = len(probe.edges[channel])
        megabytes = sum(f.image.nbytes for f in frames) / 1e6
        measured[camera] = {
            "frames": len(frames),
            "edges": edges,
            "sequence_gaps": gaps,
            "host_queue_drops": probe.host.host_behind_drops.get(camera, 0),
            "fps": round(len(frames) / duration_s, 1),
            "usb_mb_per_s": round(megabytes / duration_s, 1),
        }
        if gaps:
            problems.append(f"{camera.upper()} lost {gaps} frames (sequence gaps)")
            explained.append(host_evidence(probe, camera, with_gaps=False))
    host = bool(problems) and all(explained)
    fix = ""
    if host:
        evidence = list(dict.fromkeys(e for found in explained for e in found))
        fix = _host_fix("; ".join(problems), evidence)
    elif problems:
        fix = (
            "; ".join(problems)
            + ": use a USB3 port and cable (no hub), or lower the fps or the resolution"
        )
    return Check("drops_and_throughput", not fix, measured, fix, host=host)


def host_kept_up(probes: Mapping[str, Probe], checks: list[Check]) -> Check:
    """The host's figures over the probes; fails when it lost frames or another check is its.

    A busy CPU or late frames alone do not fail it: they are shown for a lab member to see.
    """
    measured: dict[str, Any] = {
        "cores": host_load.cores(),
        "late_after_ms": LATE_DELIVERY_US / 1000,
    }
    for label, probe in probes.items():
        host = probe.host
        measured[f"probe_{label}"] = {
            "seconds": host.wall_s,
            "cpu_busy_percent": _percent(host.cpu_busy_fraction),
            "load_per_core": host.load_per_core,
            "daemon_cpu_cores": host.daemon_cpu_cores,
            **{
                camera: {
                    "frames_received": host.received.get(camera, 0),
                    "late_frames": host.late.get(camera, 0),
                    "max_delivery_lag_ms": _ms(host.max_delivery_lag_us.get(camera)),
                    "sequence_gaps": sequence_gaps(probe.frames[camera]),
                    "host_queue_drops": host.host_behind_drops.get(camera, 0),
                }
                for camera, _ in CAMERAS
            },
        }
    hosts = [c.name for c in checks if c.host]
    dropped = sum(n for p in probes.values() for n in p.host.host_behind_drops.values())
    fix = ""
    if hosts or dropped:
        because = f"{', '.join(hosts)} failed because of it" if hosts else "it lost frames"
        seen = "; ".join(f"probe {label}: {_host_summary(p)}" for label, p in probes.items())
        fix = f"the host could not keep up during the probes ({because}); {seen}: {HOST_FIX}"
    return Check("host_kept_up", not fix, measured, fix, host=bool(fix))


def _host_summary(probe: Probe) -> str:
    """One probe's host figures in words: CPU, and per camera late, lost and missing frames."""
    host = probe.host
    parts = [
        f"CPU {_percent(host.cpu_busy_fraction):g} % busy"
        if host.cpu_busy_fraction is not None
        else f"load average {host.load_per_core} per core"
    ]
    for camera, _ in CAMERAS:
        name = camera.upper()
        if late := host.late.get(camera, 0):
            parts.append(
                f"{late} of {host.received.get(camera, 0)} {name} frames over "
                f"{LATE_DELIVERY_US / 1000:g} ms late"
            )
        if drops := host.host_behind_drops.get(camera, 0):
            parts.append(f"{drops} {name} frames lost in the host's queue")
        if gaps := sequence_gaps(probe.frames[camera]):
            parts.append(f"{gaps} {name} sequence gaps")
    return ", ".join(parts)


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


def _ms(value_us: float | None) -> float | None:
    return None if value_us is None else round(value_us / 1000, 1)
