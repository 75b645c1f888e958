"""The firmware's PIO programs in the PIO emulator: every edge on its exact cycle.

Counts are scaled down (the emulator runs about 50 000 cycles per second): periods of
a few thousand cycles instead of a few million.
"""

import ast
import random

import adafruit_pioasm
import pytest

from firmware_protocol.messages import Channel, GsMode, SetSchedule
from firmware_protocol.pio_trace import (
    assemble,
    firmware_module,
    run_strobe,
    trace_aligned,
    trace_schedule,
)
from firmware_protocol.schedule import frame_edges

fw_programs = firmware_module("pio_programs")
fw_plan = firmware_module("pio_plan")
fw_ticks = firmware_module("ticks")
CYCLES = fw_ticks.CYCLES_PER_TICK
LINE = {Channel.RS: "rs", Channel.GS: "gs", Channel.LED: "led"}


def _expected(schedule: SetSchedule, frames: int, duration_cycles: int):
    """Pulses the host's schedule semantics say the lines carry, in cycles."""
    out = []
    for f in range(frames):
        for e in frame_edges(schedule, 0, f):
            rise = e.device_time_ticks * CYCLES
            if rise < duration_cycles:
                out.append((LINE[e.channel], rise, rise + e.pulse_ticks * CYCLES))
    return sorted(out, key=lambda p: (p[1], p[0]))


def _fields(schedule: SetSchedule) -> dict:
    return schedule.fields_dict()


SCHEDULES = {
    "rs-only": SetSchedule(2_000, 250, 0, 0, GsMode.PER_FRAME, 0, 0, 0, (), ()),
    "per-frame-negative-offset": SetSchedule(
        2_000, 250, 150, 0, GsMode.PER_FRAME, 3, 0, 0, (-500, 0, 925), ()
    ),
    "round-robin-negative": SetSchedule(
        1_500, 200, 125, 0, GsMode.ROUND_ROBIN, 3, 0, 0, (-175, 275, 750), ()
    ),
    "led-sweep-with-gs": SetSchedule(
        1_500, 200, 125, 125, GsMode.PER_FRAME, 1, 3, 0, (-300,), (0, 325, -750)
    ),
    "late-offsets": SetSchedule(
        1_500, 200, 125, 125, GsMode.PER_FRAME, 2, 2, 0, (400, 1_000), (300, 900)
    ),
}


@pytest.mark.parametrize("name", SCHEDULES)
def test_every_edge_on_its_exact_cycle(name):
    schedule = SCHEDULES[name]
    frames = 4 if schedule.gs_mode == GsMode.PER_FRAME else 6
    duration = frames * schedule.rs_period_ticks * CYCLES
    traced = [
        (p.line, p.rising_cycle, p.falling_cycle)
        for p in trace_schedule(_fields(schedule), duration)
    ]
    assert traced == _expected(schedule, frames + 1, duration)
    assert traced[0][1] <= 0 and any(p[0] == "rs" and p[1] == 0 for p in traced)


ALIGNED = [name for name in SCHEDULES if SCHEDULES[name].gs_count or SCHEDULES[name].led_count]


@pytest.mark.parametrize("name", ALIGNED)
def test_sequencers_started_on_a_running_rs_train_land_on_the_exact_cycles(name):
    """GS/LED enabled anywhere in the window before their reference RS edge: the same
    edges, to the cycle, as a fresh start of the whole schedule (2-cycle synchroniser)."""
    schedule = SCHEDULES[name]
    fields = _fields(schedule)
    frames = 4 if schedule.gs_mode == GsMode.PER_FRAME else 6
    period = schedule.rs_period_ticks * CYCLES
    duration = frames * period
    train_frames = 2
    run_first = fw_plan.min_first_rise_cycle(fields) + train_frames * period
    reference = run_first - fw_plan.reference_lead_cycles(fields)
    expected = _expected(schedule, frames + 1, duration)
    for enable in (reference - period - 1, reference - period // 2, reference - 2):
        traced = [
            (p.line, p.rising_cycle, p.falling_cycle)
            for p in trace_aligned(fields, duration, train_frames, enable)
        ]
        assert traced == expected, enable
    # One cycle later the sequencers count from the next RS edge: one period late.
    late = trace_aligned(fields, duration, train_frames, reference - 1)
    first_gs_or_led = min(p.rising_cycle for p in late if p.line != "rs")
    assert first_gs_or_led == min(p[1] for p in expected if p[0] != "rs") + period


def test_the_reference_rs_edge_precedes_every_early_pulse():
    per_frame = _fields(SCHEDULES["per-frame-negative-offset"])
    assert fw_plan.reference_lead_cycles(per_frame) == per_frame["rs_period_ticks"] * CYCLES
    assert fw_plan.reference_lead_cycles(_fields(SCHEDULES["late-offsets"])) == 0


def test_strobe_timestamps_within_one_cycle_of_the_edge():
    rng = random.Random(11)
    edges, t = [], 40
    for _ in range(14):
        t += rng.randrange(7, 90)
        edges.append(t)
    measured = run_strobe(edges, edges[-1] + 20)
    assert len(measured) == len(edges)
    assert all(0 <= m - e <= 1 for m, e in zip(measured, edges, strict=True)), (measured, edges)


def test_strobe_counter_wrap_costs_nothing():
    """Every ``jmp x--`` falls through to its own target: X wrapping changes no timing."""
    program = assemble("strobe_timestamps")
    decrementing = 0
    for address, word in enumerate(program.words):
        if word >> 13 == 0 and (word >> 5) & 0x7 == 0b010:  # jmp x--
            decrementing += 1
            fall_through = program.wrap_target if address == program.wrap_top else address + 1
            assert word & 0x1F == fall_through, address
    assert decrementing == 6


def test_unwrap_down_counter_picks_the_wrap_from_the_timer_estimate():
    unwrap = fw_ticks.unwrap_down_counter
    assert unwrap(0xFFFFFFFF - 5, 3) == 5
    count = 3 * (1 << 32) + 12345
    raw = 0xFFFFFFFF - (count & 0xFFFFFFFF)
    assert unwrap(raw, count - 1_000_000) == count
    assert unwrap(raw, count + 1_000_000) == count


def _pioasm_from_asm_pio(source: str) -> str:
    """pioasm text of an ``@rp2.asm_pio`` function source, read back with ``ast``."""
    function = ast.parse(source).body[0]
    decorator = ast.unparse(function.decorator_list[0])
    lines = [".side_set 1"] if "sideset_init" in decorator else []
    conditions = {"x_dec": "x--", "y_dec": "y--", "pin": "pin", "not_x": "!x", "not_y": "!y"}
    for statement in function.body:
        call = statement.value
        side = ""
        if isinstance(call.func, ast.Attribute) and call.func.attr == "side":
            side = f" side {call.args[0].value}"
            call = call.func.value
        name = call.func.id
        args = call.args
        if name == "label":
            lines.append(f"{args[0].value}:")
        elif name == "wrap_target":
            lines.append(".wrap_target")
        elif name == "wrap":
            lines.append(".wrap")
        elif name == "jmp":
            target = args[-1].value
            condition = f"{conditions[args[0].id]} " if len(args) == 2 else ""
            lines.append(f"jmp {condition}{target}{side}")
        elif name == "mov":
            source_arg = args[1]
            src = f"~{source_arg.args[0].id}" if isinstance(source_arg, ast.Call) else source_arg.id
            lines.append(f"mov {args[0].id}, {src}{side}")
        else:
            operands = [str(a.value) if isinstance(a, ast.Constant) else a.id for a in args]
            lines.append(f"{name} {', '.join(operands)}{side}")
    return "\n".join(lines)


@pytest.mark.parametrize("name", sorted(fw_programs.PROGRAMS))
def test_pioasm_words_equal_the_firmware_asm_pio_programs(name):
    source = fw_programs.asm_pio_source(name)
    compile(source, name, "exec")
    from_firmware = adafruit_pioasm.Program(_pioasm_from_asm_pio(source))
    direct = assemble(name)
    assert tuple(from_firmware.assembled) == direct.words
    assert from_firmware.pio_kwargs.get("wrap") == direct.wrap_top
    assert from_firmware.pio_kwargs.get("wrap_target") == direct.wrap_target
    assert len(direct.words) > 5
