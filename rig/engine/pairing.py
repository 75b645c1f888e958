"""Pairing: every RS trigger of a schedule run becomes recorded pairs or counted drops.

The schedule is strictly periodic, so the edges of every RS frame are known in advance
(:func:`firmware_protocol.schedule.frame_edges`); the MCU's TRIGGER_EDGE events, when
they arrive, replace the predicted times with the achieved ones. A camera frame is
matched to the trigger whose exposure start (edge + calibrated latency) is nearest its
timestamp, converted to MCU time through the clock model, and only if it is within
``tolerance_us``. A trigger is finalised when its deadline passes: one result per GS slot
of the frame, a pair if both frames are there and good, otherwise a drop with a reason.
Nothing is paired with the wrong trigger: a frame outside the tolerance of every trigger
is counted as unmatched, never attached to the nearest one. Its offset from the nearest
trigger is kept, though: when a camera's frames keep missing the window by the same amount,
:meth:`Pairer.late_offset` measures it (the calibrated latency is off by that much).
"""

from __future__ import annotations

import statistics
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

from firmware_protocol.messages import Channel, SetSchedule
from firmware_protocol.schedule import frame_edges
from rig.backends.base import Frame


@dataclass(frozen=True)
class Pair:
    """A matched RS/GS pair for one GS slot of one RS trigger."""

    frame_index: int
    slot: int
    rs_frame: Frame
    gs_frame: Frame
    rs_trigger_time_us: float
    gs_trigger_time_us: float
    rs_time_achieved: bool  # True: from the MCU's edge event; False: predicted
    gs_time_achieved: bool


@dataclass(frozen=True)
class Drop:
    """A GS slot of an RS trigger that produced no pair, and why."""

    frame_index: int
    slot: int
    reason: str


# Drop reasons (identifiers: they are stored in the session manifest).
NO_RS_FRAME = "no_rs_frame"
NO_GS_FRAME = "no_gs_frame"
BAD_RS_FRAME = "bad_rs_frame"
BAD_GS_FRAME = "bad_gs_frame"
CLOCK_NOT_CONVERGED = "clock_not_converged"
LATE = "late"  # no frame by the deadline, and the camera had delivered nothing newer yet
HOST_BEHIND = "host_behind"  # the camera exposed the frame; a full queue to the host lost it
SEEN_SEQUENCES = 1024  # per camera: the newest frame sequences, to spot duplicates
PAIRING_TOLERANCE_US = 1_000.0  # a frame's edge within this of its trigger's edge
UNPLACED_FRAMES = 64  # frames kept while the clock model cannot place them (the newest)

OFFSET_FRAMES = 15  # consecutive unmatched frames of one camera before their offset is told
OFFSET_SPREAD_US = 500.0  # ... and how closely their offsets must agree with their median
OFFSET_AGREEING = 0.8  # ... the fraction of them that must


@dataclass(frozen=True)
class LateOffset:
    """A camera whose frames keep missing the pairing window by about the same time."""

    camera: str
    offset_us: float  # median: frame's exposure start minus the predicted one
    spread_us: float
    frames: int
    tolerance_us: float

    def describe(self) -> str:
        """What it is and what to do."""
        direction = "after" if self.offset_us > 0 else "before"
        name = self.camera.upper()
        return (
            f"every {name} frame arrived about {abs(self.offset_us) / 1000:.1f} ms {direction} "
            f"its predicted exposure time (last {self.frames} frames, spread "
            f"{self.spread_us:.0f} us; pairing window +-{self.tolerance_us / 1000:.1f} ms), so "
            f"none is paired: the calibration's {name} latency is off by "
            f"{self.offset_us / 1000:+.1f} ms; run rig calibrate timing"
        )


@dataclass
class _Trigger:
    frame_index: int
    rs_time_us: float
    gs_times_us: dict[int, float]
    rs_achieved: bool = False
    gs_achieved: dict[int, bool] = field(default_factory=dict)
    rs_frame: Frame | None = None
    gs_frames: dict[int, Frame] = field(default_factory=dict)


class _RecentSet:
    """The newest ``capacity`` values added (memory stays flat over a long run)."""

    def __init__(self, capacity: int) -> None:
        self._order: deque[int] = deque()
        self._values: set[int] = set()
        self._capacity = capacity

    def add(self, value: int) -> bool:
        """Add ``value``; False if it is among the newest values already."""
        if value in self._values:
            return False
        self._values.add(value)
        self._order.append(value)
        if len(self._order) > self._capacity:
            self._values.discard(self._order.popleft())
        return True


@dataclass
class PairingStats:
    """Counts a status display shows."""

    rs_frames: int = 0
    gs_frames: int = 0
    unmatched_frames: int = 0  # outside the tolerance of every trigger, or arrived too late
    duplicate_frames: int = 0
    edge_events: int = 0


class Pairer:
    """Pairs the frames of one schedule run (from one START to its STOP)."""

    def __init__(
        self,
        schedule: SetSchedule,
        start_time_ticks: int,
        tick_hz: int,
        rs_latency_us: float,
        gs_latency_us: float,
        host_ns_to_device_us: Callable[[int], float | None],
        *,
        tolerance_us: float = PAIRING_TOLERANCE_US,
        deadline_us: float = 500_000.0,
    ) -> None:
        self.schedule = schedule
        self.start_time_ticks = start_time_ticks
        self.tick_us = 1e6 / tick_hz
        self.rs_latency_us = rs_latency_us
        self.gs_latency_us = gs_latency_us
        self.to_device_us = host_ns_to_device_us
        self.tolerance_us = tolerance_us
        self.deadline_us = deadline_us
        self.stats = PairingStats()
        self.drop_reasons: Counter[str] = Counter()
        self._triggers: dict[int, _Trigger] = {}
        self._next_frame = 0
        self._finalised_below = 0
        self._seen = {"rs": _RecentSet(SEEN_SEQUENCES), "gs": _RecentSet(SEEN_SEQUENCES)}
        # Waiting for the clock model; bounded, the oldest go (their triggers are dropped
        # as clock_not_converged) so a long loss of convergence cannot fill the memory.
        self._unplaced: deque[tuple[str, Frame]] = deque(maxlen=UNPLACED_FRAMES)
        self._newest_edge_us = {"rs": float("-inf"), "gs": float("-inf")}  # placed frames
        self._period_us = schedule.rs_period_ticks * self.tick_us
        self._miss_offsets_us = {
            "rs": deque(maxlen=OFFSET_FRAMES),
            "gs": deque(maxlen=OFFSET_FRAMES),
        }
        self.last_poll_us = start_time_ticks * self.tick_us

    # -- feeding -------------------------------------------------------------------------

    def _trigger(self, frame_index: int) -> _Trigger | None:
        if frame_index < self._finalised_below:
            return None
        while self._next_frame <= frame_index:
            self._triggers[self._next_frame] = self._scheduled(self._next_frame)
            self._next_frame += 1
        return self._triggers.get(frame_index)

    def _scheduled(self, frame_index: int) -> _Trigger:
        """Trigger ``frame_index`` at its scheduled edge times."""
        edges = frame_edges(self.schedule, self.start_time_ticks, frame_index)
        rs = next(e for e in edges if e.channel == Channel.RS)
        gs = {e.slot: e.device_time_ticks * self.tick_us for e in edges if e.channel == Channel.GS}
        return _Trigger(frame_index, rs.device_time_ticks * self.tick_us, gs)

    def add_edge(self, channel: int, frame_index: int, slot: int, device_time_ticks: int) -> None:
        """Record an achieved edge time from the MCU (frame index relative to this run)."""
        trigger = self._trigger(frame_index)
        if trigger is None:
            return
        self.stats.edge_events += 1
        time_us = device_time_ticks * self.tick_us
        if channel == Channel.RS:
            trigger.rs_time_us, trigger.rs_achieved = time_us, True
        elif channel == Channel.GS and slot in trigger.gs_times_us:
            trigger.gs_times_us[slot] = time_us
            trigger.gs_achieved[slot] = True

    def add_frame(self, camera: str, frame: Frame) -> bool:
        """Attach an RS (``camera="rs"``) or GS frame to its trigger; False if not (yet) placed.

        A frame that cannot be placed in MCU time because the clock model has not
        converged is kept and placed at a later poll, once it has.
        """
        seen = self._seen[camera]
        if not seen.add(frame.sequence):
            self.stats.duplicate_frames += 1
            return False
        if camera == "rs":
            self.stats.rs_frames += 1
        else:
            self.stats.gs_frames += 1
        return self._place(camera, frame)

    def _place(self, camera: str, frame: Frame) -> bool:
        device_us = self.to_device_us(frame.host_time_ns)
        if device_us is None:
            self._unplaced.append((camera, frame))
            return False
        latency = self.rs_latency_us if camera == "rs" else self.gs_latency_us
        edge_us = device_us - latency
        start_us = self.start_time_ticks * self.tick_us
        nearest = round((edge_us - start_us) / self._period_us)
        best: tuple[float, _Trigger, int] | None = None
        nearest_offset_us: float | None = None
        for f in (nearest - 1, nearest, nearest + 1):
            if f < 0:
                continue
            # A finalised trigger no longer takes frames; its scheduled times still tell how
            # far off a frame that came too late for it is.
            pending = self._trigger(f)
            trigger = pending or self._scheduled(f)
            candidates = (
                [(trigger.rs_time_us, 0)]
                if camera == "rs"
                else [(t, s) for s, t in trigger.gs_times_us.items()]
            )
            for time_us, slot in candidates:
                error = abs(edge_us - time_us)
                if nearest_offset_us is None or error < abs(nearest_offset_us):
                    nearest_offset_us = edge_us - time_us
                if pending and error <= self.tolerance_us and (best is None or error < best[0]):
                    best = (error, pending, slot)
        if best is None:
            self.stats.unmatched_frames += 1
            # Off by more than the window: a latency the calibration does not know. A frame
            # within the window of a finalised trigger only came too late (a loaded host).
            if nearest_offset_us is not None and abs(nearest_offset_us) > self.tolerance_us:
                self._miss_offsets_us[camera].append(nearest_offset_us)
            return False
        self._miss_offsets_us[camera].clear()
        _, trigger, slot = best
        edge_time_us = trigger.rs_time_us if camera == "rs" else trigger.gs_times_us[slot]
        if not frame.lost:  # a lost frame's notice overtakes the frames still being delivered
            self._newest_edge_us[camera] = max(self._newest_edge_us[camera], edge_time_us)
        if camera == "rs":
            if trigger.rs_frame is not None:
                self.stats.unmatched_frames += 1
                return False
            trigger.rs_frame = frame
        else:
            if slot in trigger.gs_frames:
                self.stats.unmatched_frames += 1
                return False
            trigger.gs_frames[slot] = frame
        return True

    # -- results ---------------------------------------------------------------------------

    def _retry_unplaced(self) -> None:
        waiting = list(self._unplaced)
        self._unplaced.clear()
        for camera, frame in waiting:
            self._place(camera, frame)

    def poll(self, now_device_us: float, *, flush: bool = False) -> list[Pair | Drop]:
        """Finalise every trigger whose deadline has passed by ``now_device_us``.

        ``flush`` finalises all pending triggers (at the end of a run). A trigger missing
        frames while frames are still waiting for the clock model to converge is dropped
        as "clock not converged" rather than "no frame".
        """
        self._retry_unplaced()
        self._trigger(
            int((now_device_us - self.start_time_ticks * self.tick_us) // self._period_us)
        )
        results: list[Pair | Drop] = []
        for f in sorted(self._triggers):
            trigger = self._triggers[f]
            if not flush and now_device_us < trigger.rs_time_us + self.deadline_us:
                break
            results += self._finalise(trigger)
            del self._triggers[f]
            self._finalised_below = f + 1
        return results

    def finish(self, stop_device_us: float) -> list[Pair | Drop]:
        """End of the run: finalise every trigger the MCU produced before it stopped.

        Edges scheduled after ``stop_device_us`` never fired and are not accounted.
        """
        self._retry_unplaced()
        self._trigger(
            int((stop_device_us - self.start_time_ticks * self.tick_us) // self._period_us)
        )
        results: list[Pair | Drop] = []
        for f in sorted(self._triggers):
            trigger = self._triggers.pop(f)
            if trigger.rs_time_us > stop_device_us:
                continue
            for slot in [s for s, t in trigger.gs_times_us.items() if t > stop_device_us]:
                del trigger.gs_times_us[slot]
            results += self._finalise(trigger)
            self._finalised_below = f + 1
        return results

    def late_offset(self) -> LateOffset | None:
        """A camera whose last ``OFFSET_FRAMES`` frames all missed the window by about the same.

        "About the same": ``OFFSET_AGREEING`` of them within ``OFFSET_SPREAD_US`` of their
        median (the clock model adds some noise to every frame time). None while each
        camera's recent frames pair, or miss by scattered amounts (not a latency error: see
        :mod:`rig.engine.fsin_lock`).
        """
        for camera, offsets in self._miss_offsets_us.items():
            if len(offsets) < OFFSET_FRAMES:
                continue
            median = statistics.median(offsets)
            agreeing = sum(abs(o - median) <= OFFSET_SPREAD_US for o in offsets)
            if agreeing >= OFFSET_AGREEING * len(offsets):
                deciles = statistics.quantiles(offsets, n=10)
                return LateOffset(
                    camera, median, deciles[-1] - deciles[0], len(offsets), self.tolerance_us
                )
        return None

    @property
    def triggers_finalised(self) -> int:
        """RS triggers accounted for so far (frame indices below this are final)."""
        return self._finalised_below

    @property
    def pending_results(self) -> int:
        """Results (one per GS slot) the triggers fired but not yet finalised will give."""
        return sum(len(trigger.gs_times_us) for trigger in self._triggers.values())

    @property
    def period_us(self) -> float:
        """RS trigger period."""
        return self._period_us

    def _finalise(self, trigger: _Trigger) -> list[Pair | Drop]:
        out: list[Pair | Drop] = []
        for slot in sorted(trigger.gs_times_us):
            reason = self._problem(trigger, slot)
            if reason in (NO_RS_FRAME, NO_GS_FRAME):
                reason = self._why_missing(trigger, slot, reason)
            if reason:
                self.drop_reasons[reason] += 1
                out.append(Drop(trigger.frame_index, slot, reason))
                continue
            out.append(
                Pair(
                    trigger.frame_index,
                    slot,
                    trigger.rs_frame,
                    trigger.gs_frames[slot],
                    trigger.rs_time_us,
                    trigger.gs_times_us[slot],
                    trigger.rs_achieved,
                    trigger.gs_achieved.get(slot, False),
                )
            )
        return out

    def _why_missing(self, trigger: _Trigger, slot: int, reason: str) -> str:
        """Tell a lost frame (the camera delivered newer ones) from a late one (it did not)."""
        if self._unplaced:
            return CLOCK_NOT_CONVERGED
        camera, edge_us = (
            ("rs", trigger.rs_time_us)
            if reason == NO_RS_FRAME
            else ("gs", trigger.gs_times_us[slot])
        )
        return reason if self._newest_edge_us[camera] > edge_us else LATE

    @staticmethod
    def _problem(trigger: _Trigger, slot: int) -> str | None:
        if trigger.rs_frame is None:
            return NO_RS_FRAME
        if slot not in trigger.gs_frames:
            return NO_GS_FRAME
        for frame in (trigger.rs_frame, trigger.gs_frames[slot]):
            if frame.lost:
                return frame.lost
        if trigger.rs_frame.bad:
            return BAD_RS_FRAME
        if trigger.gs_frames[slot].bad:
            return BAD_GS_FRAME
        return None
