"""The simulated PIO trigger outputs: every edge of a running schedule, analytically.

The PIO programs are deterministic (docs/firmware.md, "PIO design"): started at a
cycle, they put every RS, GS and LED rising edge exactly where the schedule says. This
model computes those edges with the firmware's own schedule rules (``frame_edges``) and
hands them out in time order, as the trigger *lines* carry them, tagged with the frame
index and edge counter the firmware reports for the same edge.

A STOP with KEEP_RS_TRAIN leaves the RS line pulsing on the run's grid (:class:`RsTrain`):
the cameras see those edges, the firmware reports none of them; the next run starts on
an edge of that grid (the firmware put it there) and takes the line over from its start.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from dataclasses import dataclass

from firmware_protocol.messages import Channel

RS, GS, LED = int(Channel.RS), int(Channel.GS), int(Channel.LED)
_PULSE_FIELD = {RS: "rs_pulse_ticks", GS: "gs_pulse_ticks", LED: "led_pulse_ticks"}


@dataclass(frozen=True)
class EdgeOnLine:
    """A rising edge on a trigger line, as the simulated cameras see it."""

    channel: Channel
    slot: int
    frame_index: int
    edge_counter: int
    device_time_ticks: int
    device_time_us: float
    pulse_us: float
    boot_id: int


@dataclass
class RsTrain:
    """The RS line pulsing between runs: its next edge, period and pulse width."""

    next_ticks: int
    period_ticks: int
    pulse_ticks: int
    frame_index: int  # carried on from the run (no firmware report uses it)
    edge_counter: int
    end_ticks: int | None = None  # a run takes the line over here


class TriggerOutputs:
    """The PIO0 output state machines of one boot: started, stopped, edges in order."""

    def __init__(self, frame_edges: Callable, tick_hz: int, boot_id: int) -> None:
        self._frame_edges = frame_edges
        self._tick_us = 1e6 / tick_hz
        self._boot_id = boot_id
        self._schedule: dict | None = None
        self._edges: list[tuple[int, int, int, int]] = []  # (ticks, channel, slot, frame)
        self.train: RsTrain | None = None

    def start(self, schedule: dict, start_ticks: int, counters: list[int]) -> None:
        """Run ``schedule`` with its first RS edge at ``start_ticks``; counters continue.

        A kept RS train goes on up to that edge, which the run's first RS edge replaces.
        """
        if self.train is not None:
            self.train.end_ticks = start_ticks
        self._schedule, self._start_ticks = schedule, start_ticks
        self._counters = list(counters)
        self._frame_base = counters[RS]
        self._next_frame = 0
        self._edges = []
        self._queue_frame()

    def stop(self, keep_rs_train: bool = False, stop_ticks: int = 0) -> None:
        """Stop the outputs at ``stop_ticks``: lines low, or all but a kept RS train."""
        s = self._schedule
        if keep_rs_train and self.train is not None and stop_ticks < self._start_ticks:
            self.train.end_ticks = None  # the run never took the line over
        elif keep_rs_train and s is not None:
            period = s["rs_period_ticks"]
            after = stop_ticks + 1 - self._start_ticks
            next_ticks = self._start_ticks + -(-after // period) * period
            frames = (next_ticks - self._start_ticks) // period
            self.train = RsTrain(
                next_ticks,
                period,
                s["rs_pulse_ticks"],
                self._frame_base + frames,
                self._counters[RS] + (frames - self._next_frame + 1),
            )
        elif not keep_rs_train:
            self.train = None
        self._schedule = None
        self._edges = []

    def next_edge_ticks(self) -> int | None:
        """Device time of the next edge, or None when every line is idle."""
        times = [self._edges[0][0]] if self._edges else []
        if (train := self._live_train()) is not None:
            times.append(train.next_ticks)
        return min(times) if times else None

    def edges_until(self, now_ticks: int) -> list[EdgeOnLine]:
        """Every edge at or before ``now_ticks`` not handed out yet, in time order."""
        out = self._train_edges_until(now_ticks)
        while self._edges and self._edges[0][0] <= now_ticks:
            ticks, channel, slot, frame = heapq.heappop(self._edges)
            if channel == RS:
                self._queue_frame()  # the next frame's edges all follow this RS edge
            counter = self._counters[channel]
            self._counters[channel] = counter + 1
            assert self._schedule is not None
            out.append(
                EdgeOnLine(
                    Channel(channel),
                    slot,
                    self._frame_base + frame,
                    counter,
                    ticks,
                    ticks * self._tick_us,
                    self._schedule[_PULSE_FIELD[channel]] * self._tick_us,
                    self._boot_id,
                )
            )
        return out

    def _live_train(self) -> RsTrain | None:
        """The kept train while it still owns the line (None once a run took it over)."""
        train = self.train
        if train is None or (train.end_ticks is not None and train.next_ticks >= train.end_ticks):
            return None
        return train

    def _train_edges_until(self, now_ticks: int) -> list[EdgeOnLine]:
        out = []
        while (train := self._live_train()) is not None and train.next_ticks <= now_ticks:
            ticks = train.next_ticks
            out.append(
                EdgeOnLine(
                    Channel.RS,
                    0,
                    train.frame_index,
                    train.edge_counter,
                    ticks,
                    ticks * self._tick_us,
                    train.pulse_ticks * self._tick_us,
                    self._boot_id,
                )
            )
            train.next_ticks += train.period_ticks
            train.frame_index += 1
            train.edge_counter += 1
        return out

    def _queue_frame(self) -> None:
        frame = self._next_frame
        for ticks, channel, slot in self._frame_edges(self._schedule, self._start_ticks, frame):
            heapq.heappush(self._edges, (ticks, channel, slot, frame))
        self._next_frame += 1
