"""Trigger-schedule semantics: building, validation rules and the edge times it produces.

Both sides use this module: the MCU (and the simulated MCU) to refuse a schedule with a
specific NACK code, the host to build (:func:`build_schedule`) and check a schedule before
sending it. docs/protocol.md states the same rules.
"""

from __future__ import annotations

from dataclasses import dataclass

from .messages import Channel, GsMode, NackCode, SetSchedule

NO_INDEX = 255


@dataclass(frozen=True)
class Capabilities:
    """What an MCU can do (from its INFO reply)."""

    tick_hz: int
    min_pulse_ticks: int
    max_gs_offsets: int
    max_led_pulses: int
    has_led: bool
    strobe_inputs: int
    trigger_channels: int


@dataclass(frozen=True)
class ScheduleViolation:
    """The first rule a schedule breaks: NACK code, array index, the value and its bound."""

    code: NackCode
    field_index: int
    value: int
    limit: int

    def describe(self) -> str:
        """A sentence a lab member can act on."""
        what = _DESCRIPTIONS.get(self.code, self.code.name.replace("_", " ").lower())
        where = f" (index {self.field_index})" if self.field_index != NO_INDEX else ""
        return f"{what}{where}: value {self.value}, limit {self.limit}"


_DESCRIPTIONS = {
    NackCode.PERIOD_TOO_SHORT: "RS period is shorter than the RS pulse plus the minimum low time",
    NackCode.RS_PULSE_INVALID: "RS pulse width is below the minimum pulse",
    NackCode.GS_PULSE_INVALID: "GS pulse width is below the minimum pulse or not below the period",
    NackCode.TOO_MANY_GS_OFFSETS: "more GS offsets than the MCU supports",
    NackCode.GS_OFFSET_OUT_OF_RANGE: "GS offset magnitude must be below the RS period",
    NackCode.GS_OFFSETS_TOO_CLOSE: "GS pulses would overlap (consecutive edges closer "
    "than the GS pulse plus the minimum low time)",
    NackCode.BAD_GS_MODE: "GS mode must be 0 (per frame) or 1 (round robin)",
    NackCode.TOO_MANY_LED_PULSES: "more LED offsets than the MCU supports",
    NackCode.LED_OFFSET_OUT_OF_RANGE: "LED offset magnitude must be below the RS period",
    NackCode.LED_PULSE_INVALID: "LED pulse width is below the minimum pulse, not below the "
    "period, or LED pulses would overlap",
    NackCode.LED_UNSUPPORTED: "this MCU has no LED output",
    NackCode.BAD_STATE: "command not allowed in the MCU's current state (stop it first, "
    "or arm before start)",
    NackCode.NO_SCHEDULE: "no schedule loaded: send SET_SCHEDULE first",
    NackCode.START_TIME_IN_PAST: "start time is too soon for the schedule's earliest edge",
    NackCode.BAD_LENGTH: "payload length does not match the message type",
    NackCode.UNKNOWN_TYPE: "the MCU does not know this message type",
}


def build_schedule(
    *,
    tick_hz: int,
    period_us: float,
    rs_pulse_us: float,
    gs_pulse_us: float,
    gs_offsets_us: tuple[float, ...],
    gs_mode: GsMode = GsMode.PER_FRAME,
    led_pulse_us: float = 0.0,
    led_offsets_us: tuple[float, ...] = (),
) -> SetSchedule:
    """The ``SetSchedule`` of a period, pulse widths and edge offsets given in microseconds.

    Every time is rounded to the nearest tick of a ``tick_hz`` clock; offsets are relative
    to the RS rising edge of their frame. ``led_pulse_us`` only counts with LED offsets.
    """
    ticks_per_us = tick_hz / 1e6

    def ticks(us: float) -> int:
        return round(us * ticks_per_us)

    gs_offsets = tuple(ticks(o) for o in gs_offsets_us)
    led_offsets = tuple(ticks(o) for o in led_offsets_us)
    return SetSchedule(
        rs_period_ticks=ticks(period_us),
        rs_pulse_ticks=ticks(rs_pulse_us),
        gs_pulse_ticks=ticks(gs_pulse_us),
        led_pulse_ticks=ticks(led_pulse_us) if led_offsets else 0,
        gs_mode=gs_mode,
        gs_count=len(gs_offsets),
        led_count=len(led_offsets),
        reserved=0,
        gs_offsets_ticks=gs_offsets,
        led_offsets_ticks=led_offsets,
    )


def _round_robin_gap(offsets: tuple[int, ...], period: int) -> tuple[int, int]:
    """Smallest gap between consecutive round-robin edges and the index that starts it."""
    n = len(offsets)
    gaps = [period + offsets[(i + 1) % n] - offsets[i] for i in range(n)]
    index = min(range(n), key=gaps.__getitem__)
    return gaps[index], index


def validate_schedule(s: SetSchedule, caps: Capabilities) -> ScheduleViolation | None:
    """Return the first rule ``s`` violates on an MCU with ``caps``, or None if valid."""

    def bad(code: NackCode, value: int, limit: int, index: int = NO_INDEX) -> ScheduleViolation:
        return ScheduleViolation(code, index, value, limit)

    min_pulse = caps.min_pulse_ticks
    period = s.rs_period_ticks
    if s.rs_pulse_ticks < min_pulse:
        return bad(NackCode.RS_PULSE_INVALID, s.rs_pulse_ticks, min_pulse)
    if period < s.rs_pulse_ticks + min_pulse:
        return bad(NackCode.PERIOD_TOO_SHORT, period, s.rs_pulse_ticks + min_pulse)
    if s.gs_mode not in (GsMode.PER_FRAME, GsMode.ROUND_ROBIN):
        return bad(NackCode.BAD_GS_MODE, s.gs_mode, 1)
    if s.gs_count > caps.max_gs_offsets:
        return bad(NackCode.TOO_MANY_GS_OFFSETS, s.gs_count, caps.max_gs_offsets)
    offsets = s.gs_offsets_ticks
    if offsets:
        if not min_pulse <= s.gs_pulse_ticks < period:
            return bad(NackCode.GS_PULSE_INVALID, s.gs_pulse_ticks, min_pulse)
        for i, offset in enumerate(offsets):
            if abs(offset) >= period:
                return bad(NackCode.GS_OFFSET_OUT_OF_RANGE, offset, period - 1, i)
        spacing = s.gs_pulse_ticks + min_pulse
        if s.gs_mode == GsMode.PER_FRAME:
            for i in range(1, len(offsets)):
                if offsets[i] - offsets[i - 1] < spacing:
                    return bad(
                        NackCode.GS_OFFSETS_TOO_CLOSE, offsets[i] - offsets[i - 1], spacing, i
                    )
            wrap_gap = period + offsets[0] - offsets[-1]
            if wrap_gap < spacing:
                return bad(NackCode.GS_OFFSETS_TOO_CLOSE, wrap_gap, spacing, 0)
        else:
            gap, index = _round_robin_gap(offsets, period)
            if gap < spacing:
                return bad(NackCode.GS_OFFSETS_TOO_CLOSE, gap, spacing, index)
    if s.led_count:
        if not caps.has_led:
            return bad(NackCode.LED_UNSUPPORTED, s.led_count, 0)
        if s.led_count > caps.max_led_pulses:
            return bad(NackCode.TOO_MANY_LED_PULSES, s.led_count, caps.max_led_pulses)
        if not min_pulse <= s.led_pulse_ticks < period:
            return bad(NackCode.LED_PULSE_INVALID, s.led_pulse_ticks, min_pulse)
        for i, offset in enumerate(s.led_offsets_ticks):
            if abs(offset) >= period:
                return bad(NackCode.LED_OFFSET_OUT_OF_RANGE, offset, period - 1, i)
        gap, index = _round_robin_gap(s.led_offsets_ticks, period)
        if gap < s.led_pulse_ticks + min_pulse:
            return bad(NackCode.LED_PULSE_INVALID, gap, s.led_pulse_ticks + min_pulse, index)
    return None


@dataclass(frozen=True, order=True)
class ScheduledEdge:
    """One rising edge a schedule produces (ordered by time, then channel)."""

    device_time_ticks: int
    channel: Channel
    slot: int
    frame_index: int
    pulse_ticks: int


def frame_edges(s: SetSchedule, start_time_ticks: int, frame_index: int) -> list[ScheduledEdge]:
    """All edges belonging to RS frame ``frame_index`` of a schedule started at ``start``.

    RS frame f rises at ``start + f * period``; its GS edges at that time plus their
    offsets (all of them in PER_FRAME mode, offset ``f % n`` in ROUND_ROBIN mode); its
    LED edge at offset ``f % led_count``.
    """
    rs_time = start_time_ticks + frame_index * s.rs_period_ticks
    edges = [ScheduledEdge(rs_time, Channel.RS, 0, frame_index, s.rs_pulse_ticks)]
    offsets = s.gs_offsets_ticks
    if offsets:
        slots = (
            range(len(offsets)) if s.gs_mode == GsMode.PER_FRAME else [frame_index % len(offsets)]
        )
        edges += [
            ScheduledEdge(rs_time + offsets[i], Channel.GS, i, frame_index, s.gs_pulse_ticks)
            for i in slots
        ]
    if s.led_count:
        j = frame_index % s.led_count
        edges.append(
            ScheduledEdge(
                rs_time + s.led_offsets_ticks[j], Channel.LED, j, frame_index, s.led_pulse_ticks
            )
        )
    return sorted(edges)


def earliest_offset_ticks(s: SetSchedule) -> int:
    """Most negative edge offset of the schedule (0 if none precedes the RS edge)."""
    return min((0, *s.gs_offsets_ticks, *s.led_offsets_ticks))
