"""One capture session inside the daemon: plan, trigger, pair, register, record, end.

The plan is solved and checked before anything is armed, so an infeasible request is
refused with the solver's message and nothing changes. The session runs schedule segments
through the schedule-run loop (:mod:`rig.engine.schedule_run`) as its client: every RS
trigger ends as pairs or counted drops (see :mod:`rig.engine.pairing`), and each
registered pair is also published on the frame bus (for the preview). The pairs wait for
the writer thread (registration and the recorder) in a bounded queue
(:mod:`rig.engine.writer_queue`): when the disk falls behind, the oldest waiting pair
becomes a ``writer_behind`` drop instead of frames piling up in memory. ``pairs`` N records
exactly N: the schedule stops once the pairs accepted plus the triggers in flight will make
N, and a pair beyond N is not needed (``pairs_reached``, counted apart from the drops).
Faults pause the session: an MCU reset (re-handshake, reload the schedule, go on) or a lost
camera (stop triggering until it is back, or end after ``device_timeout_s``). A full disk ends it at
once with every committed pair kept.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from calibration.timing_model import anchor_from_trigger_times
from capture_sessions.format import NOT_NEEDED_REASON
from capture_sessions.recorder import PairTiming, RecorderError, SessionRecorder
from capture_sessions.space import ImageSizes, bytes_per_pair, planned_pairs, require_room
from capture_sessions.timing import TimingPlan, plan_timing
from rig.backends.base import Frame
from rig.backends.imu import ImuInfo
from rig.engine import host_load
from rig.engine.bus import PairEvent
from rig.engine.imu_recording import ImuRecording
from rig.engine.pairing import Drop, Pair, Pairer
from rig.engine.schedule_run import RunPorts, SegmentOutcome, run_schedule
from rig.engine.writer_queue import WriterQueue
from strictdata import to_dict

CLOCK_WAIT_S = 5.0
FIRST_FRAMES_TIMEOUT_S = 3.0
FIRST_FRAMES_TIMEOUT_BUSY_S = 30.0  # while the host is saturated (its frames may be late)
RS_WIRING_FIX = (
    "check the RS trigger wiring (FSIN, 1.8 V logic), the sensor mode, and that the camera is "
    "in external-sync mode"
)
WRITER_QUEUE_PAIRS = 16  # pairs waiting for registration and the recorder, at most
WRITER_DRAIN_WAIT_S = 5.0  # a stopping segment's last pairs wait this long for room, in all

# Drop reasons of the session (identifiers: they are stored in the session manifest).
WRITER_BEHIND = "writer_behind"  # the writer queue was full: the oldest waiting pair
PAIRS_REACHED = NOT_NEEDED_REASON  # a pair beyond the requested number: not a drop


class SessionMode(Enum):
    """How a session's anchors are spread over the RS frames (see the timing solver)."""

    AUTO = "auto"
    PER_FRAME = "per_frame"
    ROUND_ROBIN = "round_robin"


@dataclass(frozen=True)
class SessionRequest:
    """What `rig session start` asks for (``mode`` None: the config's capture.mode)."""

    scene: str
    anchors: tuple[float, ...]
    tags: dict = field(default_factory=dict)
    duration_s: float | None = None
    pairs: int | None = None
    raw: bool = False
    mode: SessionMode | None = None


@dataclass(frozen=True)
class SessionSummary:
    """What `rig status` and the session commands report about a session."""

    session_id: str
    session_dir: str
    scene: str
    pairs: int
    drops: int
    triggers: int
    elapsed_s: float
    mode: str
    running: bool
    end_reason: str
    writer_queue_depth: int  # pairs waiting for the writer (registration and the recorder)
    writer_queue_capacity: int
    writer_behind_drops: int
    estimated_bytes: int | None = None  # the plan's size at most (None: until stopped)


class SessionRun:
    """A session being recorded; :meth:`start` returns once recording has begun.

    ``on_ended`` is called once the session has closed its files. ``create_recorder``
    (``SessionRecorder.create``'s signature) and ``writer_queue_pairs`` are for tests and
    benchmarks.
    """

    def __init__(
        self,
        ports: RunPorts,
        request: SessionRequest,
        on_ended: Callable[[SessionRun], None] = lambda _: None,
        *,
        create_recorder: Callable[..., SessionRecorder] = SessionRecorder.create,
        writer_queue_pairs: int = WRITER_QUEUE_PAIRS,
        imu: ImuInfo | None = None,
    ) -> None:
        self.ports = ports
        self._imu_info = imu  # the board's IMU, recorded with the session (None: no IMU)
        self.imu: ImuRecording | None = None
        self.request = request
        self._on_ended = on_ended
        context = ports.context
        config = context.config
        calibration = context.calibration
        caps = ports.sync.info.capabilities
        self.geometry = context.session_geometry()
        mode = request.mode.value if request.mode is not None else config.capture.mode
        self.timing = context.session_timing(request.anchors, mode)
        # Refusals (infeasible plan, bad names) happen here, before anything is armed.
        self.plan: TimingPlan = plan_timing(
            self.timing,
            calibration.timing,
            self.geometry.geometry,
            caps,
            calibration.calibration_id,
        )
        self.maps = self.geometry.maps
        self.estimated_bytes = self._check_space(context)
        from rig import __version__

        self.recorder = create_recorder(
            config.data_root,
            scene=request.scene,
            tags=request.tags,
            calibration_id=calibration.calibration_id,
            software_version=__version__,
            rig_config=to_dict(config),
            calibration=calibration.as_dict(),
            plan={
                "request": {**to_dict(request), "mode": request.mode.value if request.mode else ""},
                "timing": to_dict(self.timing),
                "schedule": self.plan.schedule.fields_dict(),
                "mode": self.plan.mode,
                "anchors": [to_dict(a) for a in self.plan.anchors],
            },
            raw=request.raw,
            compress_pairs=config.capture.compress_pairs,
        )
        self.session_id = self.recorder.session_id
        self.session_dir = self.recorder.session_dir
        self.pairs_recorded = 0
        self.pairs_accepted = 0  # pairs queued for the writer and not dropped since
        self.writer_behind_drops = 0
        self._registered_rs: tuple[Frame, np.ndarray] | None = None  # the writer thread's
        # Set when the segment's schedule stops: until then its last pairs may wait for room.
        self._drain_until: float | None = None
        self._writer_behind = False  # dropping; logged once until the queue is half empty
        self.drops = 0
        self.not_needed = 0  # slots after the --pairs target (not drops)
        self.triggers = 0
        self.started_s = time.monotonic()
        self.end_reason = ""
        self.ended = threading.Event()
        self._stop_requested = threading.Event()
        self._trigger_base = 0
        self._segment_results = 0
        self._segment_pairs = 0  # pairs this segment accepted (see _pairs_in_flight_suffice)
        self._pairer: Pairer | None = None
        self._segment_started_s = 0.0
        self._segment_cpu = host_load.CpuMeter()  # the host since the segment started
        self._writer: WriterQueue[tuple[int, Pair]] = WriterQueue(
            writer_queue_pairs, self._record_pair, "session-writer"
        )
        self._thread = threading.Thread(target=self._run, name="session", daemon=True)

    def _check_space(self, context) -> int | None:
        """The session's size at most; refused here, before anything is armed, if the
        data root's disk cannot hold it (None: it runs until stopped)."""
        crop, rs, gs = self.geometry.crop, context.rs_sensor, context.gs_sensor
        raw = self.request.raw
        sizes = ImageSizes(
            crop.output_width_px,
            crop.output_height_px,
            3 if rs.color else 1,
            3 if gs.color else 1,
            raw_rs_px=rs.width * rs.height * (3 if rs.color else 1) if raw else 0,
            raw_gs_px=gs.width * gs.height * (3 if gs.color else 1) if raw else 0,
        )
        per_trigger = len(self.plan.anchors) if self.plan.mode == "per_frame" else 1
        pairs = planned_pairs(
            self.request.pairs, self.request.duration_s, context.config.capture.fps, per_trigger
        )
        return require_room(context.config.data_root, pairs, bytes_per_pair(sizes, per_trigger))

    # -- control ---------------------------------------------------------------------------

    def start(self) -> None:
        """Begin: trigger, then record in the background."""
        self._thread.start()

    def stop(self, reason: str = "stopped by user") -> None:
        """Ask the session to end; returns at once."""
        self.end_reason = self.end_reason or reason
        self._stop_requested.set()

    def summary(self) -> SessionSummary:
        """Status of the session for `rig status`."""
        return SessionSummary(
            session_id=self.session_id,
            session_dir=str(self.session_dir),
            scene=self.request.scene,
            pairs=self.pairs_recorded,
            drops=self.drops,
            triggers=self.triggers,
            elapsed_s=round(time.monotonic() - self.started_s, 2),
            mode=self.plan.mode,
            running=not self.ended.is_set(),
            end_reason=self.end_reason,
            writer_queue_depth=self._writer.depth,
            writer_queue_capacity=self._writer.capacity,
            writer_behind_drops=self.writer_behind_drops,
            estimated_bytes=self.estimated_bytes,
        )

    # -- the session thread ----------------------------------------------------------------

    def _run(self) -> None:
        normal = False
        try:
            if self._imu_info is not None:
                timing = self.ports.context.calibration.timing
                self.imu = ImuRecording(
                    self.recorder, self.ports.bus, self._imu_info,
                    timing.rs_latency_us, timing.rs_latency_uncertainty_us,
                )  # fmt: skip
            normal = self._record()
        except RecorderError as error:
            self.end_reason = str(error)
        except Exception as error:  # a bug must still close the session cleanly
            self.end_reason = f"internal error: {error}"
            traceback.print_exc()
        finally:
            self._finish(normal)

    def _record(self) -> bool:
        """Run schedule segments until the session ends; True if it ended normally.

        A segment that stopped for the pair target but fell short (triggers in flight
        became drops) is followed by another one.
        """
        while True:
            outcome = self._segment()
            if outcome is SegmentOutcome.DONE:
                if self._stop_requested.is_set():
                    return True
                if reason := self._done_reason():
                    self.end_reason = self.end_reason or reason
                    return True
                continue
            if outcome is SegmentOutcome.FAILED:
                return False
            # PAUSED: a device fault; wait for it to clear, then run another segment.
            if not self._wait_devices():
                return False

    def _segment(self) -> SegmentOutcome:
        sync = self.ports.sync
        estimate = sync.wait_converged(CLOCK_WAIT_S)
        if not estimate.converged:
            self.end_reason = f"clock not converged: {estimate.reason}"
            return SegmentOutcome.FAILED
        self.ports.faults.clear()
        result = run_schedule(
            self.ports, self.plan.schedule, self, deadline_us=self.ports.context.pair_deadline_us
        )
        if result.stop_error:
            self.recorder.log_event("stop_failed", {"error": result.stop_error})
        pairer = result.pairer
        self.recorder.log_event(
            "segment_end",
            {
                "outcome": result.outcome.value,
                "rs_triggers": pairer.triggers_finalised,
                "slot_results": self._segment_results,
                "frames": {
                    "rs": pairer.stats.rs_frames,
                    "gs": pairer.stats.gs_frames,
                    "unmatched": pairer.stats.unmatched_frames,
                    "duplicates": pairer.stats.duplicate_frames,
                },
                "edge_events": pairer.stats.edge_events,
                "writer_queue_peak": self._writer.peak_depth,
                "writer_behind_drops": self.writer_behind_drops,
            },
        )
        self._trigger_base += pairer.triggers_finalised
        self._pairer = None
        return result.outcome

    # -- the schedule client (called by the loop) ---------------------------------------------

    def started(self, start_ticks: int, pairer: Pairer) -> None:
        """A segment's schedule runs: log it and count its results from here."""
        self.recorder.log_event(
            "schedule_started",
            {
                "start_time_ticks": str(start_ticks),
                "boot_id": f"{self.ports.sync.info.boot_id:08x}",
            },
        )
        self._pairer = pairer
        self._drain_until = None
        self._segment_results = 0
        self._segment_pairs = 0
        self._segment_started_s = time.monotonic()
        self._segment_cpu.restart()

    def on_frame(self, camera: str, frame: Frame) -> None:
        """Frames are recorded as pairs only."""

    def on_pause(self, fault: str) -> None:
        """A device fault pauses the segment."""
        self._drain_until = time.monotonic() + WRITER_DRAIN_WAIT_S
        self.recorder.log_event("pause", {"reason": fault})

    def check(self, pairer: Pairer) -> SegmentOutcome | None:
        """End on a recorder failure, the target, a stop, or an RS camera that sends nothing."""
        outcome = self._check(pairer)
        if outcome is not None:
            self._drain_until = time.monotonic() + WRITER_DRAIN_WAIT_S
        return outcome

    def _check(self, pairer: Pairer) -> SegmentOutcome | None:
        if self.recorder.failure is not None:
            self.end_reason = str(self.recorder.failure)
            return SegmentOutcome.FAILED
        if self._writer.error is not None:
            self.end_reason = f"writing pairs failed: {self._writer.error}"
            return SegmentOutcome.FAILED
        if (
            self._stop_requested.is_set()
            or self._done_reason()
            or self._pairs_in_flight_suffice(pairer)
        ):
            return SegmentOutcome.DONE
        waited_s = time.monotonic() - self._segment_started_s
        if pairer.stats.rs_frames == 0 and waited_s > FIRST_FRAMES_TIMEOUT_S:
            reason = no_rs_frames_reason(
                waited_s, self._segment_cpu.busy_fraction(), host_load.load_per_core()
            )
            if reason:
                self.end_reason = reason
                return SegmentOutcome.FAILED
        return None

    def on_results(self, results: list[Pair | Drop]) -> None:
        """Queue the pairs for the writer (beyond the target: not needed), note the drops."""
        self._segment_results += len(results)
        target = self.request.pairs
        for result in results:
            trigger_index = self._trigger_base + result.frame_index
            if self.imu is not None and isinstance(result, Pair):
                self.imu.on_pair(result)
            if isinstance(result, Drop):
                self._note_drop(trigger_index, result.slot, result.reason)
            elif target is not None and self.pairs_accepted >= target:
                self.not_needed += 1
                self.recorder.note_drop(trigger_index, result.slot, PAIRS_REACHED)
            else:
                self._queue_pair(trigger_index, result)
        pairer = self._pairer
        self.triggers = self._trigger_base + (pairer.triggers_finalised if pairer else 0)

    def _note_drop(self, trigger_index: int, slot: int, reason: str) -> None:
        self.drops += 1
        self.recorder.note_drop(trigger_index, slot, reason)

    def _queue_pair(self, trigger_index: int, pair: Pair) -> None:
        """Hand a pair to the writer; a full queue drops its oldest pair as writer_behind."""
        self.pairs_accepted += 1
        self._segment_pairs += 1
        # Once the schedule is stopping no frames come that waiting could cost: the pairs of
        # the last triggers (a pairing deadline's worth, at once) wait for room instead.
        wait_s = 0.0 if self._drain_until is None else self._drain_until - time.monotonic()
        dropped = self._writer.put((trigger_index, pair), wait_s)
        if dropped is None:
            if self._writer.depth <= self._writer.capacity // 2:
                self._writer_behind = False
            return
        self.pairs_accepted -= 1
        self.writer_behind_drops += 1
        dropped_index, dropped_pair = dropped
        self._note_drop(dropped_index, dropped_pair.slot, WRITER_BEHIND)
        if not self._writer_behind:  # once per spell of drops
            self._writer_behind = True
            self.recorder.log_event(
                WRITER_BEHIND,
                {
                    "rs_trigger_index": dropped_index,
                    "writer_queue_capacity": self._writer.capacity,
                    "writer_behind_drops": self.writer_behind_drops,
                },
            )

    def _record_pair(self, item: tuple[int, Pair]) -> None:
        """Writer thread: register one pair, submit it to the recorder, publish it."""
        trigger_index, pair = item
        anchor = next(a for a in self.plan.anchors if a.slot == pair.slot)
        cal = self.ports.context.calibration.timing
        e_rs, e_gs = pair.rs_frame.exposure_us, pair.gs_frame.exposure_us
        k, row_out = anchor_from_trigger_times(
            pair.rs_trigger_time_us,
            pair.gs_trigger_time_us,
            cal,
            e_rs,
            e_gs,
            self.geometry.geometry,
        )
        rs_out, gs_out = self._rs_output(pair.rs_frame), self.maps.gs_output(pair.gs_frame.image)
        wall_offset_ns = time.time_ns() - time.monotonic_ns()
        timing = PairTiming(
            anchor_fraction=anchor.anchor_fraction,
            anchor_row_output=row_out,
            anchor_row_sensor=k,
            gs_delay_us_commanded=anchor.gs_delay_us_commanded,
            gs_delay_us_achieved=pair.gs_trigger_time_us - pair.rs_trigger_time_us,
            rs_trigger_time_us=pair.rs_trigger_time_us,
            gs_trigger_time_us=pair.gs_trigger_time_us,
            rs_exposure_us=e_rs,
            gs_exposure_us=e_gs,
            line_time_us=cal.line_time_us,
            rs_frame_seq=pair.rs_frame.sequence,
            gs_frame_seq=pair.gs_frame.sequence,
            host_time_ns=pair.rs_frame.host_time_ns + wall_offset_ns,
            rs_trigger_index=trigger_index,
            anchor_slot=pair.slot,
        )
        raw = (pair.rs_frame.image, pair.gs_frame.image) if self.request.raw else (None, None)
        future = self.recorder.submit(timing, rs_out, gs_out, *raw)
        self.ports.bus.publish_pair(PairEvent(pair, trigger_index, row_out, (rs_out, gs_out)))
        future.add_done_callback(self._on_committed)

    def _rs_output(self, rs_frame: Frame) -> np.ndarray:
        """The RS frame registered, once per RS frame: the pairs of its anchors share it
        (read-only), which saves two of three RS remaps at three anchors."""
        cached = self._registered_rs
        if cached is None or cached[0] is not rs_frame:
            image = self.maps.rs_output(rs_frame.image)
            image.flags.writeable = False
            self._registered_rs = cached = (rs_frame, image)
        return cached[1]

    def _on_committed(self, future) -> None:
        if future.exception() is None:
            self.pairs_recorded += 1

    def _done_reason(self) -> str:
        """Why the session is done: "pairs reached", "duration reached", or "" (not done)."""
        request = self.request
        if request.pairs is not None and self.pairs_accepted >= request.pairs:
            return "pairs reached"
        if request.duration_s is not None and (
            time.monotonic() - self.started_s >= request.duration_s
        ):
            return "duration reached"
        return ""

    def _pairs_in_flight_suffice(self, pairer: Pairer) -> bool:
        """The pairs accepted plus the results of the triggers in flight make the target.

        Only once this segment has made a pair: the first frames after a start are often
        bad (an RS sensor re-locking to FSIN), and trusting them looped forever on
        one-trigger segments whose only trigger was dropped.
        """
        target = self.request.pairs
        return (
            target is not None
            and self._segment_pairs > 0
            and self.pairs_accepted + pairer.pending_results >= target
        )

    def _wait_devices(self) -> bool:
        """After a pause: wait until the fault clears; False if it outlasts the timeout."""
        faults = self.ports.faults
        fault = faults.current
        limit = self.ports.context.config.capture.device_timeout_s
        deadline = time.monotonic() + limit
        while time.monotonic() < deadline and not self._stop_requested.is_set():
            if faults.recover():
                self.recorder.log_event("resume", {"after": fault})
                return True
            time.sleep(0.1)
        if self._stop_requested.is_set():
            return False
        self.end_reason = f"device lost: {fault} (not back after {limit:.0f} s)"
        return False

    def _finish(self, normal: bool) -> None:
        self._writer.close()  # every queued pair reaches the recorder
        if self._writer.error is not None and normal:
            normal = False
            self.end_reason = f"writing pairs failed: {self._writer.error}"
        if not self.end_reason:
            self.end_reason = "ended"
        if self.imu is not None:
            try:
                self.imu.close()
            except Exception as error:  # the pairs' files still close
                self.end_reason = f"{self.end_reason}; the IMU stream could not close: {error}"
        try:
            self.recorder.close(self.end_reason, normal)
        except Exception as error:  # report, but never leave the session marked running
            self.end_reason = f"{self.end_reason}; closing failed: {error}"
        self.ended.set()
        self._on_ended(self)


def no_rs_frames_reason(
    waited_s: float, cpu_busy_fraction: float | None, load_per_core: float | None
) -> str:
    """Why a segment whose RS camera sent nothing for ``waited_s`` ends ("" while it waits
    on): after ``FIRST_FRAMES_TIMEOUT_S`` the wiring, unless the host is saturated, which
    can hold every frame back; then after ``FIRST_FRAMES_TIMEOUT_BUSY_S``, naming the host."""
    if not host_load.saturated(cpu_busy_fraction, load_per_core):
        if waited_s <= FIRST_FRAMES_TIMEOUT_S:
            return ""
        return f"armed but no RS frames for {FIRST_FRAMES_TIMEOUT_S:.0f} s: {RS_WIRING_FIX}"
    if waited_s <= FIRST_FRAMES_TIMEOUT_BUSY_S:
        return ""
    if cpu_busy_fraction is not None:
        load = f"its CPU {100 * cpu_busy_fraction:.0f} % busy"
    else:
        load = f"load average {load_per_core:g} per core"
    return (
        f"armed but no RS frames for {waited_s:.0f} s while the host was saturated ({load}): "
        "close what loads it (or lower capture.fps) and start again; if this persists on an "
        f"idle host, {RS_WIRING_FIX}"
    )
