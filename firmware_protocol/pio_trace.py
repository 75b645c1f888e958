"""Run the firmware's PIO programs in a PIO emulator and report every edge, cycle exact.

The programs are the pioasm text of ``firmware/rp2040/pio_programs.py`` (the same text
the firmware turns into ``rp2.asm_pio`` programs), assembled with ``adafruit_pioasm``
and run instruction by instruction with ``pioemu`` (about 50 000 cycles per second:
keep durations short). The FIFO words come from the firmware's ``pio_plan``; DMA is
modelled by topping the TX FIFO up to its 4 words before every instruction.

Each state machine runs alone from cycle 0 (the common start): the firmware's state
machines only count from that start, so running them one by one is exact. A GS/LED
sequencer that counts from the RS pin's rising edge (:func:`trace_aligned`) reads the RS
train traced before it, through a modelled 2-cycle input synchroniser (the emulator has
none).
"""

import bisect
import importlib
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

FIRMWARE_DIR = Path(__file__).resolve().parent / "firmware" / "rp2040"
TX_FIFO_DEPTH = 4
RS_INPUT_PIN = 0  # pulse_sequence's ``wait pin 0`` (the emulator reads pin indexes as GPIOs)
OUTPUT_PIN = 1  # the side-set pin of an output program
STROBE_PIN = 0


def firmware_module(name: str) -> ModuleType:
    """Import a pure firmware module (they import each other by plain name)."""
    if str(FIRMWARE_DIR) not in sys.path:
        sys.path.insert(0, str(FIRMWARE_DIR))
    return importlib.import_module(name)


@dataclass(frozen=True)
class AssembledProgram:
    """Words and settings of one firmware PIO program, from a pioasm assembler."""

    name: str
    words: tuple[int, ...]
    side_set_count: int
    wrap_target: int
    wrap_top: int


def assemble(name: str) -> AssembledProgram:
    """Assemble firmware PIO program ``name`` from its pioasm text."""
    import adafruit_pioasm

    text = firmware_module("pio_programs").PROGRAMS[name]
    program = adafruit_pioasm.Program(text)
    kwargs: dict[str, Any] = program.pio_kwargs
    words = tuple(program.assembled)  # an array of 16-bit instruction words
    return AssembledProgram(
        name=name,
        words=words,
        side_set_count=int(kwargs.get("sideset_pin_count", 0)),
        wrap_target=int(kwargs.get("wrap_target", 0)),
        wrap_top=int(kwargs.get("wrap", len(words) - 1)),
    )


@dataclass(frozen=True)
class Pulse:
    """One high pulse on an output: rising and falling cycle from the common start."""

    rising_cycle: int
    falling_cycle: int


def run_output(
    program: AssembledProgram,
    prologue: list[int],
    ring: list[int],
    duration_cycles: int,
    rs_level: Callable[[int], int] | None = None,
) -> list[Pulse]:
    """Run an output program fed ``prologue`` then ``ring`` forever; its pulses so far.

    ``rs_level(cycle)`` is the level the program's input pin 0 shows at ``cycle`` (from its
    start; the synchroniser already applied); without it the pin stays low.
    """
    import pioemu

    words = list(program.words)
    feed = _Feed(prologue, ring)
    state = pioemu.State(pin_directions=1 << OUTPUT_PIN)
    feed.top_up(state.transmit_fifo)
    pulses: list[Pulse] = []
    rising: int | None = None

    def stop_when(_opcode: int, s: pioemu.State) -> bool:
        feed.top_up(s.transmit_fifo)
        return s.clock >= duration_cycles

    def input_source(clock: int) -> int:
        return (rs_level(clock) if rs_level else 0) << RS_INPUT_PIN

    for before, after in pioemu.emulate(
        words,
        stop_when=stop_when,
        initial_state=state,
        input_source=input_source,
        side_set_base=OUTPUT_PIN,
        side_set_count=program.side_set_count,
        wrap_target=program.wrap_target,
        wrap_top=program.wrap_top,
    ):
        was, now = (before.pin_values >> OUTPUT_PIN) & 1, (after.pin_values >> OUTPUT_PIN) & 1
        if now and not was:
            rising = before.clock
        elif was and not now and rising is not None:
            pulses.append(Pulse(rising, before.clock))
            rising = None
    return pulses


class _Feed:
    """The words DMA would write: the prologue once, then the ring again and again."""

    def __init__(self, prologue: list[int], ring: list[int]) -> None:
        self._prologue = list(prologue)
        self._ring = list(ring)
        self._index = 0

    def _next(self) -> int | None:
        if self._prologue:
            return self._prologue.pop(0)
        if not self._ring:
            return None
        word = self._ring[self._index % len(self._ring)]
        self._index += 1
        return word

    def top_up(self, fifo) -> None:
        while len(fifo) < TX_FIFO_DEPTH:
            word = self._next()
            if word is None:
                return
            fifo.append(word & 0xFFFFFFFF)


def run_strobe(edge_cycles: list[int], duration_cycles: int, sync_cycles: int = 0) -> list[int]:
    """Run the strobe timestamper on an input that toggles at ``edge_cycles`` (low first).

    Returns the edge cycles the firmware computes from the pushed words (drained as they
    come, as the MCU does), using ``ticks.unwrap_down_counter``.
    """
    import pioemu

    program = assemble("strobe_timestamps")
    programs = firmware_module("pio_programs")
    ticks = firmware_module("ticks")
    edges = sorted(edge_cycles)
    pushed: list[tuple[int, int]] = []

    def level(clock: int) -> int:
        return (sum(1 for e in edges if e <= clock) & 1) << STROBE_PIN

    def stop_when(_opcode: int, s: pioemu.State) -> bool:
        while s.receive_fifo:
            pushed.append((s.receive_fifo.popleft(), s.clock))
        return s.clock >= duration_cycles

    for _ in pioemu.emulate(
        list(program.words),
        stop_when=stop_when,
        input_source=level,
        jmp_pin=STROBE_PIN,
        wrap_target=program.wrap_target,
        wrap_top=program.wrap_top,
    ):
        pass
    result = []
    for raw, clock in pushed:
        count = ticks.unwrap_down_counter(raw, clock // 2)
        result.append(2 * count + programs.STROBE_SAMPLE_OFFSET_CYCLES - sync_cycles)
    return result


@dataclass(frozen=True)
class TracedPulse:
    """A pulse on a trigger line, in cycles from the first RS rising edge."""

    line: str  # "rs", "gs" or "led"
    rising_cycle: int
    falling_cycle: int


def trace_schedule(schedule: dict[str, Any], duration_cycles: int) -> list[TracedPulse]:
    """Every pulse the firmware's PIO programs produce for ``schedule`` (a SET_SCHEDULE
    field dict) on a fresh start that rises within ``duration_cycles`` of the first RS
    edge, time-sorted."""
    plan = firmware_module("pio_plan")
    first = plan.min_first_rise_cycle(schedule)
    run_until = first + duration_cycles + _longest_pulse_cycles(schedule) + 1
    lines = (
        ("rs", "rs_pulse_train", (plan.rs_words(schedule, first), [])),
        ("gs", "pulse_sequence", plan.gs_words(schedule, first)),
        ("led", "pulse_sequence", plan.led_words(schedule, first)),
    )
    pulses = []
    for line, name, words in lines:
        if words is None:
            continue
        prologue, ring = words
        for pulse in run_output(assemble(name), prologue, ring, run_until):
            if pulse.rising_cycle - first < duration_cycles:
                pulses.append(
                    TracedPulse(line, pulse.rising_cycle - first, pulse.falling_cycle - first)
                )
    return sorted(pulses, key=lambda p: (p.rising_cycle, p.line))


def _longest_pulse_cycles(schedule: dict[str, Any]) -> int:
    ticks = firmware_module("ticks")
    longest = max(
        schedule["rs_pulse_ticks"], schedule["gs_pulse_ticks"], schedule["led_pulse_ticks"]
    )
    return ticks.ticks_to_cycles(longest)


def trace_aligned(
    schedule: dict[str, Any], duration_cycles: int, train_frames: int, enable_cycle: int
) -> list[TracedPulse]:
    """The GS and LED pulses of a run started on an RS train that is already running.

    The train started fresh (as :func:`trace_schedule` starts it) ``train_frames`` periods
    before the run's first RS edge; the GS/LED sequencers are enabled at ``enable_cycle``
    of the train and count from the RS pin's rising edge (``COUNT_FROM_RS_EDGE``). Pulses
    are in cycles from the run's first RS edge, time-sorted, rising within
    ``duration_cycles`` of it; RS pulses of the run are included.
    """
    plan = firmware_module("pio_plan")
    ticks = firmware_module("ticks")
    train_first = plan.min_first_rise_cycle(schedule)
    period = ticks.ticks_to_cycles(schedule["rs_period_ticks"])
    run_first = train_first + train_frames * period
    run_until = run_first + duration_cycles + _longest_pulse_cycles(schedule) + 1
    train = run_output(
        assemble("rs_pulse_train"), plan.rs_words(schedule, train_first), [], run_until
    )
    rises = [p.rising_cycle for p in train]
    falls = [p.falling_cycle for p in train]

    def rs_level(clock: int) -> int:
        seen = enable_cycle + clock - plan.INPUT_SYNC_CYCLES
        return int(bisect.bisect_right(rises, seen) > bisect.bisect_right(falls, seen))

    lead = plan.reference_lead_cycles(schedule)
    pulses = [
        TracedPulse("rs", p.rising_cycle - run_first, p.falling_cycle - run_first)
        for p in train
        if 0 <= p.rising_cycle - run_first < duration_cycles
    ]
    for line, words in (
        ("gs", plan.gs_words(schedule, lead, plan.COUNT_FROM_RS_EDGE)),
        ("led", plan.led_words(schedule, lead, plan.COUNT_FROM_RS_EDGE)),
    ):
        if words is None:
            continue
        prologue, ring = words
        program = assemble("pulse_sequence")
        for pulse in run_output(program, prologue, ring, run_until - enable_cycle, rs_level):
            rise = pulse.rising_cycle + enable_cycle - run_first
            if rise < duration_cycles:
                pulses.append(
                    TracedPulse(line, rise, pulse.falling_cycle + enable_cycle - run_first)
                )
    return sorted(pulses, key=lambda p: (p.rising_cycle, p.line))


def write_vcd(pulses: list[TracedPulse], path: Path, clock_hz: int) -> None:
    """Write ``pulses`` as a VCD file (PulseView, GTKWave), 1 ns resolution.

    VCD times cannot be negative, so time 0 is the earliest edge; a comment gives the
    shift from the first RS rising edge.
    """
    ns_per_cycle = 1_000_000_000 // clock_hz
    origin = min([0, *(p.rising_cycle for p in pulses)])
    codes = {"rs": "r", "gs": "g", "led": "l"}
    changes: dict[int, list[str]] = {}
    for p in pulses:
        changes.setdefault(p.rising_cycle - origin, []).append(f"1{codes[p.line]}")
        changes.setdefault(p.falling_cycle - origin, []).append(f"0{codes[p.line]}")
    lines = [
        "$timescale 1 ns $end",
        f"$comment time 0 is {-origin * ns_per_cycle} ns before the first RS rising edge $end",
        "$scope module trigger $end",
        *(f"$var wire 1 {code} {line} $end" for line, code in codes.items()),
        "$upscope $end",
        "$enddefinitions $end",
        "#0",
        "$dumpvars",
        *(f"0{code}" for code in codes.values()),
        "$end",
    ]
    for cycle in sorted(changes):
        if cycle:
            lines.append(f"#{cycle * ns_per_cycle}")
        lines.extend(sorted(changes[cycle]))  # falling ("0...") before rising at one time
    path.write_text("\n".join(lines) + "\n")
