"""A model of the MicroPython rp2 port that ``hal_rp2.py`` and ``main.py`` run against.

:class:`Board` is one Raspberry Pi Pico: GPIO pads, PIO0/PIO1, the DMA channels, the
1 MHz timer, the watchdog, SRAM buffers the firmware hands to DMA, and the USB CDC port
with a host at its other end. :func:`firmware` installs it as the ``machine``, ``rp2``,
``micropython`` and ``uctypes`` modules, imports the firmware's ``hal_rp2`` and ``main``
from ``firmware/rp2040`` unchanged, and binds their ``time``, ``sys``, ``os``, ``select``
and ``gc`` to the model's versions of those MicroPython modules. Plain CPython.

Time is ``Board.cycle``, system clock cycles (125 MHz) since the timer read 0. Only the
CPU side moves it: every modelled call costs ``CALL_CYCLES``, ``time.sleep_us`` its
length, a stall a test injects (a GC pause, an interrupt) its length; before a call takes
effect the hardware runs up to the new time. Pure Python between calls costs nothing.

The output state machines execute their real program words in ``pioemu`` (the words of
the model's ``asm_pio``, which a test compares with ``adafruit_pioasm``); loops that only
count (``jmp x-- self``) and stalls (``wait``, ``pull block`` on an empty FIFO) are skipped
over in one step, which changes no cycle. The strobe timestamper
(``pio_programs.STROBE_TIMESTAMPS``) is modelled from its contract instead (the word it
pushes for an edge; a test checks that against ``pioemu``).

``rp2_contract.py`` is the same port for the MicroPython VM, with the output state
machines by contract; the two share the exceptions, DMA ``pack_ctrl`` and channel claim,
``time`` and ``select.poll``.

Anything the firmware does that the model does not cover raises :class:`Unmodelled`;
a busy-wait that could never end raises :class:`WouldHang`. Both are BaseExceptions, so
the firmware's own ``except Exception`` cannot swallow them.

Sources, one per behaviour, in the docstrings: [rp2_pio.c], [rp2_dma.c], [machine_pin.c],
[mp_usbd_cdc.c] (MicroPython ports/rp2 and shared/tinyusb), [rp2.py] (ports/rp2/modules),
[sdk] (pico-sdk hardware_pio / hardware_dma), [DS x.y] (RP2040 datasheet section).
"""

import bisect
import contextlib
import dataclasses
import importlib
import random
import sys
import types
from collections import deque
from pathlib import Path

import pioemu
from rp2_contract import (  # the parts both models share
    POLLIN,
    POLLOUT,
    TREQ_PERMANENT,
    Emitter,
    ModelStop,  # noqa: F401 (part of this module's interface)
    Unmodelled,
    WatchdogReset,
    WouldHang,
    claim_dma_channel,
    pack_dma_ctrl,
    poll_type,
    time_functions,
)

FIRMWARE_DIR = Path(__file__).resolve().parent.parent / "rp2040"
SYS_CLOCK_HZ = 125_000_000
CYCLES_PER_US = SYS_CLOCK_HZ // 1_000_000
CALL_CYCLES = 40  # what the model charges for each modelled call (0.32 us)

TIMER_RAWH = 0x40054024
TIMER_RAWL = 0x40054028
PIO_BASES = (0x50200000, 0x50300000)
DMA_BASE = 0x50000000
DMA_CHANNELS = 12
DMA_MULTI_CHAN_TRIGGER = DMA_BASE + 0x430
DMA_CHAN_ABORT = DMA_BASE + 0x444
SRAM_BASE = 0x20000000
GC_BLOCK_BYTES = 16


def _signed32(value):
    return value - (1 << 32) if value & 0x80000000 else value


# -- GPIO -----------------------------------------------------------------------------


class Gpio:
    """One pad: its function, SIO output, pulls, an external driver, and its level history.

    [machine_pin.c] ``init(mode=OUT, value=v)`` sets the output value, then makes the pin
    an SIO output; ``init`` configures the pulls every time (None: no pull).
    [DS 2.19.2] the pad follows the selected function's output when its output enable is
    set, else the external driver or the pull; a floating input reads 0 in the model.
    """

    def __init__(self, number, cycle):
        self.number = number
        self.function = "SIO"
        self.sio_out_enable = False
        self.sio_value = 0
        self.pull = 0  # 0 none, 1 up, 2 down
        self.external = None  # sorted [(cycle, level)] a test drives the pad with
        self.history = [(cycle, 0)]  # pad level changes

    def level_at(self, cycle):
        """The pad level at ``cycle`` (changes at or before it count)."""
        i = bisect.bisect_right(self.history, (cycle, 2)) - 1
        return self.history[max(i, 0)][1]

    def changes(self, after, until):
        """Pad changes ``(cycle, level)`` with ``after < cycle <= until``."""
        lo = bisect.bisect_right(self.history, (after, 2))
        hi = bisect.bisect_right(self.history, (until, 2))
        return self.history[lo:hi]

    def set_level(self, cycle, level):
        if self.history[-1][1] != level:
            if self.history[-1][0] == cycle:
                self.history.pop()
                if self.history and self.history[-1][1] == level:
                    return
            self.history.append((cycle, level))

    def external_level(self, cycle):
        if self.external:
            i = bisect.bisect_right(self.external, (cycle, 2)) - 1
            if i >= 0:
                return self.external[i][1]
        return 1 if self.pull == 1 else 0

    def driven_by_pio(self, pio_index):
        return self.function == "PIO%d" % pio_index


# -- PIO ------------------------------------------------------------------------------


_STROBE_WORDS = []  # the assembled strobe_timestamps words, filled on first use


def _strobe_program_words():
    if not _STROBE_WORDS:
        import adafruit_pioasm

        sys.path.insert(0, str(FIRMWARE_DIR))
        try:
            text = importlib.import_module("pio_programs").STROBE_TIMESTAMPS
        finally:
            sys.path.remove(str(FIRMWARE_DIR))
        _STROBE_WORDS.extend(adafruit_pioasm.Program(text).assembled)
    return _STROBE_WORDS


class StateMachineModel:
    """One state machine: FIFOs, enable, and its program running in pioemu.

    [sdk pio_sm_init] disables the SM, clears both FIFOs, restarts it and jumps to the
    program start. [DS 3.2.4] TX and RX FIFOs are 4 words, 8 in the joined direction.
    [DS 3.5.6.3] inputs pass a 2-cycle synchroniser. [DS 3.4.2] ``jmp x--`` tests X, then
    decrements it, one cycle per pass; side-set applies even while an instruction stalls.
    """

    SYNC_CYCLES = 2
    SIDE_PIN = 1  # pioemu's pin for the side-set output
    IN_PIN = 0  # pioemu's pin 0 is the SM's in_base

    def __init__(self, board, pio, index):
        self.board = board
        self.pio = pio
        self.index = index
        self.program = None
        self.state = None
        self.rx = deque()
        self.join_rx = False
        self.claimed = False
        self.sideset_gpio = None
        self.in_gpio = None
        self.jmp_gpio = None
        self.strobe = None  # the strobe timestamper model when that program runs

    @property
    def tx(self):
        return self.state.transmit_fifo

    def tx_depth(self):
        return 4

    def rx_depth(self):
        return 8 if self.join_rx else 4

    def init(self, program, sideset_gpio, in_gpio, jmp_gpio):
        """[sdk pio_sm_init] disabled, FIFOs cleared, PC at the program start."""
        self.pio.set_enabled(self.index, False)
        self.program = program
        self.join_rx = program.settings.get("fifo_join") == 2
        self.sideset_gpio, self.in_gpio, self.jmp_gpio = sideset_gpio, in_gpio, jmp_gpio
        self.state = pioemu.State(pin_directions=1 << self.SIDE_PIN)
        self.rx.clear()
        self.strobe = None
        if program.words == _strobe_program_words():
            self.strobe = StrobeTimestamper(self)

    def enable(self, cycle):
        """[DS 3.5.1] an enabled SM runs from where it stopped, from this cycle on."""
        if self.strobe is not None:
            self.strobe.start(cycle)
        elif self.state is not None:
            self.state = _replace(self.state, clock=cycle)

    def run_to(self, target):
        if self.strobe is not None:
            self.strobe.run_to(target)
            return
        while self.state.clock < target:
            if not self._skip(target):
                self._emulate(target)

    # The first instruction of a step runs at ``state.clock`` (a global cycle).
    def _side_value(self, opcode):
        count = self.program.sideset_count
        if count == 0:
            return None
        bits = (opcode >> 8) & 0x1F
        if self.program.sideset_opt:
            if not bits & 0x10:
                return None
            return (bits >> (5 - count)) & ((1 << (count - 1)) - 1)
        return bits >> (5 - count)

    def _pin_matches(self, opcode):
        side = self._side_value(opcode)
        return side is None or side == (self.state.pin_values >> self.SIDE_PIN) & 1

    def _skip(self, target):
        """Jump over a counting loop or a stall in one step; False if none is here."""
        s = self.state
        opcode = self.program.words[s.program_counter]
        kind = opcode >> 13
        if not self._pin_matches(opcode) or opcode & 0x1F00 & ~self._side_mask():
            return False  # a side-set change or a delay: step it
        if kind == 0 and opcode & 0x1F == s.program_counter:
            condition = (opcode >> 5) & 7
            register = {2: "x_register", 4: "y_register"}.get(condition)
            count = getattr(s, register) if register else 0
            if count == 0:
                return False
            n = min(count, target - s.clock)
            self.state = _replace(s, clock=s.clock + n, **{register: count - n})
            return True
        if kind == 1 and (opcode >> 5) & 3 == 1:
            polarity = (opcode >> 7) & 1
            if self._input_level(s.clock) == polarity:
                return False
            change = self._next_input_change(s.clock, target)
            self.state = _replace(s, clock=change)
            return True
        if opcode & 0xE0E0 == 0x80A0:  # pull block
            self.board.dma.service()
            if self.tx:
                return False
            self.state = _replace(self.state, clock=target)
            return True
        return False

    def _side_mask(self):
        return ((1 << self.program.sideset_count) - 1) << (13 - self.program.sideset_count)

    def _input_level(self, clock):
        if self.in_gpio is None:
            return 0
        return self.board.gpio[self.in_gpio].level_at(clock - self.SYNC_CYCLES)

    def _next_input_change(self, clock, target):
        pad = self.board.gpio[self.in_gpio]
        for cycle, _level in pad.changes(clock - self.SYNC_CYCLES, target):
            return min(cycle + self.SYNC_CYCLES, target)
        return target

    def _emulate(self, target):
        """Step pioemu until the next skippable instruction or ``target``."""
        first = [True]

        def stop_when(opcode, s):
            self.state = s
            self.board.dma.service()
            if s.clock >= target:
                return True
            if first[0]:
                first[0] = False
                return False
            return self._skippable(opcode)

        def input_source(s: pioemu.State) -> int:
            return self._input_level(s.clock) << self.IN_PIN

        for before, after in pioemu.emulate(
            list(self.program.words),
            stop_when=stop_when,
            initial_state=self.state,
            input_source=input_source,
            side_set_base=self.SIDE_PIN,
            side_set_count=self.program.sideset_count,
            wrap_target=self.program.wrap_target,
            wrap_top=self.program.wrap_top,
        ):
            self.state = after
            was = (before.pin_values >> self.SIDE_PIN) & 1
            now = (after.pin_values >> self.SIDE_PIN) & 1
            if was != now and self.sideset_gpio is not None:
                self.pio.drive(self.sideset_gpio, before.clock, now)

    def _skippable(self, opcode):
        kind = opcode >> 13
        return (
            (kind == 0 and opcode & 0x1F == self.state.program_counter)
            or kind == 1
            or (opcode & 0xE0E0 == 0x80A0)
        )

    def push_tx(self, value):
        if len(self.tx) >= self.tx_depth():
            return  # [DS 3.2.4] a write to a full TX FIFO is lost
        self.tx.append(value & 0xFFFFFFFF)

    def pop_rx(self):
        return self.rx.popleft() if self.rx else 0


def _replace(state, **changes):
    return dataclasses.replace(state, **changes)


class StrobeTimestamper:
    """``strobe_timestamps`` from its contract: the word it pushes for each input edge.

    From the program text: X starts at 0xFFFFFFFF and drops once every 2 cycles; the
    synchronised input is sampled at every even cycle from cycle 2 except the two inside
    the 6-cycle path that follows a detected edge; a sample that differs from the last
    pushes X as it was at that sample (``0xFFFFFFFF - (sample // 2 - 1)``), ``push
    noblock`` (lost when the RX FIFO is full, [DS 3.4.6]).
    """

    def __init__(self, sm):
        self.sm = sm
        self.origin = None
        self.last_level = 0
        self.next_sample = 2
        self.done = 0  # local cycles up to which every input change is handled

    def start(self, cycle):
        self.origin = cycle
        self.done = 0

    def run_to(self, target):
        if self.origin is None:
            return
        pad = self.sm.board.gpio[self.sm.jmp_gpio]
        sync = StateMachineModel.SYNC_CYCLES
        limit = target - self.origin
        while True:
            changes = pad.changes(self.origin + self.done - sync, target - sync)
            candidates = [c - self.origin + sync for c, _ in changes]
            if pad.level_at(self.origin - sync) and self.done == 0:
                candidates.insert(0, 0)
            if not candidates:
                self.done = max(self.done, limit)
                return
            sample = max(candidates[0] + (candidates[0] & 1), self.next_sample)
            if sample > limit:
                self.done = max(self.done, candidates[0] - 1)
                return
            level = pad.level_at(self.origin + sample - sync)
            self.done = sample
            if level != self.last_level:
                self.last_level = level
                self.next_sample = sample + 6
                if len(self.sm.rx) < self.sm.rx_depth():
                    self.sm.rx.append((0xFFFFFFFF - (sample // 2 - 1)) & 0xFFFFFFFF)
                self.sm.board.dma.service()
            else:
                self.next_sample = max(self.next_sample, sample + 2)


class Pio:
    """One PIO block: CTRL, its four state machines, instruction memory, pin outputs.

    [DS 3.7 CTRL] bits 3:0 SM_ENABLE, 7:4 SM_RESTART, 11:8 CLKDIV_RESTART. [DS 3.5.6] the
    block holds one output level and direction per GPIO that all its SMs write; a stopped
    SM leaves its pins as they are. [rp2_pio.c] a program is loaded once per PIO; 32
    instruction words in all (OSError ENOMEM beyond).
    """

    def __init__(self, board, index):
        self.board = board
        self.index = index
        self.sms = [StateMachineModel(board, self, i) for i in range(4)]
        self.enabled_mask = 0
        self.loaded = []
        self.out_level = {}

    def load(self, program):
        if program not in self.loaded:
            used = sum(len(p.words) for p in self.loaded)
            if used + len(program.words) > 32:
                raise OSError(12, "ENOMEM")
            self.loaded.append(program)

    def set_enabled(self, sm_index, on):
        bit = 1 << sm_index
        if on and not self.enabled_mask & bit:
            self.enabled_mask |= bit
            self.sms[sm_index].enable(self.board.cycle)
        elif not on:
            self.enabled_mask &= ~bit

    def write_ctrl(self, value):
        for i in range(4):
            self.set_enabled(i, value >> i & 1)
        if (value >> 4) & 0xF:
            raise Unmodelled("PIO CTRL SM_RESTART")

    def drive(self, gpio, cycle, level):
        self.out_level[gpio] = level
        pad = self.board.gpio[gpio]
        if pad.driven_by_pio(self.index):
            pad.set_level(cycle, level)

    def run_to(self, target):
        for i, sm in enumerate(self.sms):
            if self.enabled_mask >> i & 1:
                sm.run_to(target)


# -- DMA ------------------------------------------------------------------------------


class DmaChannel:
    """One DMA channel's registers and state.

    [DS 2.5.7] CTRL: EN 0, DATA_SIZE 3:2, INCR_READ 4, INCR_WRITE 5, RING_SIZE 9:6,
    RING_SEL 10, CHAIN_TO 14:11, TREQ_SEL 20:15, BUSY 24. [DS 2.5.1.1] a trigger (a write
    of a nonzero value to a trigger alias, MULTI_CHAN_TRIGGER, a chain) starts the channel
    only if EN is set, copying TRANS_COUNT's reload value into the live count; EN clear
    pauses a busy channel. [DS 2.5.5.3] CHAN_ABORT clears the transfer counter and the
    channel goes idle. [DS 2.5.1.3] on completion the channel triggers CHAIN_TO unless it
    names itself.
    """

    def __init__(self, index):
        self.index = index
        self.claimed = False
        self.read_addr = 0
        self.write_addr = 0
        self.reload = 0
        self.count = 0
        self.ctrl = 0
        self.busy = False

    def field(self, shift, bits):
        return (self.ctrl >> shift) & ((1 << bits) - 1)

    def register(self, offset):
        if offset == 0x00:
            return self.read_addr
        if offset == 0x04:
            return self.write_addr
        if offset == 0x08:
            return self.count
        if offset in (0x0C, 0x10):
            return self.ctrl | (self.busy << 24)
        raise Unmodelled("DMA channel register +0x%02x read" % offset)


class Dma:
    """The DMA block: channels, claims, paced transfers.

    [DS 2.5.3] a paced channel transfers while its DREQ is asserted: PIO TX n while that
    FIFO is not full, PIO RX n while it is not empty; TREQ 0x3f is unpaced. The model moves
    a word in the cycle its DREQ allows it (the hardware takes a few cycles).
    [DS 2.5.7] DREQ numbers: PIO0 TX0-3 0-3, RX 4-7; PIO1 TX 8-11, RX 12-15.
    """

    def __init__(self, board):
        self.board = board
        self.channels = [DmaChannel(i) for i in range(DMA_CHANNELS)]
        self._servicing = False

    def trigger(self, index):
        ch = self.channels[index]
        if ch.busy:
            raise Unmodelled("a trigger of busy DMA channel %d" % index)
        if ch.ctrl & 1:
            ch.busy = True
            ch.count = ch.reload

    def abort(self, mask):
        for ch in self.channels:
            if mask >> ch.index & 1:
                ch.busy = False
                ch.count = 0

    def write_register(self, index, offset, value):
        ch = self.channels[index]
        trigger = offset in (0x0C, 0x1C, 0x2C, 0x3C)
        if offset in (0x00, 0x14, 0x28, 0x3C):
            ch.read_addr = value
        elif offset in (0x04, 0x18, 0x2C, 0x34):
            ch.write_addr = value
        elif offset in (0x08, 0x1C, 0x24, 0x38):
            ch.reload = value
        elif offset in (0x0C, 0x10, 0x20, 0x30):
            ch.ctrl = value & ~(1 << 24)
        else:
            raise Unmodelled("DMA channel register +0x%02x write" % offset)
        if trigger and value:
            self.trigger(index)
        self.service()

    def _dreq(self, ch):
        treq = ch.field(15, 6)
        if treq == TREQ_PERMANENT:
            return True
        if treq >= 16:
            raise Unmodelled("DMA TREQ %d" % treq)
        sm = self.board.pio[treq // 8].sms[treq % 4]
        if sm.state is None:
            return False
        if treq % 8 < 4:
            return len(sm.tx) < sm.tx_depth()
        return bool(sm.rx)

    def service(self):
        """Move every word the DREQs allow now."""
        if self._servicing:
            return
        self._servicing = True
        try:
            for _ in range(100_000):
                moved = False
                for ch in self.channels:
                    if ch.busy and ch.ctrl & 1 and ch.count and self._dreq(ch):
                        self._transfer(ch)
                        moved = True
                if not moved:
                    return
            raise Unmodelled("DMA transfers without end")
        finally:
            self._servicing = False

    def _transfer(self, ch):
        if ch.field(2, 2) != 2:
            raise Unmodelled("DMA transfer sizes other than 32 bits")
        value = self.board.bus_read(ch.read_addr, cpu=False)
        self.board.bus_write(ch.write_addr, value, cpu=False)
        ring = ch.field(6, 4)
        ring_write = ch.field(10, 1)
        if ch.field(4, 1):
            ch.read_addr = _ring_step(ch.read_addr, 0 if ring_write else ring)
        if ch.field(5, 1):
            ch.write_addr = _ring_step(ch.write_addr, ring if ring_write else 0)
        ch.count -= 1
        if ch.count == 0:
            ch.busy = False
            chain = ch.field(11, 4)
            if chain != ch.index:
                self.trigger(chain)


def _ring_step(address, ring_bits):
    """[DS 2.5.1.4] with RING_SIZE n the address wraps on a 2**n byte boundary."""
    if not ring_bits:
        return address + 4
    mask = (1 << ring_bits) - 1
    return (address & ~mask) | ((address + 4) & mask)


# -- memory, USB, watchdog ------------------------------------------------------------


class Memory:
    """SRAM buffers the firmware gave an address (``uctypes.addressof``, DMA config).

    [py/gc.c] heap blocks are 16 bytes on a 32-bit port: a buffer's address is a multiple
    of 16. The model keeps every buffer alive once it has an address.
    """

    def __init__(self):
        self._next = SRAM_BASE + 0x4000
        self._starts = []
        self._regions = []
        self._by_id = {}

    def address_of(self, obj):
        key = id(obj)
        if key not in self._by_id:
            view = memoryview(obj).cast("B")
            start = self._next
            self._next = (start + len(view) + GC_BLOCK_BYTES * 2 - 1) & ~(GC_BLOCK_BYTES - 1)
            self._by_id[key] = start
            self._starts.append(start)
            self._regions.append((start, obj, view))
        return self._by_id[key]

    def find(self, address):
        i = bisect.bisect_right(self._starts, address) - 1
        if i >= 0:
            start, _obj, view = self._regions[i]
            if address + 4 <= start + len(view):
                return view, address - start
        return None


class Usb:
    """The USB CDC port and the host on the other side.

    [mp_usbd_cdc.c] received bytes wait in a ring the firmware reads from ``sys.stdin``;
    a write to a connected host (DTR set) goes out in chunks of up to 64 bytes: while a
    chunk does not fit in the 256-byte TX FIFO it waits up to
    MICROPY_HW_USB_CDC_TX_TIMEOUT (500 ms, ports/rp2/mphalport.h), then writes what fits
    and returns the count written (0 stops it); ``select`` reports the port writable
    while the FIFO has room. A reading host empties the FIFO at once in the model.

    A host that closes the port drops DTR ([tinyusb cdc_device.c] SET_CONTROL_LINE_STATE:
    the TX FIFO becomes overwritable while DTR is clear). Then every write goes into the
    FIFO whole, at once, overwriting the oldest bytes, and returns its full length; the
    port is always writable ("always allow write when not connected, fifo will retain
    latest", mp_usbd_cdc.c). The firmware cannot see DTR through stdin/stdout. Each
    write flushes: the first packet (up to 64 bytes) leaves the FIFO for the IN endpoint
    and waits there, unread. When the host opens the port again (DTR set) that packet and
    then the FIFO's latest bytes reach it first (``tud_sof_cb`` flushes them), before
    anything written after the open; bytes the host sent before it closed the port stay
    in the receive ring.
    """

    TX_FIFO_BYTES = 256
    CHUNK_BYTES = 64
    TX_TIMEOUT_US = 500_000

    def __init__(self, board):
        self.board = board
        self.arriving = []  # [(cycle, bytes)] the host sends
        self.rx = bytearray()
        self.tx_fifo = bytearray()
        self.in_flight = bytearray()  # the packet queued on the IN endpoint, unread
        self.to_host = bytearray()
        self.host_reading = True
        self.connected = True  # DTR: a host has the port open
        self.overwritten = 0  # bytes lost to the overwritable FIFO while disconnected

    def host_send(self, data, at_cycle=None):
        """The host sends ``data`` (arriving at ``at_cycle``, or now)."""
        at = self.board.cycle if at_cycle is None else at_cycle
        self.arriving.append((at, bytes(data)))
        self.arriving.sort(key=lambda item: item[0])

    def host_close(self):
        """The host closes the port: DTR drops."""
        self.update()
        self.connected = False

    def host_open(self):
        """The host opens the port again: DTR set, the stale bytes go out first."""
        self.connected = True
        self.update()

    def update(self):
        now = self.board.cycle
        while self.arriving and self.arriving[0][0] <= now:
            self.rx += self.arriving.pop(0)[1]
        if not self.connected:
            if not self.in_flight and self.tx_fifo:  # tud_cdc_write_flush
                self.in_flight += self.tx_fifo[: self.CHUNK_BYTES]
                del self.tx_fifo[: self.CHUNK_BYTES]
        elif self.host_reading:
            self.to_host += self.in_flight + self.tx_fifo
            self.in_flight.clear()
            self.tx_fifo.clear()

    def room(self):
        self.update()
        return self.TX_FIFO_BYTES - len(self.tx_fifo)

    def writable(self):
        """[mp_usbd_cdc.c mp_usbd_cdc_poll_interfaces] POLLOUT."""
        return not self.connected or self.room() > 0

    def write(self, data):
        if not self.connected:
            self.update()
            self.tx_fifo += data
            excess = len(self.tx_fifo) - self.TX_FIFO_BYTES
            if excess > 0:
                del self.tx_fifo[:excess]
                self.overwritten += excess
            self.update()
            return len(data)
        written = 0
        while written < len(data):
            n = min(self.CHUNK_BYTES, len(data) - written)
            if self.room() < n:
                self.board.cpu(self.TX_TIMEOUT_US * CYCLES_PER_US)
            n = min(n, self.room())
            if n == 0:
                break
            self.tx_fifo += data[written : written + n]
            written += n
            self.update()
        return written


class Watchdog:
    """[ports/rp2/machine_wdt.c] ``WDT(timeout=ms)``, 1 to 8388 ms; ``feed`` restarts the
    count; it cannot be stopped. The model raises WatchdogReset when it runs out."""

    def __init__(self, board, timeout_ms):
        if not 1 <= timeout_ms <= 8388:
            raise ValueError("WDT timeout out of range")
        self.board = board
        self.timeout_cycles = timeout_ms * 1000 * CYCLES_PER_US
        self.feeds = 0
        self.feed()

    def feed(self):
        self.deadline = self.board.cycle + self.timeout_cycles
        self.feeds += 1


# -- the board ------------------------------------------------------------------------


class Board:
    """One modelled Pico; ``boot_us`` is the timer at the firmware's start.

    [DS 4.6] TIMERAWH/TIMERAWL: the 64-bit microsecond timer, read without latching.
    [extmod/machine_mem.c] a ``machine.mem32`` load goes through ``mp_obj_new_int``, a
    signed 32-bit int on the RP2040: values of 2**31 and more read negative.
    ``machine`` is the board's ``os.uname().machine`` ([mpconfigport.h]: board name
    "with" the chip name).
    """

    def __init__(self, boot_us=1_000_000, machine="Raspberry Pi Pico with RP2040", seed=1):
        self.cycle = boot_us * CYCLES_PER_US
        self.machine = machine
        self.random = random.Random(seed)
        self.gpio = [Gpio(n, self.cycle) for n in range(30)]
        self.pio = [Pio(self, 0), Pio(self, 1)]
        self.dma = Dma(self)
        self.memory = Memory()
        self.usb = Usb(self)
        self.watchdog = None
        self.sys_clock_hz = SYS_CLOCK_HZ
        self.kbd_intr_char = 3
        self.stalls = []  # [cycle, length]: the CPU stops there (GC pause, interrupt)
        self.write_stalls = {}  # address -> cycles: the next CPU write there comes later
        self.stalls_after_write = {}  # address -> cycles: the CPU stops after that write
        self.read_faults = {}  # address -> exception: the next CPU read there raises it
        self.ctrl_writes = []  # (cycle, pio, value) of every PIO CTRL write
        self.modules = _modules(self)
        self._synced = self.cycle

    # CPU time
    def now_us(self):
        return self.cycle // CYCLES_PER_US

    def stall_at(self, at_us, length_us):
        """The CPU stops for ``length_us`` once it reaches ``at_us`` (the hardware runs)."""
        self.stalls.append([at_us * CYCLES_PER_US, length_us * CYCLES_PER_US])
        self.stalls.sort()

    def cpu(self, cycles=CALL_CYCLES):
        """One modelled call of ``cycles``; the hardware catches up when it is touched."""
        target = self.cycle + cycles
        while self.stalls and self.stalls[0][0] <= target:
            at, length = self.stalls.pop(0)
            target = max(target, at) + length
        self.cycle = target
        self.usb.update()
        if self.watchdog is not None and self.cycle > self.watchdog.deadline:
            raise WatchdogReset("not fed for %d ms" % (self.watchdog.timeout_cycles // 125_000))

    def touch(self):
        """A modelled call that looks at or changes the hardware."""
        self.cpu()
        self.sync()

    def sync(self):
        """Run the hardware (PIO, DMA, external inputs) up to the CPU's time."""
        target = self.cycle
        for pad in self.gpio:
            if pad.external is not None and self._pad_is_input(pad):
                for cycle, level in pad.external:
                    if self._synced < cycle <= target:
                        pad.set_level(cycle, level)
        self.pio[0].run_to(target)
        self.pio[1].run_to(target)
        self._synced = target
        self.dma.service()  # a FIFO cleared or filled by the CPU changes a DREQ

    def _pad_is_input(self, pad):
        return not (pad.function == "SIO" and pad.sio_out_enable) and not (
            pad.function.startswith("PIO")
        )

    def drive_input(self, gpio, edges):
        """A test drives pad ``gpio``: ``edges`` ``[(cycle, level)]``, from now on."""
        pad = self.gpio[gpio]
        pad.external = sorted(edges)
        self._update_pad(pad)

    def _update_pad(self, pad):
        if pad.function == "SIO" and pad.sio_out_enable:
            level = pad.sio_value
        elif pad.function.startswith("PIO"):
            level = self.pio[int(pad.function[3])].out_level.get(pad.number, 0)
        else:
            level = pad.external_level(self.cycle)
        pad.set_level(self.cycle, level)

    # bus
    def bus_read(self, address, cpu=True):
        if cpu:
            self.cpu()
            fault = self.read_faults.pop(address, None)
            if fault is not None:
                raise fault
        if address == TIMER_RAWL:
            return self.now_us() & 0xFFFFFFFF
        if address == TIMER_RAWH:
            return self.now_us() >> 32
        if cpu:
            self.sync()
        for index, base in enumerate(PIO_BASES):
            if base <= address < base + 0x1000:
                return self._pio_read(self.pio[index], address - base)
        if DMA_BASE <= address < DMA_BASE + 0x40 * DMA_CHANNELS:
            index, offset = divmod(address - DMA_BASE, 0x40)
            return self.dma.channels[index].register(offset)
        if address == DMA_CHAN_ABORT:
            return 0
        found = self.memory.find(address)
        if found is None:
            raise Unmodelled("read of address 0x%08x" % address)
        view, offset = found
        return int.from_bytes(view[offset : offset + 4], "little")

    def bus_write(self, address, value, cpu=True):
        value &= 0xFFFFFFFF
        if cpu:
            self.cpu(CALL_CYCLES + self.write_stalls.pop(address, 0))
            self.sync()
        for index, base in enumerate(PIO_BASES):
            if base <= address < base + 0x1000:
                self._pio_write(self.pio[index], address - base, value)
                if cpu and address in self.stalls_after_write:
                    self.cpu(self.stalls_after_write.pop(address))
                return
        if DMA_BASE <= address < DMA_BASE + 0x40 * DMA_CHANNELS:
            index, offset = divmod(address - DMA_BASE, 0x40)
            self.dma.write_register(index, offset, value)
            return
        if address == DMA_MULTI_CHAN_TRIGGER:
            for index in range(DMA_CHANNELS):
                if value >> index & 1:
                    self.dma.trigger(index)
            self.dma.service()
            return
        if address == DMA_CHAN_ABORT:
            self.dma.abort(value)
            return
        found = self.memory.find(address)
        if found is None:
            raise Unmodelled("write of address 0x%08x" % address)
        view, offset = found
        view[offset : offset + 4] = value.to_bytes(4, "little")

    def _pio_read(self, pio, offset):
        if offset == 0x000:
            return pio.enabled_mask
        if 0x020 <= offset < 0x030:
            value = pio.sms[(offset - 0x020) // 4].pop_rx()
            self.dma.service()
            return value
        raise Unmodelled("PIO%d register +0x%03x read" % (pio.index, offset))

    def _pio_write(self, pio, offset, value):
        if offset == 0x000:
            self.ctrl_writes.append((self.cycle, pio.index, value))
            pio.write_ctrl(value)
            return
        if 0x010 <= offset < 0x020:
            pio.sms[(offset - 0x010) // 4].push_tx(value)
            return
        raise Unmodelled("PIO%d register +0x%03x write" % (pio.index, offset))

    # what tests look at
    def level(self, gpio):
        """The pad level of ``gpio`` now."""
        self.sync()
        return self.gpio[gpio].level_at(self.cycle)

    def rising_edges(self, gpio, after=0):
        """Cycles of the rising edges on pad ``gpio`` after cycle ``after``."""
        self.sync()
        history = self.gpio[gpio].history
        return [c for i, (c, level) in enumerate(history) if level and i and c > after]


# -- the modules ----------------------------------------------------------------------


def _modules(board):
    """The model's ``machine``, ``rp2``, ``micropython``, ``uctypes``, ``time``, ``sys``,
    ``os``, ``select`` and ``gc``."""
    modules = {}
    for name, build in (
        ("machine", _machine),
        ("rp2", _rp2),
        ("micropython", _micropython),
        ("uctypes", _uctypes),
        ("time", _time),
        ("sys", _sys),
        ("os", _os),
        ("select", _select),
        ("gc", _gc),
    ):
        module = types.ModuleType(name)
        module.__dict__.update(build(board))
        modules[name] = module
    return modules


def _machine(board):
    class Pin:
        """[machine_pin.c] constants and ``init``/``value`` as on the rp2 port."""

        IN = 0
        OUT = 1
        OPEN_DRAIN = 2
        ALT = 3
        PULL_UP = 1
        PULL_DOWN = 2
        _pins = {}

        def __new__(cls, number, *args, **kwargs):
            pin = cls._pins.get(number)
            if pin is None:
                pin = object.__new__(cls)
                pin.number = number
                cls._pins[number] = pin
            return pin

        def __init__(self, number, *args, **kwargs):
            if args or kwargs:
                self.init(*args, **kwargs)

        def init(self, mode=None, pull=None, *, value=None, alt=None):
            board.touch()
            pad = board.gpio[self.number]
            if mode == Pin.IN:
                pad.function, pad.sio_out_enable = "SIO", False
            elif mode == Pin.OUT:
                if value is not None:
                    pad.sio_value = 1 if value else 0
                pad.function, pad.sio_out_enable = "SIO", True
            elif mode is not None:
                raise Unmodelled("Pin mode %r" % mode)
            pad.pull = pull or 0
            board._update_pad(pad)

        def value(self):
            board.touch()
            return board.gpio[self.number].level_at(board.cycle)

    class _Mem32:
        def __getitem__(self, address):
            return _signed32(board.bus_read(address))

        def __setitem__(self, address, value):
            board.bus_write(address, value)

    def freq(hz=None):
        board.touch()
        if hz is None:
            return board.sys_clock_hz
        if hz != SYS_CLOCK_HZ:
            raise Unmodelled("a system clock other than 125 MHz")
        board.sys_clock_hz = hz
        return None

    def WDT(id=0, timeout=5000):  # noqa: N802 (MicroPython's name)
        board.touch()
        board.watchdog = Watchdog(board, timeout)
        return board.watchdog

    return {"Pin": Pin, "mem32": _Mem32(), "freq": freq, "WDT": WDT}


def _rp2(board):
    class PIO:
        """[rp2_pio.c] the constants the firmware uses."""

        IN_LOW = 0
        IN_HIGH = 1
        OUT_LOW = 2
        OUT_HIGH = 3
        SHIFT_LEFT = 0
        SHIFT_RIGHT = 1
        JOIN_NONE = 0
        JOIN_TX = 1
        JOIN_RX = 2

    def asm_pio(**settings):
        return lambda function: Emitter(settings).assemble(function)

    def _gpio(pin):
        return None if pin is None else pin.number

    class StateMachine:
        """[rp2_pio.c] ``StateMachine(id, prog, freq, *, in_base, jmp_pin, sideset_base)``.

        Init: the program is loaded into its PIO once; pio_sm_init (disabled, FIFOs
        cleared); for a side-set base the PIO output is set to the program's
        ``sideset_init`` level, its direction to out, the pin's function to the PIO.
        ``put`` busy-waits while the TX FIFO is full; ``active`` sets or reads the
        enable bit. Only a clock divider of 1 is modelled.
        """

        def __init__(self, sm_id, program=None, freq=-1, *, in_base=None, jmp_pin=None,
                     sideset_base=None):  # fmt: skip
            board.touch()
            pio = board.pio[sm_id // 4]
            self._sm = pio.sms[sm_id % 4]
            self._sm.claimed = True
            if program is None:
                return
            if freq not in (-1, board.sys_clock_hz):
                raise Unmodelled("a PIO clock divider other than 1")
            pio.load(program)
            self._sm.init(program, _gpio(sideset_base), _gpio(in_base), _gpio(jmp_pin))
            if sideset_base is not None:
                init = program.settings.get("sideset_init")
                pin = sideset_base.number
                pio.out_level[pin] = init & 1
                pad = board.gpio[pin]
                pad.function = "PIO%d" % pio.index
                board._update_pad(pad)

        def put(self, value, shift=0):
            for _ in range(10_000):
                board.touch()
                if len(self._sm.tx) < self._sm.tx_depth():
                    self._sm.push_tx(value << shift)
                    return
            raise WouldHang(
                "StateMachine(%d).put: the TX FIFO stays full (SM %s): put would busy-wait "
                "forever" % (self._id(), "enabled" if self.active() else "disabled")
            )

        def active(self, value=None):
            board.touch()
            if value is not None:
                self._sm.pio.set_enabled(self._sm.index, bool(value))
            return bool(self._sm.pio.enabled_mask >> self._sm.index & 1)

        def _id(self):
            return self._sm.pio.index * 4 + self._sm.index

    class DMA:
        """[rp2_dma.c] one claimed channel (the lowest free one, [sdk]); OSError EBUSY when
        none is free. ``close`` (and the finaliser) only unclaims it: the channel keeps
        running. ``active(0)`` aborts and waits until it stopped; ``active()`` is BUSY.
        ``config`` writes read, write, count, ctrl in that order, the last one through
        its trigger alias when ``trigger``. ``pack_ctrl`` starts from: EN, DATA_SIZE 2,
        INCR_READ, INCR_WRITE, TREQ 0x3f, IRQ_QUIET, CHAIN_TO the channel itself.
        ``count`` reads TRANS_COUNT; the ``ctrl`` setter writes AL1_CTRL (no trigger).
        A buffer given as an address is its data address (``uctypes.addressof``).
        """

        def __init__(self):
            board.touch()
            self._ch = claim_dma_channel(board.dma.channels)
            self.channel = self._ch.index

        def _check(self):
            if self._ch is None:
                raise ValueError("channel closed")

        def _base(self):
            return DMA_BASE + 0x40 * self._ch.index

        def pack_ctrl(self, **fields):
            return pack_dma_ctrl(self.channel, fields)

        def config(self, *, read=None, write=None, count=None, ctrl=None, trigger=False):
            self._check()
            values = [(off, v) for off, v in ((0x00, read), (0x04, write), (0x08, count),
                                              (0x10, ctrl)) if v is not None]  # fmt: skip
            if trigger and not values:
                board.bus_write(DMA_MULTI_CHAN_TRIGGER, 1 << self._ch.index)
            for i, (offset, value) in enumerate(values):
                if trigger and i == len(values) - 1:
                    offset = {0x00: 0x3C, 0x04: 0x2C, 0x08: 0x1C, 0x10: 0x0C}[offset]
                board.bus_write(self._base() + offset, _address(board, value))

        def active(self, value=None):
            self._check()
            if value is not None:
                if value:
                    board.bus_write(DMA_MULTI_CHAN_TRIGGER, 1 << self._ch.index)
                else:
                    board.bus_write(DMA_CHAN_ABORT, 1 << self._ch.index)
            board.touch()
            return self._ch.busy

        @property
        def count(self):
            self._check()
            return board.bus_read(self._base() + 0x08)

        @property
        def ctrl(self):
            self._check()
            return board.bus_read(self._base() + 0x10)

        @ctrl.setter
        def ctrl(self, value):
            self._check()
            board.bus_write(self._base() + 0x10, value)

        def close(self):
            ch = getattr(self, "_ch", None)
            if ch is not None:
                ch.claimed = False
                self._ch = None

        __del__ = close

    return {"PIO": PIO, "asm_pio": asm_pio, "StateMachine": StateMachine, "DMA": DMA}


def _address(board, value):
    if isinstance(value, int):
        return value
    return board.memory.address_of(value)


def _micropython(board):
    def kbd_intr(char):
        """[py/modmicropython.c] sets the character that raises KeyboardInterrupt (-1: none)."""
        board.kbd_intr_char = char

    return {"kbd_intr": kbd_intr}


def _uctypes(board):
    def addressof(obj):
        """[extmod/moductypes.c] the address of a buffer object's data."""
        board.cpu()
        return board.memory.address_of(obj)

    return {"addressof": addressof}


def _time(board):
    return time_functions(board)


class _Stream:
    def __init__(self, board, out):
        self.board = board
        self.buffer = self
        self.out = out

    def read(self, n=-1):
        self.board.cpu()
        usb = self.board.usb
        usb.update()
        n = len(usb.rx) if n is None or n < 0 else n
        data = bytes(usb.rx[:n])
        del usb.rx[:n]
        return data

    def write(self, data):
        """[mp_usbd_cdc.c, py/stream.c] the count of bytes written (stdout.buffer)."""
        self.board.cpu()
        return self.board.usb.write(bytes(data))


def _sys(board):
    return {
        "platform": "rp2",
        "stdin": _Stream(board, False),
        "stdout": _Stream(board, True),
    }


def _os(board):
    def uname():
        """[extmod/modos.c] machine = board name "with" the MCU name."""
        fields = ("sysname", "nodename", "release", "version", "machine")
        values = ("rp2", "rp2", "1.24.1", "v1.24.1 on 2024-11-29", board.machine)
        return types.SimpleNamespace(**dict(zip(fields, values, strict=True)))

    def urandom(n):
        return bytes(board.random.randrange(256) for _ in range(n))

    return {"uname": uname, "urandom": urandom}


def _select(board):
    """[mp_usbd_cdc.c] stdin readable while bytes wait; stdout writable while the TX FIFO
    has room or no host has the port open."""
    poll = poll_type(board.cpu, lambda: bool(board.usb.rx), board.usb.writable)
    return {"poll": poll, "POLLIN": POLLIN, "POLLOUT": POLLOUT}


def _gc(board):
    def collect():
        board.cpu()

    return {"collect": collect}


# -- the loader -----------------------------------------------------------------------

_INSTALLED = ("machine", "rp2", "micropython", "uctypes")
_BOUND = ("time", "sys", "os", "select", "gc")
_FIRMWARE_HARDWARE = ("hal_rp2", "main")


@contextlib.contextmanager
def firmware(board, safe_mode_jumper=True):
    """``(hal_rp2, main)`` imported against ``board``; undone on exit.

    ``main`` runs its loop at import unless the safe-mode jumper ties GP22 low, so it is
    imported with the jumper in place (removed afterwards) and the test drives
    ``main.MainLoop`` itself.
    """
    saved = {name: sys.modules.get(name) for name in _INSTALLED + _FIRMWARE_HARDWARE}
    sys.modules.update({name: board.modules[name] for name in _INSTALLED})
    for name in _FIRMWARE_HARDWARE:
        sys.modules.pop(name, None)
    added_path = str(FIRMWARE_DIR) not in sys.path
    if added_path:
        sys.path.insert(0, str(FIRMWARE_DIR))
    try:
        hal = importlib.import_module("hal_rp2")
        _bind(hal, board)
        if safe_mode_jumper:
            board.drive_input(22, [(board.cycle, 0)])
        main = importlib.import_module("main")
        _bind(main, board)
        board.gpio[22].external = None
        yield hal, main
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module
        if added_path:
            sys.path.remove(str(FIRMWARE_DIR))


def _bind(module, board):
    for name in _BOUND:
        if name in module.__dict__:
            module.__dict__[name] = board.modules[name]
