"""Loopback self-test of a sync MCU: its trigger outputs wired back into its strobe inputs.

Every trigger rising edge the MCU reports (TRIGGER_EDGE, the time it put on the line)
is paired with the strobe rising edge its input captured (STROBE_EDGE, the time it
measured). Two figures come out, in microseconds:

- **capture delay and jitter**: strobe minus trigger time per edge (median, spread
  and peak-to-peak); on a board the input synchroniser and the wire add a constant, any
  spread is jitter of the outputs or of the capture;
- **offset accuracy**: the measured GS-minus-RS delay of each frame (from the captured
  edges) against the commanded GS offset, the quantity the anchor row depends on.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

from .messages import Channel, StrobeEdge, TriggerEdge

PAIRING_WINDOW_US = 100.0  # a captured edge further than this from its trigger is not its


@dataclass(frozen=True)
class LoopbackReport:
    """What the loopback measured; times in microseconds."""

    edges_paired: int
    edges_unpaired: int
    capture_delay_median_us: float
    capture_jitter_us: float  # population standard deviation of the capture delay
    capture_delay_p2p_us: float
    offset_error_max_us: float  # |measured - commanded| GS-minus-RS offset, worst frame
    offset_error_median_us: float
    frames_with_offset: int

    def as_dict(self) -> dict:
        """JSON-ready form (``rig mcu selftest --json``)."""
        return dict(self.__dict__)


def pair_edges(
    triggers: list[TriggerEdge],
    strobes: list[StrobeEdge],
    wiring: dict[Channel, int],
    tick_hz: int,
) -> list[tuple[TriggerEdge, StrobeEdge]]:
    """Pair each trigger edge on a wired line with the nearest rising edge of its input."""
    window_ticks = PAIRING_WINDOW_US * tick_hz / 1e6
    rising: dict[int, list[StrobeEdge]] = {}
    for s in strobes:
        if s.rising:
            rising.setdefault(s.input, []).append(s)
    pairs = []
    for t in triggers:
        candidates = rising.get(wiring.get(Channel(t.channel), -1), [])
        if not candidates:
            continue
        best = min(candidates, key=lambda s: abs(s.device_time_ticks - t.device_time_ticks))
        if abs(best.device_time_ticks - t.device_time_ticks) <= window_ticks:
            pairs.append((t, best))
    return pairs


def analyse_loopback(
    triggers: list[TriggerEdge],
    strobes: list[StrobeEdge],
    wiring: dict[Channel, int],
    tick_hz: int,
    gs_offsets_ticks: tuple[int, ...],
) -> LoopbackReport:
    """The loopback figures from a run's trigger and strobe events."""
    tick_us = 1e6 / tick_hz
    wired = [t for t in triggers if Channel(t.channel) in wiring]
    pairs = pair_edges(wired, strobes, wiring, tick_hz)
    if not pairs:
        raise ValueError(
            "no trigger edge came back on a strobe input: check the loopback wiring "
            f"({', '.join(f'{c.name}->input {i}' for c, i in wiring.items())})"
        )
    delays = [(s.device_time_ticks - t.device_time_ticks) * tick_us for t, s in pairs]
    captured_rs: dict[int, float] = {}
    captured_gs: list[tuple[int, int, float]] = []
    for t, s in pairs:
        if t.channel == Channel.RS:
            captured_rs[t.frame_index] = s.device_time_ticks * tick_us
        elif t.channel == Channel.GS:
            captured_gs.append((t.frame_index, t.slot, s.device_time_ticks * tick_us))
    errors = [
        abs(gs_us - captured_rs[frame] - gs_offsets_ticks[slot] * tick_us)
        for frame, slot, gs_us in captured_gs
        if frame in captured_rs
    ]
    return LoopbackReport(
        edges_paired=len(pairs),
        edges_unpaired=len(wired) - len(pairs),
        capture_delay_median_us=statistics.median(delays),
        capture_jitter_us=statistics.pstdev(delays),
        capture_delay_p2p_us=max(delays) - min(delays),
        offset_error_max_us=max(errors) if errors else float("nan"),
        offset_error_median_us=statistics.median(errors) if errors else float("nan"),
        frames_with_offset=len(errors),
    )
