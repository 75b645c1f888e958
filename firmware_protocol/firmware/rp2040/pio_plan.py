"""FIFO words that put a schedule into the PIO programs of ``pio_programs``.

Times are PIO cycles from a count origin. A fresh start runs every output state machine
from one CTRL write (cycle 0 is that write): the RS program takes three words; GS and LED
each take a prologue (the count origin flag and their first pulse) and a ring of pairs
that DMA feeds again and again (one pattern cycle: one RS period for PER_FRAME GS
offsets, ``n`` periods for round robin and the LED sweep). Next to an RS train that is
already running, the GS and LED sequencers count from a rising edge of the RS pin
instead (``COUNT_FROM_RS_EDGE``), the one :func:`reference_lead_cycles` before the run's
first RS edge. Pure MicroPython.
"""

from schedule_rules import PER_FRAME
from ticks import ticks_to_cycles

INPUT_SYNC_CYCLES = 2  # the GPIO input synchroniser delays every PIO input by 2 cycles
RS_LEAD_OVERHEAD_CYCLES = 6  # rs_pulse_train: first rising edge at cycle lead + 6
RS_PHASE_OVERHEAD_CYCLES = 2  # rs_pulse_train: high and low phases take count + 2 cycles
SEQUENCE_GAP_OVERHEAD_CYCLES = 4  # pulse_sequence: gap after a falling edge = count + 4
SEQUENCE_HIGH_OVERHEAD_CYCLES = 2  # pulse_sequence: high = count + 2
# pulse_sequence: the first rising edge comes this many cycles after its gap word, from
# the SM start (COUNT_FROM_START) or from the RS pin's rising edge (COUNT_FROM_RS_EDGE:
# 5 cycles after the synchroniser passed the edge on).
SEQUENCE_START_OVERHEAD_CYCLES = 7
SEQUENCE_EDGE_OVERHEAD_CYCLES = 5 + INPUT_SYNC_CYCLES
COUNT_FROM_START = 0
COUNT_FROM_RS_EDGE = 1


def _earliest_offset_cycles(schedule):
    """The earliest GS/LED offset in cycles (0 without GS and LED pulses)."""
    offsets = schedule["gs_offsets_ticks"] + schedule["led_offsets_ticks"]
    return ticks_to_cycles(min(offsets)) if offsets else 0


def min_first_rise_cycle(schedule):
    """Earliest cycle the first RS edge can have on a fresh start (the earliest GS/LED
    edge needs room)."""
    earliest = min(0, _earliest_offset_cycles(schedule))
    return max(RS_LEAD_OVERHEAD_CYCLES, SEQUENCE_START_OVERHEAD_CYCLES - earliest)


def reference_lead_cycles(schedule):
    """Cycles from the RS edge the sequencers count from to the run's first RS edge, on a
    running train: 0 (that edge itself) or one period (the edge before it, when a GS/LED
    edge comes too early after it or before it)."""
    pulses = schedule["gs_offsets_ticks"] or schedule["led_offsets_ticks"]
    if pulses and _earliest_offset_cycles(schedule) < SEQUENCE_EDGE_OVERHEAD_CYCLES:
        return ticks_to_cycles(schedule["rs_period_ticks"])
    return 0


def rs_words(schedule, first_rise_cycle):
    """The three FIFO words of the RS pulse train."""
    period = ticks_to_cycles(schedule["rs_period_ticks"])
    high = ticks_to_cycles(schedule["rs_pulse_ticks"])
    return [
        first_rise_cycle - RS_LEAD_OVERHEAD_CYCLES,
        high - RS_PHASE_OVERHEAD_CYCLES,
        period - high - RS_PHASE_OVERHEAD_CYCLES,
    ]


def pulse_sequence_words(rise_cycles, pattern_cycles, high_cycles, first_rise_cycle, count_from):
    """``(prologue, ring)`` words for pulses rising at ``rise_cycles`` in each pattern.

    ``rise_cycles`` are increasing and relative to the run's first RS edge, which comes
    ``first_rise_cycle`` after the count origin ``count_from``; the pattern repeats every
    ``pattern_cycles``.
    """
    overhead = SEQUENCE_START_OVERHEAD_CYCLES
    if count_from == COUNT_FROM_RS_EDGE:
        overhead = SEQUENCE_EDGE_OVERHEAD_CYCLES
    high = high_cycles - SEQUENCE_HIGH_OVERHEAD_CYCLES
    prologue = [count_from, first_rise_cycle + rise_cycles[0] - overhead, high]
    ring = []
    n = len(rise_cycles)
    for k in range(1, n + 1):
        rise = rise_cycles[k % n] + (pattern_cycles if k == n else 0)
        gap = rise - rise_cycles[k - 1] - high_cycles
        ring += [gap - SEQUENCE_GAP_OVERHEAD_CYCLES, high]
    return prologue, ring


def gs_words(schedule, first_rise_cycle, count_from=COUNT_FROM_START):
    """GS ``(prologue, ring)``, or None without GS offsets."""
    offsets = [ticks_to_cycles(o) for o in schedule["gs_offsets_ticks"]]
    if not offsets:
        return None
    period = ticks_to_cycles(schedule["rs_period_ticks"])
    high = ticks_to_cycles(schedule["gs_pulse_ticks"])
    if schedule["gs_mode"] == PER_FRAME:
        return pulse_sequence_words(offsets, period, high, first_rise_cycle, count_from)
    rises = [f * period + offsets[f] for f in range(len(offsets))]
    return pulse_sequence_words(rises, len(offsets) * period, high, first_rise_cycle, count_from)


def led_words(schedule, first_rise_cycle, count_from=COUNT_FROM_START):
    """LED ``(prologue, ring)``, or None without LED pulses."""
    count = schedule["led_count"]
    if not count:
        return None
    period = ticks_to_cycles(schedule["rs_period_ticks"])
    offsets = [ticks_to_cycles(o) for o in schedule["led_offsets_ticks"]]
    rises = [j * period + offsets[j] for j in range(count)]
    high = ticks_to_cycles(schedule["led_pulse_ticks"])
    return pulse_sequence_words(rises, count * period, high, first_rise_cycle, count_from)
