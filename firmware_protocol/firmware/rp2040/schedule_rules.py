"""Trigger schedules on the firmware: validation and the edges each RS frame produces.

A schedule is the SET_SCHEDULE field dict. The rules and their order are those of
docs/protocol.md, "Validation"; a violation is ``(nack_code, field_index, value,
limit)``. Pure MicroPython.
"""

NO_INDEX = 255
PER_FRAME = 0
ROUND_ROBIN = 1
RS = 0
GS = 1
LED = 2

PERIOD_TOO_SHORT = 10
RS_PULSE_INVALID = 11
GS_PULSE_INVALID = 12
TOO_MANY_GS_OFFSETS = 13
GS_OFFSET_OUT_OF_RANGE = 14
GS_OFFSETS_TOO_CLOSE = 15
BAD_GS_MODE = 16
TOO_MANY_LED_PULSES = 17
LED_OFFSET_OUT_OF_RANGE = 18
LED_PULSE_INVALID = 19
LED_UNSUPPORTED = 20


def _round_robin_gap(offsets, period):
    """Smallest gap between consecutive round-robin edges, and the index starting it."""
    n = len(offsets)
    best_gap, best_index = None, 0
    for i in range(n):
        gap = period + offsets[(i + 1) % n] - offsets[i]
        if best_gap is None or gap < best_gap:
            best_gap, best_index = gap, i
    return best_gap, best_index


def validate(s, min_pulse, max_gs_offsets, max_led_pulses, has_led):
    """Return the first violation of schedule ``s`` as a tuple, or None if it is valid."""
    period = s["rs_period_ticks"]
    if s["rs_pulse_ticks"] < min_pulse:
        return RS_PULSE_INVALID, NO_INDEX, s["rs_pulse_ticks"], min_pulse
    if period < s["rs_pulse_ticks"] + min_pulse:
        return PERIOD_TOO_SHORT, NO_INDEX, period, s["rs_pulse_ticks"] + min_pulse
    if s["gs_mode"] not in (PER_FRAME, ROUND_ROBIN):
        return BAD_GS_MODE, NO_INDEX, s["gs_mode"], 1
    if s["gs_count"] > max_gs_offsets:
        return TOO_MANY_GS_OFFSETS, NO_INDEX, s["gs_count"], max_gs_offsets
    offsets = s["gs_offsets_ticks"]
    if offsets:
        gs_pulse = s["gs_pulse_ticks"]
        if not min_pulse <= gs_pulse < period:
            return GS_PULSE_INVALID, NO_INDEX, gs_pulse, min_pulse
        for i, offset in enumerate(offsets):
            if abs(offset) >= period:
                return GS_OFFSET_OUT_OF_RANGE, i, offset, period - 1
        spacing = gs_pulse + min_pulse
        if s["gs_mode"] == PER_FRAME:
            for i in range(1, len(offsets)):
                if offsets[i] - offsets[i - 1] < spacing:
                    return GS_OFFSETS_TOO_CLOSE, i, offsets[i] - offsets[i - 1], spacing
            wrap_gap = period + offsets[0] - offsets[-1]
            if wrap_gap < spacing:
                return GS_OFFSETS_TOO_CLOSE, 0, wrap_gap, spacing
        else:
            gap, index = _round_robin_gap(offsets, period)
            if gap < spacing:
                return GS_OFFSETS_TOO_CLOSE, index, gap, spacing
    if s["led_count"]:
        led_pulse = s["led_pulse_ticks"]
        if not has_led:
            return LED_UNSUPPORTED, NO_INDEX, s["led_count"], 0
        if s["led_count"] > max_led_pulses:
            return TOO_MANY_LED_PULSES, NO_INDEX, s["led_count"], max_led_pulses
        if not min_pulse <= led_pulse < period:
            return LED_PULSE_INVALID, NO_INDEX, led_pulse, min_pulse
        for i, offset in enumerate(s["led_offsets_ticks"]):
            if abs(offset) >= period:
                return LED_OFFSET_OUT_OF_RANGE, i, offset, period - 1
        gap, index = _round_robin_gap(s["led_offsets_ticks"], period)
        if gap < led_pulse + min_pulse:
            return LED_PULSE_INVALID, index, gap, led_pulse + min_pulse
    return None


def earliest_offset_ticks(s):
    """Most negative edge offset of the schedule (0 if no edge precedes its RS edge)."""
    earliest = 0
    for offset in s["gs_offsets_ticks"]:
        earliest = min(earliest, offset)
    for offset in s["led_offsets_ticks"]:
        earliest = min(earliest, offset)
    return earliest


def on_grid_at_or_after(ticks, grid_ticks, period_ticks):
    """The first time at or after ``ticks`` on the grid ``grid_ticks + k * period_ticks``."""
    periods = -((grid_ticks - ticks) // period_ticks)  # ceil((ticks - grid) / period)
    return grid_ticks + periods * period_ticks


def frame_edges(s, start_ticks, frame):
    """Rising edges of RS frame ``frame``: a time-sorted list of (ticks, channel, slot)."""
    rs_time = start_ticks + frame * s["rs_period_ticks"]
    edges = [(rs_time, RS, 0)]
    offsets = s["gs_offsets_ticks"]
    if offsets:
        if s["gs_mode"] == PER_FRAME:
            for i in range(len(offsets)):
                edges.append((rs_time + offsets[i], GS, i))
        else:
            i = frame % len(offsets)
            edges.append((rs_time + offsets[i], GS, i))
    if s["led_count"]:
        j = frame % s["led_count"]
        edges.append((rs_time + s["led_offsets_ticks"][j], LED, j))
    edges.sort()
    return edges
