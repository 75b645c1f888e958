"""Hardware layer of the RP2040 firmware: PIO state machines, DMA, timer, USB serial.

Pinout (GPIO): RS trigger GP2, GS trigger GP3, LED driver GP4, strobe inputs GP6 and GP7
(docs/firmware.md has the wiring). PIO0 runs the outputs (SM0 RS, SM1 GS, SM2 LED),
PIO1 the strobe timestampers (SM0, SM1). The programs come from ``pio_programs`` (one
pioasm text each), their FIFO words from ``pio_plan``.

A fresh start loads the three output state machines and starts them in one PIO0 CTRL
write when the timer reaches the planned microsecond. Next to an RS train kept running
from the previous run only the GS and LED sequencers are loaded; they are enabled between
two RS edges and count from the RS pin's next rising edge. A stop disables the outputs in
one CTRL write first, then aborts the DMA channels that feed them, clears their FIFOs and
drives their pins low.

Only this module and ``main`` touch ``machine``/``rp2``. The tests run both, unchanged,
against a model of MicroPython's rp2 port (``host_tools/rp2_model.py``); docs/firmware.md
says what that shows and what only a board can.
"""

import gc
import os
import select
import sys
import time

import machine
import micropython
import pio_plan
import pio_programs
import rp2
import strobe_ring
from pio_plan import INPUT_SYNC_CYCLES
from schedule_rules import GS, LED, RS, earliest_offset_ticks, frame_edges
from ticks import (
    CYCLES_PER_US,
    SYS_CLOCK_HZ,
    TICKS_PER_US,
    cycles_to_ticks,
    ticks_to_cycles,
    unwrap_down_counter,
)

RS_PIN = 2
GS_PIN = 3
LED_PIN = 4
STROBE_PINS = (6, 7)
SAFE_MODE_PIN = 22  # tied to GND at reset: main.py leaves the REPL usable
SUPPORTED_CHIP = "RP2040"  # os.uname().machine ends "with RP2040" (the RP2350 differs)

_TIMER_RAWH = 0x40054024
_TIMER_RAWL = 0x40054028
_PIO0_CTRL = 0x50200000
_PIO1_CTRL = 0x50300000
_PIO0_TXF = 0x50200010  # TXF0; TXF1 and TXF2 follow, 4 bytes apart
_PIO1_RXF = 0x50300020  # RXF0; RXF1 follows
_DMA_BASE = 0x50000000
_DMA_CHANNEL_SIZE = 0x40
_DMA_AL3_READ_ADDR_TRIG = 0x3C
_DREQ_PIO0_TX0 = 0
_DREQ_PIO1_RX0 = 12
_DMA_ENABLE = 1  # CTRL bit 0
_RS_SM = 0
_RS_BIT = 1 << _RS_SM
_TICKS_US_MASK = (1 << 30) - 1  # time.ticks_us counts modulo 2**30
_START_SETUP_US = 500  # a fresh start's SMs start this long before its first edge
_START_SPIN_US = 2_000  # busy-wait the last part of the wait for a start
_ALIGN_GUARD_TICKS = 50 * TICKS_PER_US  # no RS edge this close to a sequencer enable
_STOP_QUIET_TICKS = 20 * TICKS_PER_US  # a stop waits until no edge is due this soon
_STOP_QUIET_TRIES = 8
_WRITE_WAIT_US = 2_000  # the most a frame's remainder waits for a host that stopped reading
_WRITE_POLL_US = 100


class UnsupportedBoard(Exception):
    """The board is not an RP2040: the HAL's registers and timings would be wrong."""


def board_supported(machine_name):
    """True if ``os.uname().machine`` names the RP2040 (e.g. "Raspberry Pi Pico with
    RP2040"; a Pico 2 says "... with RP2350")."""
    return machine_name.endswith(SUPPORTED_CHIP)


def require_supported_board():
    """Raise UnsupportedBoard unless this is an RP2040."""
    name = os.uname().machine
    if not board_supported(name):
        raise UnsupportedBoard(name + ": this firmware drives the RP2040 only")


def build_program(name):
    """The ``rp2.asm_pio`` program for pioasm program ``name`` of ``pio_programs``."""
    namespace = {"rp2": rp2}
    exec(pio_programs.asm_pio_source(name), namespace)
    return namespace[name]


def safe_mode_requested():
    """True if the safe-mode jumper ties SAFE_MODE_PIN to ground."""
    return machine.Pin(SAFE_MODE_PIN, machine.Pin.IN, machine.Pin.PULL_UP).value() == 0


def timer_us():
    """The 64-bit microsecond hardware timer (allocates: not for the start's spin)."""
    while True:
        high = machine.mem32[_TIMER_RAWH] & 0xFFFFFFFF
        low = machine.mem32[_TIMER_RAWL] & 0xFFFFFFFF
        if machine.mem32[_TIMER_RAWH] & 0xFFFFFFFF == high:
            return (high << 32) | low


def now_ticks():
    """Device time in ticks."""
    return timer_us() * TICKS_PER_US


def boot_id():
    """A random non-zero u32 (ROSC random bits), new at every start."""
    value = 0
    while value == 0:
        value = int.from_bytes(os.urandom(4), "little")
    return value


def _spin_until(target_us):
    """Busy-wait until ``time.ticks_us()`` reaches ``target_us`` (mod 2**30); the last
    reading. No allocation: ticks_us and ticks_diff return small ints."""
    now = time.ticks_us()
    while time.ticks_diff(target_us, now) > 0:
        now = time.ticks_us()
    return now


class _DmaRing:
    """Feeds a word array to a PIO0 TX FIFO forever: a data channel chained to a reload
    channel that rewrites its read address. Both channels are claimed once, at boot."""

    def __init__(self, sm_index):
        self._txf = _PIO0_TXF + 4 * sm_index
        self._address = bytearray(4)
        self._words = None  # held while the DMA reads it, so the GC cannot free it
        self.data = rp2.DMA()
        self.reload = rp2.DMA()
        self._data_ctrl = self.data.pack_ctrl(
            size=2,
            inc_write=False,
            treq_sel=_DREQ_PIO0_TX0 + sm_index,
            chain_to=self.reload.channel,
        )
        self._reload_ctrl = self.reload.pack_ctrl(size=2, inc_read=False, inc_write=False)
        self._trigger = _DMA_BASE + _DMA_CHANNEL_SIZE * self.data.channel + _DMA_AL3_READ_ADDR_TRIG

    def start(self, words):
        """Feed ``words`` (an ``array('I')``): the FIFO fills at once, the SM drains it."""
        self._words = words
        self._address[:] = _address_bytes(words)
        self.data.config(read=words, write=self._txf, count=len(words), ctrl=self._data_ctrl)
        self.reload.config(read=self._address, write=self._trigger, count=1, ctrl=self._reload_ctrl)
        self.data.active(1)

    def abort(self):
        """Stop both channels for good and wait until neither is busy.

        ``DMA.close()`` would only unclaim them: they would keep running (rp2_dma.c). The
        enable bits go first (a disabled channel ignores triggers, so the reload channel
        cannot restart the data channel), then CHAN_ABORT (``active(0)``).
        """
        self.data.ctrl = self._data_ctrl & ~_DMA_ENABLE
        self.reload.ctrl = self._reload_ctrl & ~_DMA_ENABLE
        for channel in (self.data, self.reload):
            channel.active(0)
        for _ in range(1_000):
            if not (self.data.active() or self.reload.active()):
                self._words = None
                return
        raise RuntimeError("a DMA channel feeding a trigger output did not stop")


class _Sequencer:
    """A GS or LED output: ``pulse_sequence`` on one PIO0 SM, fed by its DMA ring."""

    def __init__(self, sm_index, pin_number, program):
        self.sm_index = sm_index
        self.pin_number = pin_number
        self._program = program
        self._ring = _DmaRing(sm_index)

    def load(self, words):
        """Load ``(prologue, ring)`` words into the stopped SM; its CTRL enable bit."""
        sm = rp2.StateMachine(
            self.sm_index,
            self._program,
            freq=SYS_CLOCK_HZ,
            sideset_base=machine.Pin(self.pin_number),
            in_base=machine.Pin(RS_PIN),
        )
        prologue, ring = words
        for word in prologue:
            sm.put(word & 0xFFFFFFFF)
        self._ring.start(_words_array(ring))
        return 1 << self.sm_index

    def halt(self):
        """After the CTRL write that stopped the SM: DMA aborted, FIFOs cleared, pin low."""
        self._ring.abort()
        _clear_fifos(self.sm_index, self._program)
        machine.Pin(self.pin_number, machine.Pin.OUT, value=0)


def _clear_fifos(sm_index, program):
    """StateMachine init runs pio_sm_init: the SM stays disabled, both FIFOs are cleared;
    without a side-set base its pins stay as they are."""
    rp2.StateMachine(sm_index, program)


class _Train:
    """The RS train running on PIO0 SM0: one of its edges, period, pulse, and the window
    ``[early, late)`` its edges sit in after their planned ticks (the start's bracket)."""

    def __init__(self, edge_ticks, period_ticks, pulse_ticks, early_ticks, late_ticks):
        self.edge_ticks = edge_ticks
        self.period_ticks = period_ticks
        self.pulse_ticks = pulse_ticks
        self.early_ticks = early_ticks
        self.late_ticks = late_ticks

    def matches(self, schedule):
        return (self.period_ticks, self.pulse_ticks) == (
            schedule["rs_period_ticks"],
            schedule["rs_pulse_ticks"],
        )

    def on_grid(self, ticks):
        return (ticks - self.edge_ticks) % self.period_ticks == 0


class _Run:
    """A loaded run: its schedule and start, the CTRL write that starts it, and, once
    started, how many RS periods late its GS/LED sequencers came (aligned runs only)."""

    def __init__(self, schedule, start_ticks, at_us, mask, reference_ticks=None, words=None):
        self.schedule = schedule
        self.start_ticks = start_ticks
        self.at_us = at_us  # the CTRL write is due at this timer microsecond
        self.mask = mask  # the PIO0 SMs the write enables
        self.reference_ticks = reference_ticks  # aligned: the RS edge they count from
        self.words = words  # aligned: (sequencer, words) to load again on a re-arm
        self.started = False
        self.periods_late = 0


class Rp2Hal:
    """The ``hal`` of ``device.Device`` plus the strobe inputs, on a Raspberry Pi Pico."""

    def __init__(self):
        require_supported_board()
        micropython.kbd_intr(-1)  # 0x03 in binary frames must not raise KeyboardInterrupt
        machine.freq(SYS_CLOCK_HZ)
        self._programs = {name: build_program(name) for name in pio_programs.PROGRAMS}
        self._rs_pin = machine.Pin(RS_PIN, machine.Pin.OUT, value=0)
        sequence = self._programs["pulse_sequence"]
        self._sequencers = (_Sequencer(1, GS_PIN, sequence), _Sequencer(2, LED_PIN, sequence))
        for sequencer in self._sequencers:
            machine.Pin(sequencer.pin_number, machine.Pin.OUT, value=0)
        self._run = None
        self._train = None
        self.start_window_ticks = None  # a fresh start's edges sit this far after plan
        self._strobe_sms = []
        self._strobe_captures = []
        for i, pin_number in enumerate(STROBE_PINS):
            pin = machine.Pin(pin_number, machine.Pin.IN, machine.Pin.PULL_DOWN)
            sm = rp2.StateMachine(
                4 + i, self._programs["strobe_timestamps"], freq=SYS_CLOCK_HZ, jmp_pin=pin
            )
            self._strobe_sms.append(sm)
            self._strobe_captures.append(_StrobeCapture(i))
        before = timer_us()
        machine.mem32[_PIO1_CTRL] = 0x303  # restart the clock dividers of SM0+SM1, enable both
        after = timer_us()
        self._strobe_start_us = (before + after) // 2

    # -- start ---------------------------------------------------------------------------
    def start(self, schedule, start_ticks):
        """Load ``schedule`` so the run's first RS edge is at ``start_ticks``.

        A running RS train with the same period and pulse is left alone (``start_ticks``
        must be one of its edges); the GS and LED sequencers are aligned to it. Everything
        is allocated here, and the heap collected, before the start is due.
        """
        train = self._train
        aligned = train is not None and train.matches(schedule) and self.rs_train_running()
        if aligned and not train.on_grid(start_ticks):
            raise ValueError("start_ticks is not an edge of the running RS train")
        self.stop(keep_rs_train=aligned)
        if aligned:
            self._run = self._load_aligned(schedule, start_ticks)
        else:
            self._run = self._load_fresh(schedule, start_ticks)
        gc.collect()

    def _load_fresh(self, schedule, start_ticks):
        earliest = earliest_offset_ticks(schedule)
        at_us = (start_ticks + earliest) // TICKS_PER_US - _START_SETUP_US
        first_rise = ticks_to_cycles(start_ticks - at_us * TICKS_PER_US)
        sm = rp2.StateMachine(
            _RS_SM,
            self._programs["rs_pulse_train"],
            freq=SYS_CLOCK_HZ,
            sideset_base=machine.Pin(RS_PIN),
        )
        for word in pio_plan.rs_words(schedule, first_rise):
            sm.put(word)
        mask = _RS_BIT
        for sequencer, words in self._sequencer_words(
            schedule, first_rise, pio_plan.COUNT_FROM_START
        ):
            mask |= sequencer.load(words)
        return _Run(schedule, start_ticks, at_us, mask)

    def _load_aligned(self, schedule, start_ticks):
        lead = pio_plan.reference_lead_cycles(schedule)
        reference = start_ticks - cycles_to_ticks(lead)
        words = self._sequencer_words(schedule, lead, pio_plan.COUNT_FROM_RS_EDGE)
        mask = 0
        for sequencer, sequencer_words in words:
            mask |= sequencer.load(sequencer_words)
        run = _Run(schedule, start_ticks, 0, mask, reference, words)
        run.at_us = self._enable_us(reference, now_ticks())
        return run

    def _sequencer_words(self, schedule, first_rise, count_from):
        plans = (
            (self._sequencers[0], pio_plan.gs_words(schedule, first_rise, count_from)),
            (self._sequencers[1], pio_plan.led_words(schedule, first_rise, count_from)),
        )
        return [(sequencer, words) for sequencer, words in plans if words is not None]

    def _enable_us(self, reference_ticks, not_before_ticks):
        """When to enable sequencers that wait for the RS edge at ``reference_ticks``: as
        soon as possible after the edge before it (plus the guard and the train's spread)."""
        train = self._train
        earliest = reference_ticks - train.period_ticks + train.late_ticks + _ALIGN_GUARD_TICKS
        return -(-max(earliest, not_before_ticks) // TICKS_PER_US)

    # -- service -------------------------------------------------------------------------
    def service(self):
        """Make the CTRL write that starts a loaded run when it is due.

        Returns None, except in the call that started the run's outputs: then how many
        ticks late they started against the plan (0 on time). A fresh start measures it
        with the timer read right after the write (the write sits in the microseconds
        between the readings before and after it, ``start_window_ticks``); an aligned
        start is late by whole RS periods when its sequencers were enabled after their
        reference edge.
        """
        run = self._run
        if run is None or run.started:
            return None
        remaining_us = run.at_us - timer_us()
        if remaining_us > _START_SPIN_US:
            return None
        target = run.at_us & _TICKS_US_MASK
        before = _spin_until(target) if remaining_us > 0 else time.ticks_us()
        if run.reference_ticks is None:
            machine.mem32[_PIO0_CTRL] = run.mask | (run.mask << 8)
            after = time.ticks_us()
            return self._started_fresh(
                run, time.ticks_diff(before, target), time.ticks_diff(after, target)
            )
        if not run.mask:  # an RS-only schedule: the running train is the run
            run.started = True
            return 0
        machine.mem32[_PIO0_CTRL] = _RS_BIT | run.mask | (run.mask << 8)
        after = time.ticks_us()
        before_ticks = (run.at_us + time.ticks_diff(before, target)) * TICKS_PER_US
        after_ticks = (run.at_us + time.ticks_diff(after, target) + 1) * TICKS_PER_US
        return self._started_aligned(run, before_ticks, after_ticks)

    def _started_fresh(self, run, before_us, after_us):
        s = run.schedule
        early, late = before_us * TICKS_PER_US, (after_us + 1) * TICKS_PER_US
        self.start_window_ticks = (early, late)
        self._train = _Train(
            run.start_ticks, s["rs_period_ticks"], s["rs_pulse_ticks"], early, late
        )
        run.started = True
        return max(0, after_us) * TICKS_PER_US

    def _started_aligned(self, run, before_ticks, after_ticks):
        """Which RS edge the sequencers count from: the first one after the write. If an
        edge may have come during the write, stop them and enable them again later."""
        train = self._train
        period = train.period_ticks
        periods = 0
        while (
            run.reference_ticks + periods * period + train.early_ticks
            < after_ticks + _ALIGN_GUARD_TICKS
        ):
            periods += 1
        previous_edge = run.reference_ticks + (periods - 1) * period + train.late_ticks
        if previous_edge + _ALIGN_GUARD_TICKS <= before_ticks:
            run.started = True
            run.periods_late = periods
            return periods * period
        machine.mem32[_PIO0_CTRL] = _RS_BIT
        self._halt(keep_rs_train=True)
        for sequencer, words in run.words:
            sequencer.load(words)
        run.at_us = self._enable_us(run.reference_ticks + periods * period, now_ticks())
        return None

    # -- stop ----------------------------------------------------------------------------
    def stop(self, keep_rs_train=False):
        """Stop the outputs (the RS train too unless kept) and drive them low; the device
        ticks by which they had stopped.

        The stop waits until no edge of the stopped outputs is due within
        ``_STOP_QUIET_TICKS`` (and the train's spread), so none can fall between the
        CTRL write and the timer read after it: every edge up to the returned ticks was
        produced, none after it.
        """
        keep = keep_rs_train and self.rs_train_running()
        run = self._run
        if run is not None and run.started:
            self._wait_for_quiet(run, keep)
        machine.mem32[_PIO0_CTRL] = _RS_BIT if keep else 0
        stopped = now_ticks()
        self._halt(keep)
        self._run = None
        return stopped

    def _halt(self, keep_rs_train):
        """After the CTRL write that stopped them: the sequencers (and the RS train
        unless kept) with their DMA aborted, FIFOs cleared and pins low."""
        for sequencer in self._sequencers:
            sequencer.halt()
        if not keep_rs_train:
            _clear_fifos(_RS_SM, self._programs["rs_pulse_train"])
            self._rs_pin.init(machine.Pin.OUT, value=0)
            self._train = None

    def _wait_for_quiet(self, run, keep_rs_train):
        """Busy-wait past any edge of the outputs to stop due within _STOP_QUIET_TICKS."""
        spread = self._train.late_ticks if self._train is not None else 0
        for _ in range(_STOP_QUIET_TRIES):
            now = now_ticks()
            due = self._next_rise_ticks(run, keep_rs_train, now - spread)
            if due is None or due > now + _STOP_QUIET_TICKS:
                return
            while now_ticks() <= due + spread:
                pass

    def _next_rise_ticks(self, run, keep_rs_train, after_ticks):
        """The planned ticks of the first rising edge at or after ``after_ticks`` of the
        outputs a stop stops (GS/LED shifted by the periods the run started late)."""
        s = run.schedule
        period = s["rs_period_ticks"]
        sequences_start = run.start_ticks + run.periods_late * period
        due = None
        for start, lines in (
            (run.start_ticks, () if keep_rs_train else (RS,)),
            (sequences_start, (GS, LED)),
        ):
            first = max(0, (after_ticks - start) // period - 1)
            for frame in range(first, first + 3):
                for ticks, channel, _slot in frame_edges(s, start, frame):
                    if channel in lines and ticks >= after_ticks and (due is None or ticks < due):
                        due = ticks
        return due

    def rs_train_running(self):
        """True while the RS line pulses: its train started and was not stopped."""
        return self._train is not None and now_ticks() >= self._train.edge_ticks

    # -- strobes -------------------------------------------------------------------------
    def strobe_edges(self, max_edges):
        """Read the strobe DMA rings: ``(edges, lost)``, at most ``max_edges`` edges.

        ``edges`` is a list of ``(input, rising, ticks)``, ``lost[i]`` how many edges of
        input ``i`` the ring lost before they were read (they precede its edges). Edges
        beyond ``max_edges`` wait in the rings for the next call.
        """
        edges = []
        lost = []
        approx_count = (timer_us() - self._strobe_start_us) * CYCLES_PER_US // 2
        for i, capture in enumerate(self._strobe_captures):
            words, lost_here = capture.drain(max_edges - len(edges))
            lost.append(lost_here)
            for _index, rising, raw in words:
                count = unwrap_down_counter(raw, approx_count)
                cycle = 2 * count + pio_programs.STROBE_SAMPLE_OFFSET_CYCLES - INPUT_SYNC_CYCLES
                ticks = self._strobe_start_us * TICKS_PER_US + cycles_to_ticks(cycle)
                edges.append((i, rising, ticks))
        return edges, lost


class _StrobeCapture:
    """DMA from one strobe timestamper's RX FIFO into a RAM ring the main loop reads."""

    def __init__(self, sm_index):
        import uctypes

        size = 1 << strobe_ring.RING_BITS
        self._buffer = bytearray(2 * size)  # the ring is the size-aligned window inside
        self._base = (uctypes.addressof(self._buffer) + size - 1) & ~(size - 1)
        self.ring = strobe_ring.StrobeRing()
        self.dma = rp2.DMA()
        ctrl = self.dma.pack_ctrl(
            size=2,
            inc_read=False,
            inc_write=True,
            ring_size=strobe_ring.RING_BITS,
            ring_sel=True,
            treq_sel=_DREQ_PIO1_RX0 + sm_index,
        )
        self.dma.config(
            read=_PIO1_RXF + 4 * sm_index,
            write=self._base,
            count=strobe_ring.COUNT_START,
            ctrl=ctrl,
            trigger=True,
        )

    def drain(self, max_words):
        """``([(index, rising, raw_count)], lost)``: the oldest new words, up to ``max_words``."""
        return self.ring.drain(self._transfer_count, self._slot, max_words)

    def _transfer_count(self):
        return self.dma.count

    def _slot(self, i):
        return machine.mem32[self._base + 4 * i] & 0xFFFFFFFF


def _address_bytes(buffer):
    import uctypes

    return uctypes.addressof(buffer).to_bytes(4, "little")


def _words_array(words):
    import array

    return array.array("I", [w & 0xFFFFFFFF for w in words])


class UsbSerial:
    """Binary access to the USB CDC serial port (stdin/stdout).

    A write that the host does not take whole (it stopped reading: MicroPython waits up
    to 500 ms per 64 bytes, then writes what fits) is retried for at most
    ``_WRITE_WAIT_US``; a frame that still does not go out is dropped and counted, and
    the next frame starts with a 0x00 so the host's receiver discards the partial one.
    While the host does not read, frames are dropped at once.
    """

    def __init__(self):
        self._readable = select.poll()
        self._readable.register(sys.stdin, select.POLLIN)
        self._writable = select.poll()
        self._writable.register(sys.stdout, select.POLLOUT)
        self._partial = False  # a frame's beginning went out without its end
        self._stalled = False  # the last frame was dropped
        self.frames_dropped = 0

    def read(self):
        """Bytes available now (possibly empty), without blocking."""
        data = bytearray()
        while self._readable.poll(0) and len(data) < 64:
            data += sys.stdin.buffer.read(1)
        return bytes(data)

    def write(self, frame):
        """Send one encoded frame whole, or drop it and count it; True if it went out."""
        if self._stalled and not self._writable.poll(0):
            self.frames_dropped += 1
            return False
        data = (b"\x00" + frame) if self._partial else frame
        sent = 0
        waited_us = 0
        while sent < len(data):
            written = 0
            if self._writable.poll(0):
                written = sys.stdout.buffer.write(data[sent:]) or 0
                sent += written
            if not written:
                if waited_us >= _WRITE_WAIT_US:
                    break
                time.sleep_us(_WRITE_POLL_US)
                waited_us += _WRITE_POLL_US
        if sent < len(data):
            self._partial = self._partial or sent > 0
            self._stalled = True
            self.frames_dropped += 1
            return False
        self._partial = False
        self._stalled = False
        return True


def sleep_briefly():
    """Yield the CPU for a moment in the main loop."""
    time.sleep_us(50)
