"""Building schedules from microseconds, the validation rules and the edges a schedule produces."""

from __future__ import annotations

import pytest

from firmware_protocol.messages import Channel, GsMode, NackCode, SetSchedule
from firmware_protocol.schedule import (
    NO_INDEX,
    Capabilities,
    build_schedule,
    earliest_offset_ticks,
    frame_edges,
    validate_schedule,
)

CAPS = Capabilities(
    tick_hz=10_000_000,
    min_pulse_ticks=10,
    max_gs_offsets=8,
    max_led_pulses=16,
    has_led=True,
    strobe_inputs=2,
    trigger_channels=3,
)
PERIOD = 333_333  # 30 fps at 10 MHz


def schedule(
    *,
    period: int = PERIOD,
    rs_pulse: int = 1_000,
    gs_pulse: int = 1_000,
    led_pulse: int = 20,
    mode: int = GsMode.PER_FRAME,
    gs: tuple[int, ...] = (0, 50_000, 100_000),
    led: tuple[int, ...] = (),
) -> SetSchedule:
    return SetSchedule(period, rs_pulse, gs_pulse, led_pulse, mode, len(gs), len(led), 0, gs, led)


def test_valid_schedules_pass() -> None:
    assert validate_schedule(schedule(), CAPS) is None
    assert validate_schedule(schedule(gs=(-150_000, 0, 150_000)), CAPS) is None
    assert validate_schedule(schedule(mode=GsMode.ROUND_ROBIN, gs=(0, 0, 0)), CAPS) is None
    assert validate_schedule(schedule(gs=(), led=tuple(range(0, 16_000, 1000))), CAPS) is None


@pytest.mark.parametrize(
    ("kwargs", "code", "index", "value", "limit"),
    [
        ({"rs_pulse": 5}, NackCode.RS_PULSE_INVALID, NO_INDEX, 5, 10),
        ({"period": 1_005}, NackCode.PERIOD_TOO_SHORT, NO_INDEX, 1_005, 1_010),
        ({"mode": 2}, NackCode.BAD_GS_MODE, NO_INDEX, 2, 1),
        ({"gs": tuple(range(0, 90_000, 10_000))}, NackCode.TOO_MANY_GS_OFFSETS, NO_INDEX, 9, 8),
        ({"gs_pulse": 9}, NackCode.GS_PULSE_INVALID, NO_INDEX, 9, 10),
        ({"gs": (0, PERIOD)}, NackCode.GS_OFFSET_OUT_OF_RANGE, 1, PERIOD, PERIOD - 1),
        ({"gs": (-PERIOD, 0)}, NackCode.GS_OFFSET_OUT_OF_RANGE, 0, -PERIOD, PERIOD - 1),
        ({"gs": (0, 1_009)}, NackCode.GS_OFFSETS_TOO_CLOSE, 1, 1_009, 1_010),
        ({"gs": (0, 50_000, 20_000)}, NackCode.GS_OFFSETS_TOO_CLOSE, 2, -30_000, 1_010),
        # Last pulse of frame f against the first of frame f+1.
        ({"gs": (-200_000, 132_500)}, NackCode.GS_OFFSETS_TOO_CLOSE, 0, 833, 1_010),
        (
            {"mode": GsMode.ROUND_ROBIN, "gs": (300_000, -33_000)},
            NackCode.GS_OFFSETS_TOO_CLOSE,
            0,
            333,
            1_010,
        ),
        ({"gs": (), "led": tuple(range(17))}, NackCode.TOO_MANY_LED_PULSES, NO_INDEX, 17, 16),
        ({"gs": (), "led": (0,), "led_pulse": 3}, NackCode.LED_PULSE_INVALID, NO_INDEX, 3, 10),
        (
            {"gs": (), "led": (0, PERIOD + 1)},
            NackCode.LED_OFFSET_OUT_OF_RANGE,
            1,
            PERIOD + 1,
            PERIOD - 1,
        ),
    ],
)
def test_each_violation_is_named(kwargs, code, index, value, limit) -> None:
    violation = validate_schedule(schedule(**kwargs), CAPS)
    assert violation is not None
    assert (violation.code, violation.field_index, violation.value, violation.limit) == (
        code,
        index,
        value,
        limit,
    )
    assert str(value) in violation.describe() and str(limit) in violation.describe()


def test_led_refused_without_led_output() -> None:
    caps = Capabilities(**{**CAPS.__dict__, "has_led": False})
    violation = validate_schedule(schedule(led=(0,)), caps)
    assert violation is not None and violation.code == NackCode.LED_UNSUPPORTED


def test_per_frame_edges() -> None:
    s = schedule(gs=(-2_000, 50_000), led=(100, 200))
    edges = frame_edges(s, start_time_ticks=1_000_000, frame_index=3)
    rs = 1_000_000 + 3 * PERIOD
    assert [(e.channel, e.slot, e.device_time_ticks) for e in edges] == [
        (Channel.GS, 0, rs - 2_000),
        (Channel.RS, 0, rs),
        (Channel.LED, 1, rs + 200),  # frame 3 of a two-pulse LED sweep: pulse 1
        (Channel.GS, 1, rs + 50_000),
    ]
    assert all(e.frame_index == 3 for e in edges)
    assert earliest_offset_ticks(s) == -2_000


def test_round_robin_edges_cycle_through_offsets() -> None:
    s = schedule(mode=GsMode.ROUND_ROBIN, gs=(0, 80_000, 160_000))
    slots = []
    for f in range(7):
        gs_edges = [e for e in frame_edges(s, 0, f) if e.channel == Channel.GS]
        assert len(gs_edges) == 1
        assert gs_edges[0].device_time_ticks == f * PERIOD + s.gs_offsets_ticks[f % 3]
        slots.append(gs_edges[0].slot)
    assert slots == [0, 1, 2, 0, 1, 2, 0]


def test_build_schedule_rounds_microseconds_to_ticks() -> None:
    s = build_schedule(
        tick_hz=CAPS.tick_hz,
        period_us=1e6 / 30,
        rs_pulse_us=100.0,
        gs_pulse_us=100.0,
        gs_offsets_us=(-200.04, 5_000.06),
        gs_mode=GsMode.ROUND_ROBIN,
        led_pulse_us=200.0,
        led_offsets_us=(1_000.0, 2_000.0, 3_000.0),
    )
    assert s == SetSchedule(
        333_333,
        1_000,
        1_000,
        2_000,
        GsMode.ROUND_ROBIN,
        2,
        3,
        0,
        (-2_000, 50_001),
        (10_000, 20_000, 30_000),
    )
    assert validate_schedule(s, CAPS) is None


def test_build_schedule_without_led_has_no_led_pulse() -> None:
    s = build_schedule(
        tick_hz=CAPS.tick_hz,
        period_us=20_000.0,
        rs_pulse_us=100.0,
        gs_pulse_us=100.0,
        gs_offsets_us=(),
        led_pulse_us=200.0,
    )
    assert (s.led_pulse_ticks, s.led_count, s.gs_count) == (0, 0, 0)


@pytest.mark.parametrize("ticks", [1, 333_333, 123_456_789, -98_765])
def test_build_schedule_keeps_whole_ticks_given_in_microseconds(ticks: int) -> None:
    # The solver hands whole ticks over as microseconds: they must come back unchanged.
    tick_hz = 24_000_000
    s = build_schedule(
        tick_hz=tick_hz,
        period_us=abs(ticks) * 1e6 / tick_hz,
        rs_pulse_us=0.0,
        gs_pulse_us=0.0,
        gs_offsets_us=(ticks * 1e6 / tick_hz,),
    )
    assert s.rs_period_ticks == abs(ticks) and s.gs_offsets_ticks == (ticks,)
