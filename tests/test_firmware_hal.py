"""``hal_rp2.py`` and ``main.py``, unchanged, against a model of MicroPython's rp2 port.

``firmware/host_tools/rp2_model.py`` models what the HAL relies on (PIO state machines
running their real words in pioemu, DMA channels, the timer, GPIO pads, USB CDC, the
watchdog), each behaviour from MicroPython's source or the RP2040 datasheet. The tests
drive the HAL directly or run the main loop with a scripted host on the modelled USB port,
and look at the modelled pins. Periods are short (a few hundred microseconds) to keep
the emulation fast.
"""

import shutil
import sys

import adafruit_pioasm
import pytest

from firmware_protocol.errors import MessageError
from firmware_protocol.framing import decode_frame_body, encode_frame
from firmware_protocol.messages import (
    Arm,
    Boot,
    Channel,
    ErrorEvent,
    Flags,
    GsMode,
    Hello,
    Info,
    McuErrorCode,
    Nack,
    NackCode,
    Ping,
    Pong,
    SetSchedule,
    Start,
    StartAck,
    Stop,
    StopAck,
    StopFlags,
    StrobeEdge,
    TriggerEdge,
    decode_payload,
    encode_payload,
)
from firmware_protocol.pio_trace import FIRMWARE_DIR, firmware_module, run_strobe, trace_schedule
from firmware_protocol.schedule import frame_edges
from tests.test_firmware_device import _run_micropython

sys.path.insert(0, str(FIRMWARE_DIR.parent / "host_tools"))
import rp2_model  # noqa: E402 (the host tools are not a package)

fw_ticks = firmware_module("ticks")
fw_programs = firmware_module("pio_programs")
US = fw_ticks.TICKS_PER_US
CYCLES = fw_ticks.CYCLES_PER_TICK
RS, GS, LED = 2, 3, 4
OUTPUTS = (RS, GS, LED)
SCHEDULE = SetSchedule(
    rs_period_ticks=250 * US,
    rs_pulse_ticks=10 * US,
    gs_pulse_ticks=5 * US,
    led_pulse_ticks=4 * US,
    gs_mode=GsMode.PER_FRAME,
    gs_count=2,
    led_count=2,
    reserved=0,
    gs_offsets_ticks=(-20 * US, 80 * US),
    led_offsets_ticks=(0, 120 * US),
)
FIELDS = SCHEDULE.fields_dict()
EVENTS = (TriggerEdge, StrobeEdge, ErrorEvent, Boot)
PERIOD = SCHEDULE.rs_period_ticks


@pytest.fixture
def board():
    return rp2_model.Board()


@pytest.fixture
def firmware(board):
    with rp2_model.firmware(board) as modules:
        yield modules


def _wait_us(board, us):
    board.modules["time"].sleep_us(us)


def _wait_until(board, ticks):
    _wait_us(board, max(0, ticks - board.now_us() * US) // US + 1)


def _start(hal, board, start_ticks):
    """``hal.start`` and the service calls until the outputs start; their lateness."""
    hal.start(FIELDS, start_ticks)
    return _start_service_only(hal, board)


def _start_service_only(hal, board):
    for _ in range(100_000):
        late = hal.service()
        if late is not None:
            return late
        _wait_us(board, 20)
    raise AssertionError("the outputs never started")


def _rises_ticks(board, pin, after_ticks=0):
    return [c for c in board.rising_edges(pin) if c > after_ticks]


class Host:
    """The host end of the modelled USB port: numbered commands out, frames back."""

    def __init__(self, board):
        self.board = board
        self.seq = 0
        self.undecodable = 0
        self._pending = b""

    def send(self, message, flags=Flags.NONE, resend=False):
        self.seq += 0 if resend else 1
        self.board.usb.host_send(encode_frame(encode_payload(message, self.seq, flags)))
        return self.seq

    def request(self, loop, message):
        """Send ``message`` until its reply comes, resending on a garbled frame or a
        BAD_FRAME NACK as the host link does; ``(reply, every packet received)``."""
        self.send(message)
        received = []
        for _attempt in range(5):
            _run(loop, self.board, 1_000)
            received += self.packets(strict=False)
            for packet in received:
                if packet.seq == self.seq and not isinstance(packet.message, EVENTS):
                    return packet.message, received
            self.send(message, Flags.RETRANSMIT, resend=True)
        raise AssertionError(f"no reply to {message!r}")

    def discard_input(self):
        """What the host had received and not read is gone (the port was closed)."""
        self.board.usb.to_host.clear()
        self._pending = b""

    def packets(self, strict=True):
        """Every frame received since the last call, decoded (undecodable ones skipped
        unless ``strict``)."""
        data = self._pending + bytes(self.board.usb.to_host)
        self.board.usb.to_host.clear()
        *chunks, self._pending = data.split(b"\x00")
        packets = []
        for chunk in chunks:
            if not chunk:
                continue
            try:
                packets.append(decode_payload(decode_frame_body(chunk)))
            except MessageError:
                if strict:
                    raise
                self.undecodable += 1
        return packets


def _run(loop, board, us):
    end = board.cycle + us * rp2_model.CYCLES_PER_US
    while board.cycle < end:
        loop.turn()


def _started(firmware, board):
    """The firmware's main loop and a host that sent it HELLO, the schedule, ARM and START."""
    _hal, main = firmware
    loop = main.MainLoop()
    host = Host(board)
    for message in (Hello(2, 1), SCHEDULE, Arm(), Start(0)):
        host.send(message)
    return loop, host


def _of(packets, kind):
    return [p.message for p in packets if isinstance(p.message, kind)]


# -- the model against the references -------------------------------------------------------


@pytest.mark.parametrize("name", sorted(fw_programs.PROGRAMS))
def test_the_models_asm_pio_assembles_the_firmware_source_like_pioasm(firmware, name):
    hal, _main = firmware
    program = hal.build_program(name)
    reference = adafruit_pioasm.Program(fw_programs.PROGRAMS[name])
    assert program.words == list(reference.assembled)
    assert program.wrap_target == reference.pio_kwargs.get("wrap_target", 0)
    assert program.wrap_top == reference.pio_kwargs["wrap"]


def test_the_model_runs_the_output_programs_like_plain_pioemu(firmware, board):
    """The model skips counting loops and stalls; the edges are those pio_trace gets by
    stepping every cycle."""
    hal, _main = firmware
    rp2 = hal.Rp2Hal()
    short = SetSchedule(5_000, 250, 125, 125, GsMode.PER_FRAME, 2, 2, 0, (-500, 1_500), (0, 2_500))
    start = (board.now_us() + 2_000) * US
    rp2.start(short.fields_dict(), start)
    _start_service_only(rp2, board)
    _wait_until(board, start + 3 * short.rs_period_ticks)
    first = _rises_ticks(board, RS)[0]
    got = sorted(
        (name, c - first)
        for name, pin in (("rs", RS), ("gs", GS), ("led", LED))
        for c in board.rising_edges(pin)
        if c - first < 2 * short.rs_period_ticks
    )
    traced = trace_schedule(short.fields_dict(), 2 * short.rs_period_ticks)
    assert got == sorted((p.line, p.rising_cycle) for p in traced)


def test_strobe_edges_through_the_dma_rings_match_the_timestamper_in_pioemu(firmware, board):
    hal, _main = firmware
    rp2 = hal.Rp2Hal()
    (origin, _pio, _value), *_ = [w for w in board.ctrl_writes if w[1] == 1]
    local = [400 + 37 * i + (i % 3) for i in range(20)]
    board.drive_input(6, [(origin + c, (i + 1) % 2) for i, c in enumerate(local)])
    _wait_us(board, 20)
    edges, lost = rp2.strobe_edges(100)
    assert lost == [0, 0]
    assert [rising for _input, rising, _ticks in edges] == [i % 2 == 0 for i in range(20)]
    # pioemu has no input synchroniser: it sees every edge 2 cycles late.
    sync = hal.INPUT_SYNC_CYCLES
    reference = [c - sync for c in run_strobe([c + sync for c in local], local[-1] + 40)]
    measured = [ticks - rp2._strobe_start_us * US for _input, _rising, ticks in edges]
    assert measured == reference
    assert board.gpio[6].pull == board.gpio[7].pull == 2  # explicit pull-downs


# -- defect 1: the second START after a STOP ------------------------------------------------


def test_start_stop_a_hundred_times_with_gs_and_led_pulses(firmware, board):
    """STOP aborts the DMA channels (``DMA.close`` would leave them running and the next
    ``put`` into the cleared FIFO would wait forever); every output is low after each."""
    hal, _main = firmware
    rp2 = hal.Rp2Hal()
    for cycle in range(100):
        start = (board.now_us() + 1_200) * US
        assert _start(rp2, board, start) == 0, cycle
        _wait_until(board, start + PERIOD + PERIOD // 2)
        stopped = rp2.stop()
        assert [board.level(pin) for pin in OUTPUTS] == [0, 0, 0], cycle
        assert len(_rises_ticks(board, GS, start - PERIOD)) == 4, cycle
        assert len(_rises_ticks(board, LED, start - PERIOD)) == 2, cycle
        assert not _rises_ticks(board, RS, stopped) and not rp2.rs_train_running()
    assert not any(ch.busy for ch in board.dma.channels[:4])


def _close_only(ring):
    """The stop before the fix (4612850^ ``_DmaRing.close``): ``DMA.close()``, which on
    MicroPython 1.22-1.27 only unclaims a channel; each START then claimed two channels
    anew (the lowest free ones: the same two)."""
    ring.reload.close()
    ring.data.close()
    ring.__init__((ring._txf - 0x50200010) // 4)


def _rings(rp2):
    return [sequencer._ring for sequencer in rp2._sequencers]


def test_before_the_fix_the_second_start_hangs(firmware, board, monkeypatch):
    """Defect 1 without its fix: the closed channels keep feeding the cleared FIFO, and
    the next START's ``put`` of the prologue waits forever."""
    hal, _main = firmware
    monkeypatch.setattr(hal._DmaRing, "abort", _close_only)
    rp2 = hal.Rp2Hal()
    start = (board.now_us() + 1_200) * US
    assert _start(rp2, board, start) == 0
    _wait_until(board, start + PERIOD + PERIOD // 2)
    rp2.stop()
    assert [board.dma.channels[r.data.channel].busy for r in _rings(rp2)] == [True, True]  # on
    with pytest.raises(rp2_model.WouldHang, match=r"StateMachine\(1\)\.put: the TX FIFO stays"):
        rp2.start(FIELDS, (board.now_us() + 1_200) * US)


# -- defects 2 and 4: late starts, the start's bound -------------------------------------


def test_an_on_time_start_reports_0_and_its_edges_sit_within_the_stated_window(firmware, board):
    hal, _main = firmware
    rp2 = hal.Rp2Hal()
    start = (board.now_us() + 1_500) * US + 3
    assert _start(rp2, board, start) == 0
    _wait_us(board, 1_500)
    early, late = rp2.start_window_ticks
    offset = _rises_ticks(board, RS)[0] - start
    assert early <= offset < late and late - early <= 2 * US
    gs = _rises_ticks(board, GS)[0]
    assert gs - start - offset == SCHEDULE.gs_offsets_ticks[0]  # relative timing exact


@pytest.mark.parametrize("where", ["before the spin", "at the CTRL write"])
def test_a_late_start_is_measured_after_the_ctrl_write(firmware, board, where):
    """A pause (GC, interrupt) before the start is due, or between the spin's last timer
    reading and the CTRL write: the reading after the write measures it."""
    hal, _main = firmware
    rp2 = hal.Rp2Hal()
    start = (board.now_us() + 3_000) * US
    due_us = (start + SCHEDULE.gs_offsets_ticks[0]) // US - 500
    rp2.start(FIELDS, start)
    if where == "before the spin":
        board.stall_at(due_us - 2_500, 3_000)
    else:
        board.write_stalls[0x50200000] = 700 * rp2_model.CYCLES_PER_US
    late = _start_service_only(rp2, board)
    _wait_us(board, 3_000)
    offset = _rises_ticks(board, RS)[0] - start
    early, bound = rp2.start_window_ticks
    assert early <= offset < bound and late == bound - US
    if where == "before the spin":
        assert late >= 500 * US and bound - early <= 2 * US
    else:  # the pause sits between the readings: the window spans it
        assert late >= 700 * US and early < 2 * US


def _late_start(main, board):
    """The main loop's run, with a 1 ms GC pause 400 us before its CTRL write is due: the
    host's packets (the STOP's included) and the planned start."""
    loop = main.MainLoop()
    host = Host(board)
    for message in (Hello(2, 1), SCHEDULE, Arm()):
        host.send(message)
    _run(loop, board, 300)
    start = (board.now_us() + 5_000) * US
    host.send(Start(start))
    board.stall_at((start - 20 * US) // US - 500 - 400, 1_000)  # a GC pause at the start
    _run(loop, board, 8_000)
    host.send(Stop())
    _run(loop, board, 300)
    return host.packets(), start


def test_the_main_loop_reports_a_late_start_as_schedule_underflow(firmware, board):
    _hal, main = firmware
    packets, start = _late_start(main, board)
    (ack,) = _of(packets, StartAck)
    (underflow,) = _of(packets, ErrorEvent)
    assert ack.start_time_ticks == start
    assert underflow.code == McuErrorCode.SCHEDULE_UNDERFLOW and 550 <= underflow.detail <= 650
    assert not _of(packets, TriggerEdge)
    assert [board.level(pin) for pin in OUTPUTS] == [0, 0, 0]


def _service_unmeasured(self):
    """``service`` before the fix (4612850^): the CTRL write whenever the loop gets there,
    nothing measured, nothing returned."""
    run, hal = self._run, sys.modules["hal_rp2"]
    if run is None or run.started or hal.timer_us() < run.at_us - hal._START_SPIN_US:
        return None
    while hal.timer_us() < run.at_us:
        pass
    hal.machine.mem32[hal._PIO0_CTRL] = (run.mask << 8) | run.mask
    run.started = True
    return None


def test_before_the_fix_a_late_start_is_reported_on_time(firmware, board, monkeypatch):
    """Defect 2 without its fix: the same pause makes every edge 600 us late on the pins,
    and TRIGGER_EDGE reports each at its planned time; no SCHEDULE_UNDERFLOW."""
    hal, main = firmware
    monkeypatch.setattr(hal.Rp2Hal, "service", _service_unmeasured)
    packets, start = _late_start(main, board)
    assert not _of(packets, ErrorEvent)
    reported = [e.device_time_ticks for e in _of(packets, TriggerEdge) if e.channel == Channel.RS]
    pins = _rises_ticks(board, RS)
    assert reported[:3] == [start, start + PERIOD, start + 2 * PERIOD]  # as planned
    late = [pin - edge for pin, edge in zip(pins, reported, strict=False)]
    assert len(late) >= 5 and all(550 * US <= t <= 650 * US for t in late)
    assert len(reported) > len(pins)  # the last ones reported never came out at all


# -- defect 3: STOP reports every edge up to the moment the outputs stopped ------------------


def test_stop_returns_a_time_after_every_produced_edge_and_before_every_other(firmware, board):
    """Stops placed every 24 cycles around an edge: each returns ticks with every produced
    edge at or before it and none after it (the stop waits for a quiet moment)."""
    hal, _main = firmware
    rp2 = hal.Rp2Hal()
    for step in range(-30, 30):
        start = (board.now_us() + 1_200) * US
        _start(rp2, board, start)
        edge = start + PERIOD  # the second RS edge (the LED's too; GS 20 us before it)
        target = edge + 24 * step + rp2.start_window_ticks[0]
        _wait_us(board, max(0, (target - board.cycle) // US))
        while board.cycle < target:
            board.cpu(8)
        stopped = rp2.stop()
        offset = _rises_ticks(board, RS, start - PERIOD)[0] - start
        for pin, channel in zip(OUTPUTS, Channel, strict=True):
            produced = [c - offset for c in _rises_ticks(board, pin, start - PERIOD)]
            planned = sorted(
                e.device_time_ticks
                for f in range(4)
                for e in frame_edges(SCHEDULE, start, f)
                if e.channel == channel
            )
            assert produced == [t for t in planned if t <= stopped], (step, channel)
        assert stopped - offset < start + 2 * PERIOD


def _stop_held_up(firmware, board):
    """A run whose STOP's CTRL write an interrupt holds up by 300 us: the STOP_ACK, the
    reported edges, the pins' edges (on the planned time scale) and when STOP arrived."""
    loop, host = _started(firmware, board)
    _run(loop, board, 21_000)
    stop_sent = board.cycle
    host.send(Stop())
    board.write_stalls[0x50200000] = 300 * rp2_model.CYCLES_PER_US
    _run(loop, board, 600)
    packets = host.packets()
    (ack,) = _of(packets, StartAck)
    (stop_ack,) = _of(packets, StopAck)
    reported = sorted(e.device_time_ticks for e in _of(packets, TriggerEdge))
    offset = _rises_ticks(board, RS)[0] - ack.start_time_ticks
    pins = sorted(c - offset for pin in OUTPUTS for c in _rises_ticks(board, pin))
    return stop_ack, reported, pins, stop_sent


def test_the_main_loop_reports_every_edge_the_pins_carried_and_no_other(firmware, board):
    """An interrupt holds up the STOP's CTRL write by 300 us: the edges in between are
    produced, and reported (up to the time ``stop`` returns), and none after them."""
    stop_ack, reported, pins, stop_sent = _stop_held_up(firmware, board)
    assert reported == pins and max(pins) <= stop_ack.stop_time_ticks
    assert len([t for t in pins if t > stop_sent + 50 * US]) >= 2
    assert stop_ack.rs_edges == len(_rises_ticks(board, RS)) > 3


def _stop_polled_at_arrival(self, keep_rs_train, now):
    """``Device``'s STOP before the fix (4612850^): edges reported up to the STOP's
    arrival, which is also the stop time it reports."""
    if self.state == 3:  # RUNNING
        self._hal.stop(keep_rs_train)
        self.poll(now)
        self._pending_edges = []
    self.state = 1 if self._schedule is not None else 0  # LOADED, IDLE
    return now


def test_before_the_fix_stop_loses_the_edges_before_the_outputs_stop(firmware, board, monkeypatch):
    """Defect 3 without its fix: the edges the pins carried between the STOP's arrival
    and the held-up CTRL write are never reported."""
    _hal, main = firmware
    monkeypatch.setattr(main.device.Device, "_stop", _stop_polled_at_arrival)
    stop_ack, reported, pins, stop_sent = _stop_held_up(firmware, board)
    lost = sorted(set(pins) - set(reported))
    assert lost and all(t > stop_ack.stop_time_ticks for t in lost)
    assert set(reported) < set(pins) and stop_ack.stop_time_ticks < stop_sent + 100 * US


# -- the kept RS train ------------------------------------------------------------------------


def test_a_kept_rs_train_runs_on_through_stop_and_start_with_gs_on_its_edges(firmware, board):
    loop, host = _started(firmware, board)
    _run(loop, board, 22_000)
    host.send(Stop(StopFlags.KEEP_RS_TRAIN))
    _run(loop, board, 3_000)
    assert board.level(GS) == board.level(LED) == 0
    gs_before = len(_rises_ticks(board, GS))
    host.send(Arm())
    host.send(Start(0))
    _run(loop, board, 23_000)
    host.send(Stop())
    _run(loop, board, 300)
    packets = host.packets()
    first_ack, second_ack = _of(packets, StartAck)
    rs = _rises_ticks(board, RS)
    assert [b - a for a, b in zip(rs, rs[1:], strict=False)] == [PERIOD] * (len(rs) - 1)
    offset = rs[0] - first_ack.start_time_ticks
    second_start = second_ack.start_time_ticks + offset
    assert second_start in rs  # the second run starts on the running train
    gs = _rises_ticks(board, GS)[gs_before:]
    expected = sorted(
        second_start + k * PERIOD + o
        for k in range(len(gs))
        for o in SCHEDULE.gs_offsets_ticks
        if second_start + k * PERIOD + o <= gs[-1]
    )
    assert gs == expected and len(gs) > 10
    led = _rises_ticks(board, LED)
    assert second_start + SCHEDULE.led_offsets_ticks[0] in led
    assert not _of(packets, ErrorEvent)
    assert [board.level(pin) for pin in OUTPUTS] == [0, 0, 0]


@pytest.mark.parametrize("pause", ["before the enable", "after the enable write"])
def test_sequencers_that_miss_their_rs_edge_are_reported_whole_periods_late(firmware, board, pause):
    """A pause past the reference RS edge: the sequencers count from the next one (one RS
    period late, reported). A pause between the enabling write and the timer reading after
    it leaves open which edge they saw: they are stopped and enabled again before the next
    one (they had seen the reference edge: counting on would have been a period early)."""
    hal, _main = firmware
    rp2 = hal.Rp2Hal()
    start = (board.now_us() + 1_200) * US
    _start(rp2, board, start)
    _wait_us(board, 2_000)
    rp2.stop(keep_rs_train=True)
    assert rp2.rs_train_running()
    second = start + 20 * PERIOD
    reference = second - PERIOD  # an early GS pulse: the sequencers count from the edge before
    rp2.start(FIELDS, second)
    to_reference_us = (reference - board.now_us() * US) // US
    if pause == "before the enable":
        board.stall_at(board.now_us() + 1, to_reference_us + 10)
    else:
        board.stalls_after_write[0x50200000] = (reference + 10 * US - rp2._run.at_us * US) * CYCLES
    assert _start_service_only(rp2, board) == PERIOD
    _wait_until(board, second + 3 * PERIOD)
    offset = _rises_ticks(board, RS)[0] - start
    gs = [c - offset for c in _rises_ticks(board, GS, second - 2 * PERIOD)]
    first = second + PERIOD + SCHEDULE.gs_offsets_ticks[0]
    assert gs[:3] == [first, first + 100 * US, first + PERIOD]


# -- defect 5: hardening ---------------------------------------------------------------------


def test_an_rp2350_board_is_refused_before_anything_is_touched():
    board = rp2_model.Board(machine="Raspberry Pi Pico 2 with RP2350")
    with (
        rp2_model.firmware(board) as (hal, main),
        pytest.raises(Exception, match="RP2350") as error,
    ):
        main.MainLoop()
    assert type(error.value).__name__ == "UnsupportedBoard"
    assert board.watchdog is None and not board.ctrl_writes
    assert not any(ch.claimed for ch in board.dma.channels)


def test_an_exception_in_the_loop_drives_the_outputs_low_and_the_loop_goes_on(firmware, board):
    loop, host = _started(firmware, board)
    _run(loop, board, 21_000)
    assert any(board.level(pin) for pin in OUTPUTS) or _rises_ticks(board, RS)
    count_register = 0x50000000 + 0x40 * loop.hal._strobe_captures[0].dma.channel + 0x08
    board.read_faults[count_register] = OSError(5, "EIO")
    loop.turn()
    assert [board.level(pin) for pin in OUTPUTS] == [0, 0, 0]
    assert not loop.hal.rs_train_running()
    host.send(Ping(42))
    _run(loop, board, 500)
    packets = host.packets()
    (fault,) = _of(packets, ErrorEvent)
    assert (fault.code, fault.detail) == (McuErrorCode.FIRMWARE_FAULT, 1)
    assert _of(packets, Pong)[0].host_time_ns == 42
    assert not _rises_ticks(board, RS, board.cycle - 400 * US)


def test_the_loop_feeds_the_watchdog_and_a_stuck_loop_is_reset(firmware, board):
    _hal, main = firmware
    loop = main.MainLoop()
    timeout_us = main.WATCHDOG_TIMEOUT_MS * 1_000
    _run(loop, board, 2 * timeout_us + 1_000)
    assert board.watchdog.feeds > 1_000
    with pytest.raises(rp2_model.WatchdogReset):
        _wait_us(board, timeout_us + 1)


def test_a_host_that_stops_reading_costs_frames_never_a_broken_one(firmware, board):
    """USB writes that return fewer bytes: the loop drops frames (counted) instead of
    stalling; every frame it reports sent reaches the host whole, and the one cut short
    ends at the 0x00 sent before the next."""
    _hal, main = firmware
    loop = main.MainLoop()
    host = Host(board)
    sent = []
    write = loop.serial.write

    def recording_write(frame):
        ok = write(frame)
        if ok:
            sent.append(frame)
        return ok

    loop.serial.write = recording_write
    slow = SetSchedule(
        5_000 * US, 10 * US, 5 * US, 0, GsMode.PER_FRAME, 2, 0, 0, (0, 2_000 * US), ()
    )
    for message in (Hello(2, 1), slow, Arm(), Start(0)):
        host.send(message)
    _run(loop, board, 21_000)
    board.usb.host_reading = False
    host.send(Hello(2, 2))  # a 52-byte INFO: the FIFO fills up in the middle of a frame
    _run(loop, board, 1_200_000)  # one write waits 2 x 500 ms (MicroPython's CDC timeout)
    assert loop.serial.frames_dropped > 60
    board.usb.host_reading = True
    host.send(Ping(7))
    _run(loop, board, 6_000)
    host.send(Stop())
    _run(loop, board, 500)
    chunks = [c for c in bytes(board.usb.to_host).split(b"\x00") if c]
    whole = [frame[:-1] for frame in sent]
    assert [c for c in chunks if c in whole] == whole
    broken = [c for c in chunks if c not in whole]
    assert len(broken) == 1 and len(broken[0]) < 40  # the frame cut short, on its own
    packets = [decode_payload(decode_frame_body(c)) for c in whole]
    assert _of(packets, Pong)[0].host_time_ns == 7 and _of(packets, StopAck)


def test_a_write_that_returns_none_counts_as_nothing_written(firmware, board, monkeypatch):
    hal, _main = firmware
    serial = hal.UsbSerial()
    monkeypatch.setattr(board.modules["sys"].stdout, "write", lambda data: None)
    assert serial.write(b"\x01\x02\x00") is False
    assert serial.frames_dropped == 1
    assert serial.write(b"\x01\x02\x00") is False  # stalled: dropped without waiting
    assert serial.frames_dropped == 2


# -- the host closes the port mid-run and opens it again --------------------------------------


def _rs_pins_after(board, after_ticks, pin=RS):
    return [c for c in board.rising_edges(pin) if c > after_ticks]


def test_a_host_that_closes_the_port_mid_run_and_comes_back_finds_the_run_going_on(firmware, board):
    """The host closes the port in the middle of a command and of a run (DTR drops:
    MicroPython's CDC takes every write at once into a FIFO that keeps the latest 256
    bytes) and opens it again 40 ms later. The firmware cannot see the close: the run
    goes on, every edge on its cycle, nothing waits or is dropped. The stale bytes and the
    half command cost a BAD_FRAME NACK and one resend; the new HELLO is answered, the
    new session's events are numbered on from INFO without a gap, its STOP ends the run
    with every output low and the counts of every edge the pins carried, and a new
    START/STOP reports exactly the edges the pins carry."""
    loop, host = _started(firmware, board)
    _run(loop, board, 30_000)
    first = host.packets()
    ((boot,), (ack,)) = _of(first, Boot), _of(first, StartAck)
    host.seq += 1  # the host dies halfway through writing a PING
    board.usb.host_send(encode_frame(encode_payload(Ping(1), host.seq))[:6])
    board.usb.host_close()
    _run(loop, board, 40_000)
    assert loop.serial.frames_dropped == 0 and board.usb.overwritten > 0
    host.discard_input()  # before the stale bytes arrive: the worst case
    board.usb.host_open()
    info, log = host.request(loop, Hello(2, 0xC0FFEE))
    assert isinstance(info, Info) and info.host_nonce == 0xC0FFEE
    assert info.boot_id == boot.boot_id  # no reset: the same boot, the run still on
    assert any(isinstance(p.message, Nack) and p.message.code == NackCode.BAD_FRAME for p in log)
    at_info = [p.message for p in log].index(info)
    stale = [p for p in log[:at_info] if isinstance(p.message, EVENTS)]
    assert stale and all(p.seq < info.next_event_seq for p in stale)  # ignored by the host
    stop_ack, tail = host.request(loop, Stop())
    assert [board.level(pin) for pin in OUTPUTS] == [0, 0, 0]
    rs = _rises_ticks(board, RS)
    assert [b - a for a, b in zip(rs, rs[1:], strict=False)] == [PERIOD] * (len(rs) - 1)
    assert rs[-1] > ack.start_time_ticks + 250 * PERIOD // 1_000  # through the close
    assert (stop_ack.rs_edges, stop_ack.gs_edges, stop_ack.led_edges) == tuple(
        len(_rises_ticks(board, pin)) for pin in OUTPUTS
    )
    after = log[at_info + 1 :] + tail
    seqs = [p.seq for p in after if isinstance(p.message, EVENTS)]
    assert seqs == list(range(info.next_event_seq, info.next_event_seq + len(seqs))) and seqs
    # A new run in the new session.
    stopped = stop_ack.stop_time_ticks
    host.request(loop, Arm())
    start_ack, log = host.request(loop, Start(0))
    _run(loop, board, 23_000)
    second_stop, tail = host.request(loop, Stop())
    events = [p.message for p in log + tail + host.packets()]
    reported = sorted(e.device_time_ticks for e in events if isinstance(e, TriggerEdge))
    offset = _rs_pins_after(board, stopped)[0] - start_ack.start_time_ticks
    pins = sorted(c - offset for pin in OUTPUTS for c in _rs_pins_after(board, stopped, pin))
    assert reported == pins and len(pins) > 50 and max(pins) <= second_stop.stop_time_ticks
    assert not [e for e in events if isinstance(e, ErrorEvent)]
    assert [board.level(pin) for pin in OUTPUTS] == [0, 0, 0]


def test_strobe_edges_reach_the_host_as_events(firmware, board):
    _hal, main = firmware
    loop = main.MainLoop()
    host = Host(board)
    host.send(Hello(2, 1))
    _run(loop, board, 200)
    now = board.cycle
    board.drive_input(7, [(now + 1_000, 1), (now + 9_000, 0)])
    _run(loop, board, 300)
    strobes = _of(host.packets(), StrobeEdge)
    assert [(s.input, s.rising) for s in strobes] == [(1, 1), (1, 0)]
    assert abs(strobes[1].device_time_ticks - strobes[0].device_time_ticks - 8_000) <= 1


# -- hal_rp2.py and main.py in the MicroPython VM ---------------------------------------------


def _lifecycle_steps():
    """A host session through ``main.MainLoop``: START, STOP, START, STOP keeping the RS
    train, START on the kept train, STOP, START and an exception in a loop turn; the
    pads' levels after each STOP and after the exception (``rp2_contract.lifecycle``)."""
    steps = []
    session = (
        (Hello(2, 1), 0), (SCHEDULE, 0), (Arm(), 0), (Start(0), 24_000), (Stop(), 500),
        (Arm(), 0), (Start(0), 24_000), (Stop(StopFlags.KEEP_RS_TRAIN), 500),
        (Arm(), 0), (Start(0), 27_000), (Stop(), 500), (Arm(), 0), (Start(0), 22_000),
    )  # fmt: skip
    for seq, (message, run_us) in enumerate(session, start=1):
        steps.append(["send", encode_frame(encode_payload(message, seq)).hex()])
        if run_us:
            steps.append(["run", run_us])
        if isinstance(message, Stop):
            steps.append(["levels"])
    return steps + [["fault"], ["run", 500], ["levels"]]


def _vm_lifecycle(firmware_dir=FIRMWARE_DIR):
    """The session in the MicroPython VM, on ``host_tools/rp2_contract.py``."""
    return _run_micropython("rp2_contract.lifecycle", {"steps": _lifecycle_steps()}, firmware_dir)


def _cpython_lifecycle(firmware, board):
    """The same session in CPython, on the rp2 model (PIO words in pioemu)."""
    hal, main = firmware
    loop = main.MainLoop()
    levels = []
    for step in _lifecycle_steps():
        if step[0] == "send":
            board.usb.host_send(bytes.fromhex(step[1]))
        elif step[0] == "run":
            _run(loop, board, step[1])
        elif step[0] == "levels":
            levels.append([board.level(pin) for pin in OUTPUTS])
        else:
            channel = loop.hal._strobe_captures[0].dma.channel
            board.read_faults[0x50000000 + 0x40 * channel + 0x08] = OSError(5, "EIO")
    return {
        "to_host": bytes(board.usb.to_host).hex(),
        "levels": levels,
        "rises": {str(pin): board.rising_edges(pin) for pin in OUTPUTS},
        "feeds": board.watchdog.feeds,
        "faults": loop.device.faults,
        "frames_dropped": loop.serial.frames_dropped,
        "programs": {name: hal.build_program(name).words for name in fw_programs.PROGRAMS},
    }


@pytest.mark.parametrize("interpreter", ["cpython", "micropython"])
def test_hal_and_main_run_unchanged_through_a_lifecycle(firmware, board, interpreter):
    """Three runs with GS and LED pulses, the third on the RS train the second kept: each
    reports exactly the edges its pins carried, every output is low after each full STOP
    (the GS and LED outputs after the one that keeps the train), the kept train never
    skips a period, and nothing fails, waits or is dropped. A fourth run ends in an
    exception in a loop turn: every output low, FIRMWARE_FAULT, the loop goes on. The
    same session on both models: pioemu's edges and the contract's agree to the cycle."""
    if interpreter == "cpython":
        _check_lifecycle(_cpython_lifecycle(firmware, board))
    else:
        _check_lifecycle(_vm_lifecycle())


@pytest.mark.parametrize(
    ("module", "correct", "broken", "failure"),
    [
        pytest.param("pio_plan.py", "SEQUENCE_START_OVERHEAD_CYCLES = 7",
                     "SEQUENCE_START_OVERHEAD_CYCLES = 8", "assert", id="start overhead"),
        pytest.param("pio_plan.py", "SEQUENCE_EDGE_OVERHEAD_CYCLES = 5 +",
                     "SEQUENCE_EDGE_OVERHEAD_CYCLES = 6 +", "assert", id="rs edge overhead"),
        pytest.param("hal_rp2.py", "        self.data.ctrl = self._data_ctrl & ~_DMA_ENABLE\n",
                     "        self.reload.close()\n        self.data.close()\n"
                     "        return self.__init__(self._txf // 4 % 4)\n",
                     r"WouldHang: StateMachine\(1\)\.put", id="DMA close, no abort"),
    ],
)  # fmt: skip
def test_the_vm_model_fails_a_broken_firmware(tmp_path, module, correct, broken, failure):
    """The VM's contract model tells: one cycle off in a sequencer's start, or the pre-fix
    stop (``DMA.close()``) that leaves the channels running, fails the lifecycle."""
    firmware_dir = tmp_path / "rp2040"
    shutil.copytree(FIRMWARE_DIR, firmware_dir)
    source = (firmware_dir / module).read_text()
    assert source.count(correct) == 1, f"{correct!r} is no longer in {module}: update the test"
    (firmware_dir / module).write_text(source.replace(correct, broken))
    with pytest.raises(AssertionError, match=failure):
        _check_lifecycle(_vm_lifecycle(firmware_dir))


def _check_lifecycle(result):
    chunks = bytes.fromhex(result["to_host"]).split(b"\x00")
    packets = [decode_payload(decode_frame_body(c)) for c in chunks if c]
    messages = [p.message for p in packets]
    (fault,) = [m for m in messages if isinstance(m, ErrorEvent | Nack)]
    assert (fault.code, fault.detail) == (McuErrorCode.FIRMWARE_FAULT, 1)
    assert isinstance(messages[-1], ErrorEvent)  # no edge after it
    rises = {int(pin): edges for pin, edges in result["rises"].items()}
    acks = [i for i, m in enumerate(messages) if isinstance(m, StartAck)]
    stops = [i for i, m in enumerate(messages) if isinstance(m, StopAck)]
    assert len(acks) == 4 and len(stops) == 3
    counted = [0, 0, 0]
    for ack_at, stop_at in zip(acks, stops, strict=False):
        start, stop = messages[ack_at].start_time_ticks, messages[stop_at]
        reported = [m for m in messages[ack_at:stop_at] if isinstance(m, TriggerEdge)]
        offset = next(c for c in rises[RS] if c >= start) - start  # the start's window
        assert 0 <= offset < 2 * US
        earliest = start + min(SCHEDULE.gs_offsets_ticks + SCHEDULE.led_offsets_ticks)
        pins = sorted(
            c - offset
            for pin in OUTPUTS
            for c in rises[pin]
            if earliest <= c - offset <= stop.stop_time_ticks
        )
        assert sorted(e.device_time_ticks for e in reported) == pins and len(pins) > 50
        for channel in Channel:
            counted[channel] += len([e for e in reported if e.channel == channel])
        assert [stop.rs_edges, stop.gs_edges, stop.led_edges] == counted
    full, kept, last, faulted = result["levels"]
    assert full == last == faulted == [0, 0, 0] and kept[1:] == [0, 0]
    assert rises[GS][-1] > messages[acks[3]].start_time_ticks  # the fourth run was on
    second = messages[acks[1]].start_time_ticks
    third_stop = messages[stops[2]].stop_time_ticks
    train = [c for c in rises[RS] if second <= c <= third_stop]
    assert [b - a for a, b in zip(train, train[1:], strict=False)] == [PERIOD] * (len(train) - 1)
    assert result["feeds"] > 100 and result["faults"] == 1 and result["frames_dropped"] == 0
    assembled = {
        name: list(adafruit_pioasm.Program(text).assembled)
        for name, text in fw_programs.PROGRAMS.items()
    }
    assert result["programs"] == assembled  # the asm_pio source, executed by MicroPython
