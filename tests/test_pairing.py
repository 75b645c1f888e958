"""Pairing of trigger edges with RS and GS frames (pure logic, synthetic frames)."""

from __future__ import annotations

import dataclasses

import numpy as np

from calibration.timing_model import ReadoutDirection
from firmware_protocol.messages import Channel, GsMode, SetSchedule
from rig.backends.base import Frame, SensorInfo, ShutterType
from rig.engine.pairing import (
    BAD_GS_FRAME,
    CLOCK_NOT_CONVERGED,
    HOST_BEHIND,
    LATE,
    NO_GS_FRAME,
    NO_RS_FRAME,
    UNPLACED_FRAMES,
    Drop,
    Pair,
    Pairer,
)

TICK_HZ = 10_000_000
PERIOD = 333_333
START = 50_000_000  # 5 s in ticks
L_RS, L_GS = 60.0, 25.0
SCHEDULE = SetSchedule(PERIOD, 1000, 1000, 0, GsMode.PER_FRAME, 2, 0, 0, (0, 80_000), ())
SENSOR = SensorInfo("test", ShutterType.ROLLING, 4, 4, 4, ReadoutDirection.TOP_DOWN, False)
OFFSET_NS = 123_456_789  # host minus device clock


def device_us_of(host_ns: int) -> float:
    return (host_ns - OFFSET_NS) / 1000.0


def frame(seq: int, device_us: float, bad: bool = False) -> Frame:
    host_ns = int(device_us * 1000) + OFFSET_NS
    return Frame(np.zeros((4, 4), np.uint8), seq, host_ns, host_ns, 1000.0, SENSOR, bad=bad)


def rs_frame(f: int, seq: int | None = None, shift_us: float = 0.0, **kw) -> Frame:
    t = (START + f * PERIOD) / 10 + L_RS + shift_us
    return frame(f if seq is None else seq, t, **kw)


def gs_frame(f: int, slot: int, seq: int | None = None, shift_us: float = 0.0, **kw) -> Frame:
    t = (START + f * PERIOD + SCHEDULE.gs_offsets_ticks[slot]) / 10 + L_GS + shift_us
    return frame(2 * f + slot if seq is None else seq, t, **kw)


def pairer() -> Pairer:
    return Pairer(
        SCHEDULE,
        START,
        TICK_HZ,
        L_RS,
        L_GS,
        device_us_of,
        tolerance_us=1000.0,
        deadline_us=200_000.0,
    )


def end_us(frames: int) -> float:
    """Just past the deadline of the last of ``frames`` triggers, before the next one's."""
    return (START + (frames - 1) * PERIOD) / 10 + 201_000.0


def test_complete_frames_make_one_pair_per_slot() -> None:
    p = pairer()
    for f in range(5):
        p.add_frame("rs", rs_frame(f, shift_us=15.0))  # within timestamp jitter
        for slot in (0, 1):
            p.add_frame("gs", gs_frame(f, slot, shift_us=-20.0))
    results = p.poll(end_us(5))
    pairs = [r for r in results if isinstance(r, Pair)]
    assert len(pairs) == 10 and not [r for r in results if isinstance(r, Drop)]
    for pair in pairs:
        assert pair.rs_frame.sequence == pair.frame_index
        assert pair.gs_frame.sequence == 2 * pair.frame_index + pair.slot
        assert (
            pair.gs_trigger_time_us - pair.rs_trigger_time_us
            == SCHEDULE.gs_offsets_ticks[pair.slot] / 10
        )
        assert not pair.rs_time_achieved  # no edge events: times come from the schedule


def test_frames_the_host_queue_lost_are_named_host_behind() -> None:
    # The camera exposed them (true timestamps) but a full queue lost their pixels.
    p = pairer()
    lost = {"lost": HOST_BEHIND}
    p.add_frame("rs", rs_frame(0))
    p.add_frame("gs", dataclasses.replace(gs_frame(0, 0), **lost))
    p.add_frame("gs", gs_frame(0, 1))
    p.add_frame("rs", dataclasses.replace(rs_frame(1), **lost))
    p.add_frame("gs", gs_frame(1, 0))
    p.add_frame("gs", gs_frame(1, 1))
    by_key = {(r.frame_index, r.slot): r for r in p.poll(end_us(2))}
    assert by_key[(0, 0)] == Drop(0, 0, HOST_BEHIND) and isinstance(by_key[(0, 1)], Pair)
    assert by_key[(1, 0)] == Drop(1, 0, HOST_BEHIND) == dataclasses.replace(by_key[(1, 1)], slot=0)
    assert p.drop_reasons[HOST_BEHIND] == 3


def test_a_lost_frames_notice_does_not_make_an_older_late_frame_lost() -> None:
    # The notice comes at once; frame 0's pixels are still being rendered at its deadline.
    p = pairer()
    p.add_frame("rs", dataclasses.replace(rs_frame(1), lost=HOST_BEHIND))
    for f in (0, 1):
        for slot in (0, 1):
            p.add_frame("gs", gs_frame(f, slot))
    by_key = {(r.frame_index, r.slot): r for r in p.poll(end_us(2))}
    assert by_key[(0, 0)] == Drop(0, 0, LATE)  # not no_rs_frame: nothing newer came
    assert by_key[(1, 0)] == Drop(1, 0, HOST_BEHIND)


def test_missing_and_bad_frames_become_drops_with_reasons() -> None:
    p = pairer()
    p.add_frame("rs", rs_frame(0))
    p.add_frame("gs", gs_frame(0, 0))  # slot 1 of frame 0 missing
    p.add_frame("gs", gs_frame(1, 0))
    p.add_frame("gs", gs_frame(1, 1))  # RS frame 1 missing
    p.add_frame("rs", rs_frame(2))
    p.add_frame("gs", gs_frame(2, 0, bad=True))
    p.add_frame("gs", gs_frame(2, 1))
    results = p.poll(end_us(3))
    by_key = {(r.frame_index, r.slot): r for r in results}
    assert isinstance(by_key[(0, 0)], Pair)
    assert by_key[(0, 1)] == Drop(0, 1, NO_GS_FRAME)
    assert by_key[(1, 0)] == Drop(1, 0, NO_RS_FRAME) and by_key[(1, 1)] == Drop(1, 1, NO_RS_FRAME)
    assert by_key[(2, 0)] == Drop(2, 0, BAD_GS_FRAME) and isinstance(by_key[(2, 1)], Pair)
    assert len(results) == 6  # every slot of every trigger accounted for exactly once
    assert p.drop_reasons == {NO_GS_FRAME: 1, NO_RS_FRAME: 2, BAD_GS_FRAME: 1}


def test_frame_between_triggers_is_not_paired() -> None:
    p = pairer()
    p.add_frame("rs", rs_frame(0))
    assert not p.add_frame("gs", gs_frame(0, 0, shift_us=3_000.0))  # 3 ms off every edge
    assert p.stats.unmatched_frames == 1
    assert p.add_frame("gs", gs_frame(0, 1))
    results = p.poll(end_us(1))
    assert Drop(0, 0, NO_GS_FRAME) in results


def test_missing_frames_are_lost_when_newer_ones_came_else_late() -> None:
    p = pairer()
    for f in range(3):
        p.add_frame("rs", rs_frame(f))
    p.add_frame("gs", gs_frame(2, 0))  # GS frames of triggers 0 and 1 never came; 2's did
    results = {(r.frame_index, r.slot): r for r in p.poll(end_us(3))}
    assert results[(0, 0)].reason == NO_GS_FRAME and results[(1, 1)].reason == NO_GS_FRAME
    assert results[(2, 1)].reason == LATE  # nothing newer from the GS camera: behind, not lost
    assert isinstance(results[(2, 0)], Pair)


def test_duplicates_and_late_frames_are_counted_not_paired() -> None:
    p = pairer()
    p.add_frame("rs", rs_frame(0))
    assert not p.add_frame("rs", rs_frame(0))
    assert p.stats.duplicate_frames == 1
    p.poll(end_us(1))
    assert not p.add_frame("gs", gs_frame(0, 0))  # arrives after its trigger was finalised
    assert p.stats.unmatched_frames == 1


def test_edge_events_give_achieved_times() -> None:
    p = pairer()
    p.add_edge(Channel.RS, 0, 0, START + 3)
    p.add_edge(Channel.GS, 0, 1, START + 80_000 + 7)
    p.add_frame("rs", rs_frame(0))
    p.add_frame("gs", gs_frame(0, 0))
    p.add_frame("gs", gs_frame(0, 1))
    pairs = {r.slot: r for r in p.poll(end_us(1)) if isinstance(r, Pair)}
    assert pairs[1].rs_time_achieved and pairs[1].gs_time_achieved
    assert pairs[1].rs_trigger_time_us == (START + 3) / 10
    assert pairs[1].gs_trigger_time_us == (START + 80_007) / 10
    assert not pairs[0].gs_time_achieved  # that edge's event was lost: predicted time


def test_pending_triggers_wait_for_their_deadline() -> None:
    p = pairer()
    p.add_frame("rs", rs_frame(0))
    assert p.poll((START / 10) + 100_000) == []  # before the 200 ms deadline
    assert len(p.poll((START / 10) + 210_000)) == 2


def test_frames_wait_for_the_clock_and_drops_say_why() -> None:
    clock = {"ok": False}
    p = Pairer(
        SCHEDULE,
        START,
        TICK_HZ,
        L_RS,
        L_GS,
        lambda ns: device_us_of(ns) if clock["ok"] else None,
        deadline_us=200_000.0,
    )
    p.add_frame("rs", rs_frame(0))
    p.add_frame("gs", gs_frame(0, 0))
    p.add_frame("rs", rs_frame(1))
    # Trigger 0's deadline passes while the clock still cannot place frames.
    results = p.poll(end_us(1))
    assert {r.reason for r in results} == {CLOCK_NOT_CONVERGED}
    clock["ok"] = True  # converged: the waiting frames of trigger 1 are placed now
    results = p.poll(end_us(2))
    assert [type(r) for r in results] == [Drop, Drop]
    assert {r.reason for r in results} == {LATE}  # RS frame 1 was placed; no GS frame came
    assert p.stats.unmatched_frames == 2  # trigger 0's two frames were placed too late


def test_frames_waiting_for_the_clock_are_bounded() -> None:
    """A long loss of convergence keeps the newest UNPLACED_FRAMES frames, not all of them."""
    clock = {"ok": False}
    p = Pairer(
        SCHEDULE, START, TICK_HZ, L_RS, L_GS,
        lambda ns: device_us_of(ns) if clock["ok"] else None, deadline_us=200_000.0,
    )  # fmt: skip
    triggers = UNPLACED_FRAMES  # three frames each: three times what is kept
    for f in range(triggers):
        p.add_frame("rs", rs_frame(f))
        p.add_frame("gs", gs_frame(f, 0))
        p.add_frame("gs", gs_frame(f, 1))
    clock["ok"] = True
    results = p.poll(end_us(triggers))
    paired = sorted({r.frame_index for r in results if isinstance(r, Pair)})
    kept_triggers = UNPLACED_FRAMES // 3  # whole triggers among the newest frames kept
    assert paired == list(range(triggers - kept_triggers, triggers))
    assert len(results) == 2 * triggers  # the others are accounted as drops


def test_round_robin_has_one_slot_per_frame() -> None:
    schedule = SetSchedule(
        PERIOD, 1000, 1000, 0, GsMode.ROUND_ROBIN, 3, 0, 0, (0, 80_000, 160_000), ()
    )
    p = Pairer(schedule, START, TICK_HZ, L_RS, L_GS, device_us_of, deadline_us=200_000.0)
    results = p.poll(end_us(7))
    assert [(r.frame_index, r.slot) for r in results][:7] == [
        (0, 0),
        (1, 1),
        (2, 2),
        (3, 0),
        (4, 1),
        (5, 2),
        (6, 0),
    ]


def test_finish_accounts_only_for_edges_that_fired() -> None:
    p = pairer()
    for f in range(3):
        p.add_frame("rs", rs_frame(f))
        p.add_frame("gs", gs_frame(f, 0))
    p.add_frame("gs", gs_frame(0, 1))
    p.add_frame("gs", gs_frame(1, 1))
    # STOP between frame 2's RS edge and its second GS edge (offset 8 ms).
    stop_us = (START + 2 * PERIOD) / 10 + 5_000.0
    results = p.finish(stop_us)
    assert sorted((r.frame_index, r.slot) for r in results) == [
        (0, 0),
        (0, 1),
        (1, 0),
        (1, 1),
        (2, 0),
    ]  # frame 2 slot 1 never fired: not a drop
    assert all(isinstance(r, Pair) for r in results)
    assert p.triggers_finalised == 3


def test_frames_too_late_for_their_trigger_are_no_latency_error() -> None:
    """Frames that come after their triggers' deadline (a loaded host) are measured against
    their own trigger's scheduled time: on time they tell nothing, 2 ms late they tell 2 ms."""
    from rig.engine.pairing import OFFSET_FRAMES

    for shift_us, told in ((0.0, None), (2_060.0, 2_060.0)):
        p = pairer()
        frames = OFFSET_FRAMES + 5
        p.poll(end_us(frames))  # every trigger finalised before any frame came
        for f in range(frames):
            assert not p.add_frame("rs", rs_frame(f, shift_us=shift_us))
        offset = p.late_offset()
        if told is None:
            assert offset is None
        else:
            assert offset is not None and abs(offset.offset_us - told) < 1
