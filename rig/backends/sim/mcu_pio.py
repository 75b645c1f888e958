"""The simulated PIO trigger outputs: every edge of a running schedule, analytically.

The PIO programs are deterministic (docs/firmware.md, "PIO design"): started at a
cycle, they put every RS, GS and LED rising edge exactly where the schedule says. This
model computes those edges with the firmware's own schedule rules (``frame_edges``) and
hands them out in time order, as the trigger *lines* carry them, tagged with the frame
index and edge counter the firmware reports for the same edge.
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


class TriggerOutputs:
    """The PIO0 output state machines of one boot: started, stopped, edges in order."""

    def __init__(self, frame_edges: Callable, tick_hz: int, boot_id: int) -> None:
        self._frame_edges = frame_edges
        self._tick_us = 1e6 / tick_hz
        self._boot_id = boot_id
        self._schedule: dict | None = None
        self._edges: list[tuple[int, int, int, int]] = []  # (ticks, channel, slot, frame)

    def start(self, schedule: dict, start_ticks: int, counters: list[int]) -> None:
        """Run ``schedule`` with its first RS edge at ``start_ticks``; counters continue."""
        self._schedule, self._start_ticks = schedule, start_ticks
        self._counters = list(counters)
        self._frame_base = counters[RS]
        self._next_frame = 0
        self._edges = []
        self._queue_frame()

    def stop(self) -> None:
        """Stop the outputs (lines low, no further edges)."""
        self._schedule = None
        self._edges = []

    def next_edge_ticks(self) -> int | None:
        """Device time of the next edge, or None when stopped."""
        return self._edges[0][0] if self._edges else None

    def edges_until(self, now_ticks: int) -> list[EdgeOnLine]:
        """Every edge at or before ``now_ticks`` not handed out yet, in time order."""
        out = []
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

    def _queue_frame(self) -> None:
        frame = self._next_frame
        for ticks, channel, slot in self._frame_edges(self._schedule, self._start_ticks, frame):
            heapq.heappush(self._edges, (ticks, channel, slot, frame))
        self._next_frame += 1
