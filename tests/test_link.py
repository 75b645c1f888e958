"""The link against the simulated MCU over a real pseudo-terminal."""

from __future__ import annotations

import os
import select
import threading
import time
import zlib

import pytest

from firmware_protocol.errors import (
    IncompatibleProtocolError,
    LinkError,
    LinkTimeoutError,
    McuResetError,
    NackError,
)
from firmware_protocol.link import EventRecord, McuLink, ResetNotice, open_link
from firmware_protocol.messages import (
    PROTOCOL_VERSION,
    Arm,
    Boot,
    Channel,
    GsMode,
    NackCode,
    ResetCounters,
    ScheduleAck,
    SetSchedule,
    Start,
    Stop,
    TriggerEdge,
    encode_body,
)
from rig.backends.sim.mcu import SimMcu, SimMcuConfig
from tests.support import pty_pair, wait_for

PERIOD = 50_000  # 200 Hz at 10 MHz: plenty of events in little time


def _schedule(gs_offsets: tuple[int, ...] = (0, 20_000)) -> SetSchedule:
    return SetSchedule(PERIOD, 500, 500, 0, GsMode.PER_FRAME, len(gs_offsets), 0, 0, gs_offsets, ())


def _drain(link: McuLink, quiet_s: float = 0.3) -> list:
    items = []
    while (item := link.get_event(quiet_s)) is not None:
        items.append(item)
    return items


def test_handshake_reports_info() -> None:
    with SimMcu(SimMcuConfig(seed=3)) as sim:
        link = open_link(sim.port)
        try:
            assert link.info.boot_id == sim.boot_id
            assert link.info.protocol_version == PROTOCOL_VERSION == 2
            assert link.info.capabilities.tick_hz == 10_000_000
        finally:
            link.close()


def test_schedule_runs_and_events_match_the_edges_produced() -> None:
    edges_on_lines = []
    with SimMcu(SimMcuConfig(seed=4)) as sim:
        sim.add_trigger_listener(edges_on_lines.append)
        link = open_link(sim.port)
        try:
            link.request(_schedule((-5_000, 20_000)))
            link.request(Arm())
            start = link.request(Start(0)).message.start_time_ticks
            time.sleep(0.25)
            counts = link.request(Stop()).message
            events = [e for e in _drain(link) if isinstance(e, EventRecord)]
        finally:
            link.close()
    edges = [e.message for e in events if isinstance(e.message, TriggerEdge)]
    assert len(edges) == counts.rs_edges + counts.gs_edges == len(edges_on_lines)
    # STOP may fall between a frame's GS edges (or after the next frame's early GS edge).
    assert counts.rs_edges >= 40 and abs(counts.gs_edges - 2 * counts.rs_edges) <= 1
    rs = [e for e in edges if e.channel == Channel.RS]
    assert [e.device_time_ticks for e in rs] == [start + i * PERIOD for i in range(len(rs))]
    gs = [e for e in edges if e.channel == Channel.GS]
    for edge in gs:
        offset = (-5_000, 20_000)[edge.slot]
        assert edge.device_time_ticks == start + edge.frame_index * PERIOD + offset


def test_refusals_carry_code_index_and_values() -> None:
    with SimMcu(SimMcuConfig(seed=5)) as sim:
        link = open_link(sim.port)
        try:
            with pytest.raises(NackError, match="NO_SCHEDULE") as info:
                link.request(Arm())
            assert info.value.code == NackCode.NO_SCHEDULE
            with pytest.raises(NackError, match="GS_OFFSETS_TOO_CLOSE") as info:
                link.request(_schedule((0, 505)))
            assert (info.value.field_index, info.value.value, info.value.limit) == (1, 505, 510)
            with pytest.raises(NackError, match="BAD_STATE"):
                link.request(Start(0))
            link.request(_schedule())
            link.request(Arm())
            with pytest.raises(NackError, match="START_TIME_IN_PAST"):
                link.request(Start(1))
        finally:
            link.close()


def test_thousand_commands_through_a_noisy_link(monkeypatch) -> None:
    """2 % of bytes corrupted and 0.5 % dropped, both ways: every command completes once."""
    from rig.backends.sim import mcu

    # The truth keeps every event: phase 2 streams them for as long as the pings take.
    monkeypatch.setattr(mcu, "TRUTH_HISTORY", 1_000_000)
    config = SimMcuConfig(corrupt_rate=0.02, drop_rate=0.005, seed=11)
    with SimMcu(config) as sim:
        link = open_link(sim.port, attempt_timeout_s=0.01)
        try:
            for i in range(500):  # phase 1: state-changing commands while stopped
                if i % 5 == 0:
                    schedule = _schedule((0, 10_000 + i))
                    ack = link.request(schedule).message
                    assert isinstance(ack, ScheduleAck)
                    assert ack.schedule_crc32 == zlib.crc32(encode_body(schedule))
                elif i % 5 == 1:
                    link.request(Arm())
                elif i % 5 == 2:
                    link.request(ResetCounters())
                else:
                    link.ping()
            link.request(_schedule())
            link.request(Arm())
            link.request(Start(0))
            for _ in range(496):  # phase 2: pings while events stream
                link.ping()
            link.request(Stop())
            events = [e for e in _drain(link) if isinstance(e, EventRecord)]
            stats = link.stats
        finally:
            link.close()
    truth = sim.truth
    assert stats.commands == 1001  # HELLO + 1000
    assert sum(truth.applied.values()) == 1001
    assert set(truth.applied.values()) == {1}, "a command was applied twice"
    assert stats.retransmits > 50 and truth.duplicates > 10  # the faults really bit
    # Lost events are counted, not invented: every event received is one the MCU sent,
    # and received + lost accounts for every seq up to the last one received.
    emitted = dict(truth.events_emitted)
    assert all(emitted[e.seq] == e.message for e in events)
    assert events and stats.events_lost > 0
    # The power-up BOOT event (seq 0) went out before the host opened the port.
    first_seq = min(seq for seq, message in emitted.items() if not isinstance(message, Boot))
    assert len(events) + stats.events_lost == events[-1].seq - first_seq + 1


def test_reset_is_detected_from_reply_and_boot_event() -> None:
    with SimMcu(SimMcuConfig(seed=6)) as sim:
        link = open_link(sim.port)
        try:
            old_boot = link.info.boot_id
            sim.reset()
            assert wait_for(lambda: link.stats.resets_detected == 1, 2.0)
            notice = next(e for e in _drain(link, 0.1) if isinstance(e, ResetNotice))
            assert notice.old_boot_id == old_boot and notice.new_boot_id == sim.boot_id
            with pytest.raises(McuResetError, match="MCU reset detected"):
                link.ping()
            info = link.handshake()
            assert info.boot_id == sim.boot_id != old_boot
            link.ping()  # the link works again after the new handshake
        finally:
            link.close()


def test_reset_with_lost_boot_event_is_detected_from_reply() -> None:
    with SimMcu(SimMcuConfig(seed=7)) as sim:
        link = open_link(sim.port)
        try:
            sim.config.drop_rate = 1.0  # the BOOT event is lost on the wire
            sim.reset()
            time.sleep(0.1)
            sim.config.drop_rate = 0.0
            with pytest.raises(McuResetError, match="new boot id"):
                link.ping()
        finally:
            link.close()


def test_event_numbering_restart_means_reset() -> None:
    with SimMcu(SimMcuConfig(seed=8)) as sim:
        link = open_link(sim.port)
        try:
            link.request(_schedule())
            link.request(Arm())
            link.request(Start(0))
            assert wait_for(lambda: link.stats.events_received > 20, 2.0)
            sim.config.drop_rate = 1.0
            sim.reset()  # the BOOT event (seq 0) is lost on the wire
            time.sleep(0.05)
            sim.config.drop_rate = 0.0
            assert link.stats.resets_detected == 0
            sim.strobe_edge(0, True, sim.device_ticks_at(time.monotonic_ns()))  # seq 1
            assert wait_for(lambda: link.stats.resets_detected == 1, 1.0)
            notice = [e for e in _drain(link, 0.1) if isinstance(e, ResetNotice)]
            assert len(notice) == 1 and "numbering restarted" in notice[0].reason
        finally:
            link.close()


def test_incompatible_protocol_version_is_refused() -> None:
    with (
        SimMcu(SimMcuConfig(protocol_version=1, seed=9)) as sim,
        pytest.raises(IncompatibleProtocolError, match="version 1.*version 2"),
    ):
        open_link(sim.port)


def test_missing_port_fails_fast_and_names_it() -> None:
    started = time.monotonic()
    with pytest.raises(LinkError, match="/dev/ttyNOPE0"):
        open_link("/dev/ttyNOPE0")
    assert time.monotonic() - started < 1.0


def test_silent_port_times_out_with_advice() -> None:
    master, path = pty_pair()
    try:
        started = time.monotonic()
        with pytest.raises(LinkTimeoutError, match="not acknowledged.*powered"):
            open_link(path, command_timeout_s=1.0)
        assert time.monotonic() - started < 2.0
    finally:
        os.close(master)


def test_garbage_port_is_recognised_as_not_an_mcu() -> None:
    master, path = pty_pair()
    stop = threading.Event()

    def babble() -> None:
        while not stop.is_set():
            os.write(master, b"Hello from a console! >\r\n\x00" + os.urandom(64))
            time.sleep(0.01)

    thread = threading.Thread(target=babble, daemon=True)
    thread.start()
    try:
        started = time.monotonic()
        with pytest.raises(LinkError, match="no valid frame"):
            open_link(path, command_timeout_s=1.0)
        assert time.monotonic() - started < 2.0
    finally:
        stop.set()
        thread.join()
        os.close(master)


def test_stalled_mcu_times_out_then_recovers() -> None:
    with SimMcu(SimMcuConfig(seed=10)) as sim:
        link = open_link(sim.port, command_timeout_s=0.3)
        try:
            sim.stall(0.6)
            with pytest.raises(LinkTimeoutError):
                link.ping()
            time.sleep(0.4)
            link.ping()
        finally:
            link.close()


def test_board_at_the_micropython_repl_is_named() -> None:
    """A pty that answers like the MicroPython REPL: banner, echo, prompt."""
    master, path = pty_pair()
    stop = threading.Event()

    def repl() -> None:
        while not stop.is_set():
            ready, _, _ = select.select([master], [], [], 0.05)
            try:
                typed = os.read(master, 256) if ready else b""
            except OSError:  # nobody has the port open yet
                time.sleep(0.01)
                continue
            if typed:  # echo, then a syntax error and the prompt (a frame is not Python)
                os.write(master, typed.replace(b"\x00", b"") + b"\r\n")
                os.write(master, b"SyntaxError: invalid syntax\r\n>>> ")

    thread = threading.Thread(target=repl, daemon=True)
    thread.start()
    try:
        started = time.monotonic()
        with pytest.raises(LinkError, match="at the MicroPython REPL, not running the firmware"):
            open_link(path, command_timeout_s=2.0)
        assert time.monotonic() - started < 0.5  # named after the first attempt, not the timeout
    finally:
        stop.set()
        thread.join()
        os.close(master)
