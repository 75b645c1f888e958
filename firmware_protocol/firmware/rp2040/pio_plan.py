"""FIFO words that put a schedule into the PIO programs of ``pio_programs``.

Times are PIO cycles from the common start of the state machines (cycle 0). The RS
program takes three words; GS and LED each take a prologue pair (their first pulse, from
cycle 0) and a ring of pairs that DMA feeds again and again (one pattern cycle: one RS
period for PER_FRAME GS offsets, ``n`` periods for round robin and the LED sweep).
Pure MicroPython.
"""

from schedule_rules import PER_FRAME
from ticks import ticks_to_cycles

RS_LEAD_OVERHEAD_CYCLES = 6  # rs_pulse_train: first rising edge at cycle lead + 6
RS_PHASE_OVERHEAD_CYCLES = 2  # rs_pulse_train: high and low phases take count + 2 cycles
SEQUENCE_GAP_OVERHEAD_CYCLES = 4  # pulse_sequence: gap after a falling edge = count + 4
SEQUENCE_HIGH_OVERHEAD_CYCLES = 2  # pulse_sequence: high = count + 2


def min_first_rise_cycle(schedule):
    """Earliest cycle the first RS edge can have (the earliest GS/LED edge needs room)."""
    earliest = 0
    for offset in schedule["gs_offsets_ticks"] + schedule["led_offsets_ticks"]:
        earliest = min(earliest, ticks_to_cycles(offset))
    return max(RS_LEAD_OVERHEAD_CYCLES, SEQUENCE_GAP_OVERHEAD_CYCLES - earliest)


def rs_words(schedule, first_rise_cycle):
    """The three FIFO words of the RS pulse train."""
    period = ticks_to_cycles(schedule["rs_period_ticks"])
    high = ticks_to_cycles(schedule["rs_pulse_ticks"])
    return [
        first_rise_cycle - RS_LEAD_OVERHEAD_CYCLES,
        high - RS_PHASE_OVERHEAD_CYCLES,
        period - high - RS_PHASE_OVERHEAD_CYCLES,
    ]


def pulse_sequence_words(rise_cycles, pattern_cycles, high_cycles, first_rise_cycle):
    """``(prologue, ring)`` words for pulses rising at ``rise_cycles`` in each pattern.

    ``rise_cycles`` are increasing and relative to the first RS edge
    (``first_rise_cycle``); the pattern repeats every ``pattern_cycles``.
    """
    high = high_cycles - SEQUENCE_HIGH_OVERHEAD_CYCLES
    prologue = [first_rise_cycle + rise_cycles[0] - SEQUENCE_GAP_OVERHEAD_CYCLES, high]
    ring = []
    n = len(rise_cycles)
    for k in range(1, n + 1):
        rise = rise_cycles[k % n] + (pattern_cycles if k == n else 0)
        gap = rise - rise_cycles[k - 1] - high_cycles
        ring += [gap - SEQUENCE_GAP_OVERHEAD_CYCLES, high]
    return prologue, ring


def gs_words(schedule, first_rise_cycle):
    """GS ``(prologue, ring)``, or None without GS offsets."""
    offsets = [ticks_to_cycles(o) for o in schedule["gs_offsets_ticks"]]
    if not offsets:
        return None
    period = ticks_to_cycles(schedule["rs_period_ticks"])
    high = ticks_to_cycles(schedule["gs_pulse_ticks"])
    if schedule["gs_mode"] == PER_FRAME:
        return pulse_sequence_words(offsets, period, high, first_rise_cycle)
    rises = [f * period + offsets[f] for f in range(len(offsets))]
    return pulse_sequence_words(rises, len(offsets) * period, high, first_rise_cycle)


def led_words(schedule, first_rise_cycle):
    """LED ``(prologue, ring)``, or None without LED pulses."""
    count = schedule["led_count"]
    if not count:
        return None
    period = ticks_to_cycles(schedule["rs_period_ticks"])
    offsets = [ticks_to_cycles(o) for o in schedule["led_offsets_ticks"]]
    rises = [j * period + offsets[j] for j in range(count)]
    high = ticks_to_cycles(schedule["led_pulse_ticks"])
    return pulse_sequence_words(rises, count * period, high, first_rise_cycle)
