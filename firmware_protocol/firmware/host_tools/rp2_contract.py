"""A MicroPython model of the rp2 port that ``hal_rp2.py`` and ``main.py`` run against in
the MicroPython WebAssembly VM, unchanged.

``rp2_model.py`` is the detailed model (the PIO programs' words executed in pioemu, DMA
moving every word, USB CDC with DTR); it needs CPython. This one states the same
behaviours by their contracts, in MicroPython: an output state machine produces the edges
its FIFO words stand for (cycle counts read off the programs' text and stated here
again, not taken from ``pio_plan``, so that a wrong overhead there shows: the RS train's
first rising edge
``lead + 6`` cycles after its enable, phases of ``count + 2``; a sequencer's first rising
edge ``gap + 7`` cycles after its origin, the SM start or the RS pin's next rising edge,
then gaps of ``count + 4`` and highs of ``count + 2``), with the words after its prologue
read through its DMA ring from memory (the reload channel's word is the address the data
channel restarts at: real memory of the VM, ``uctypes``); ``StateMachine()`` clears the
FIFO, which a DMA channel still feeding it fills again at once, and ``put`` into a full
FIFO of a stopped SM would wait forever (:class:`WouldHang`); a disabled SM leaves its pin
as it is. The timer, the pads, the watchdog, ``machine.mem32`` (negative from 2**31 on)
and a USB port whose host always reads are as in ``rp2_model``. Time is system clock
cycles; every modelled call costs ``CALL_CYCLES``. ``asm_pio`` assembles the programs
(the emitter ``rp2_model`` uses too), but the state machines do not execute the words.
Not modelled: the strobe timestampers' edges (their DMA rings stay empty), USB stalls
and DTR.

``lifecycle(script)`` runs ``main.MainLoop`` on one modelled board through a scripted
host (``firmware_driver`` style: JSON in, JSON out), for tests/test_firmware_hal.py.
"""

import binascii
import sys

CYCLES_PER_US = 125
CALL_CYCLES = 40
TICKS_US_PERIOD = 1 << 30
TIMER_RAWH = 0x40054024
TIMER_RAWL = 0x40054028
PIO_CTRL = (0x50200000, 0x50300000)
PIO0_TXF = 0x50200010
DMA_BASE = 0x50000000
DMA_CHANNELS = 12
TREQ_PERMANENT = 0x3F
SAFE_MODE_PIN = 22
SIDESET_LEAD = 6  # rs_pulse_train: first rise at lead + 6
PHASE_EXTRA = 2  # rs_pulse_train phases and pulse_sequence highs: count + 2
GAP_EXTRA = 4  # pulse_sequence gaps: count + 4
FIRST_EXTRA = 7  # pulse_sequence: the first rise comes gap + 7 after its origin
SYNC_CYCLES = 2  # the GPIO input synchroniser
POLLIN = 1
POLLOUT = 4


class ModelStop(BaseException):
    """The model stopped the firmware (``except Exception`` does not catch it)."""


class WouldHang(ModelStop):
    """A busy-wait on the board that would never end."""


class WatchdogReset(ModelStop):
    """The watchdog was not fed in time."""


class Unmodelled(ModelStop):
    """The firmware used something this model does not model."""


class Namespace:
    """A module stand-in (the VM cannot make module objects)."""

    def __init__(self, names):
        for name in names:
            setattr(self, name, names[name])


DMA_CTRL_FIELDS = {
    "enable": (0, 1), "high_pri": (1, 1), "size": (2, 2), "inc_read": (4, 1),
    "inc_write": (5, 1), "ring_size": (6, 4), "ring_sel": (10, 1), "chain_to": (11, 4),
    "treq_sel": (15, 6), "irq_quiet": (21, 1), "bswap": (22, 1), "sniff_en": (23, 1),
}  # fmt: skip


def pack_dma_ctrl(channel, fields):
    """[rp2_dma.c] ``DMA.pack_ctrl``: from EN, DATA_SIZE 2, INCR_READ, INCR_WRITE, TREQ
    0x3f, IRQ_QUIET and CHAIN_TO the channel itself, the named fields replaced (also
    ``rp2_model``'s)."""
    value = 1 | 2 << 2 | 1 << 4 | 1 << 5 | TREQ_PERMANENT << 15 | 1 << 21
    value |= (channel & 0xF) << 11
    for name in fields:
        shift, bits = DMA_CTRL_FIELDS[name]
        mask = (1 << bits) - 1
        field_value = int(fields[name])
        if field_value & ~mask:
            raise ValueError("bad field value")
        value = (value & ~(mask << shift)) | (field_value << shift)
    return value


def claim_dma_channel(channels):
    """[sdk dma_claim_unused_channel] the lowest free channel, claimed; OSError EBUSY
    when none is free (``rp2_model``'s too)."""
    for ch in channels:
        if not ch.claimed:
            ch.claimed = True
            return ch
    raise OSError(16, "EBUSY")


def _word_at(address):
    import uctypes

    return int.from_bytes(uctypes.bytearray_at(address, 4), "little")


def _address(value):
    import uctypes

    return value if isinstance(value, int) else uctypes.addressof(value)


class Pad:
    """One GPIO pad: who drives it (SIO or a PIO SM) and every level change."""

    def __init__(self, number, cycle):
        self.number = number
        self.function = "SIO"
        self.output = False
        self.value = 0
        self.pull = 0
        self.external = None  # a level a test drives the pad with
        self.history = [(cycle, 0)]

    def set_level(self, cycle, level):
        if self.history[-1][1] != level:
            self.history.append((cycle, level))

    def level(self):
        return self.history[-1][1]


class OutputSm:
    """A PIO0 output SM by contract: the edges of its FIFO words from its enable on."""

    def __init__(self, board, index):
        self.board = board
        self.index = index
        self.name = None
        self.pin = None
        self.tx = []  # words put since the last init, in order
        self.enabled = False
        self._edges = None
        self._next = None
        self.first_rise = self.period = self.high = None  # the RS train's timing

    def init(self, program, pin):
        self.enabled = False
        self.name = program.name
        self.pin = pin
        self.tx = []
        if self.board.dma.feeding(self.index) is not None:
            self.tx = [0, 0, 0, 0]  # the DMA refills the cleared FIFO at once

    def put(self, value):
        if len(self.tx) >= 4:
            raise WouldHang(
                "StateMachine(%d).put: the TX FIFO stays full: put would busy-wait forever"
                % self.index
            )
        self.tx.append(value & 0xFFFFFFFF)

    def enable(self, cycle):
        if self.name == "rs_pulse_train":
            self._edges = self._train(cycle)
        elif self.name == "pulse_sequence":
            self._edges = self._sequence(cycle)
        else:
            raise Unmodelled("an output SM running " + str(self.name))
        self.enabled = True
        self._next = self._step()

    def disable(self):
        self.enabled = False
        self._edges = self._next = None

    def _step(self):
        for edge in self._edges:
            return edge
        return None

    def run_to(self, target):
        while self.enabled and self._next is not None and self._next[0] <= target:
            cycle, level = self._next
            pad = self.board.pads[self.pin]
            if pad.function == "PIO0":
                pad.set_level(cycle, level)
            self.board.pio_level[self.pin] = level
            self._next = self._step()

    def _train(self, cycle):
        lead, high, low = self.tx[:3] if len(self.tx) >= 3 else (None, None, None)
        if lead is None:
            return
        self.first_rise = cycle + lead + SIDESET_LEAD
        self.high = high + PHASE_EXTRA
        self.period = self.high + low + PHASE_EXTRA
        rise = self.first_rise
        while True:
            yield rise, 1
            yield rise + self.high, 0
            rise += self.period

    def rs_level(self, cycle):
        """The RS train's level at ``cycle`` (SM0 kept enabled)."""
        if cycle < self.first_rise:
            return 0
        return 1 if (cycle - self.first_rise) % self.period < self.high else 0

    def rs_rise_at_or_after(self, cycle):
        if cycle <= self.first_rise:
            return self.first_rise
        periods = -(-(cycle - self.first_rise) // self.period)
        return self.first_rise + periods * self.period

    def _sequence(self, cycle):
        words = self._words()
        count_from, gap, high = next(words), next(words), next(words)
        if high is None:
            return
        origin = cycle
        if count_from:  # wait 0 pin 0, wait 1 pin 0 (from the SM's fourth cycle)
            rs = self.board.pio0[0]
            if not (rs.enabled and rs.first_rise is not None):
                raise Unmodelled("a sequencer waiting for an RS pin that SM0 does not drive")
            low_from = cycle + 3
            if rs.rs_level(low_from - SYNC_CYCLES):
                fall = rs.rs_rise_at_or_after(low_from - SYNC_CYCLES - rs.high + 1) + rs.high
                low_from = fall + SYNC_CYCLES
            origin = rs.rs_rise_at_or_after(low_from + 1 - SYNC_CYCLES)
        rise = origin + gap + FIRST_EXTRA
        while True:
            fall = rise + high + PHASE_EXTRA
            yield rise, 1
            yield fall, 0
            gap, high = next(words), next(words)
            if high is None:
                return  # the FIFO ran dry: pull block waits, the pin stays low
            rise = fall + gap + GAP_EXTRA

    def _words(self):
        """The prologue put by the CPU, then the DMA ring, pass after pass; None once
        nothing feeds the FIFO any more."""
        for word in self.tx:
            yield word
        data = self.board.dma.feeding(self.index)
        if data is None:
            while True:
                yield None
        address = data.read_addr
        while True:
            for i in range(data.reload):
                yield _word_at(address + 4 * i)
            reload = self.board.dma.channels[data.field(11, 4)]
            trigger = DMA_BASE + 0x40 * data.index + 0x3C
            if reload is data or not reload.ctrl & 1 or reload.write_addr != trigger:
                while True:
                    yield None
            address = _word_at(reload.read_addr)  # the reload channel's one transfer


class DmaChannel:
    """[rp2_dma.c] registers and the busy bit; transfers are the SMs' contract."""

    def __init__(self, index):
        self.index = index
        self.claimed = False
        self.read_addr = self.write_addr = self.reload = self.count = self.ctrl = 0
        self.busy = False

    def field(self, shift, bits):
        return (self.ctrl >> shift) & ((1 << bits) - 1)


class Dma:
    def __init__(self):
        self.channels = [DmaChannel(i) for i in range(DMA_CHANNELS)]

    def feeding(self, sm_index):
        """The running data channel that writes PIO0 TX FIFO ``sm_index``, or None."""
        for ch in self.channels:
            if ch.busy and ch.ctrl & 1 and ch.write_addr == PIO0_TXF + 4 * sm_index:
                if ch.field(15, 6) != sm_index:
                    raise Unmodelled("a TX FIFO fed at another DREQ")
                return ch
        return None


class Board:
    """One modelled Pico; the safe-mode jumper is in until :meth:`remove_jumper`."""

    def __init__(self, boot_us=1_000_000):
        self.cycle = boot_us * CYCLES_PER_US
        self.pads = [Pad(n, self.cycle) for n in range(30)]
        self.pads[SAFE_MODE_PIN].external = 0
        self.pio0 = [OutputSm(self, i) for i in range(4)]
        self.pio_level = {}
        self.pio1_enabled = 0
        self.dma = Dma()
        self.watchdog_deadline = None
        self.watchdog_timeout = 0
        self.feeds = 0
        self.rx = bytearray()
        self.to_host = bytearray()
        self.ctrl_writes = 0
        self.seed = 1
        self.count_fault = False  # the next DMA.count read raises OSError
        self.programs = {}  # name -> the words asm_pio assembled

    def now_us(self):
        return self.cycle // CYCLES_PER_US

    def cpu(self, cycles=CALL_CYCLES):
        self.cycle += cycles
        if self.watchdog_deadline is not None and self.cycle > self.watchdog_deadline:
            raise WatchdogReset("the watchdog was not fed")

    def sync(self):
        for sm in self.pio0:
            sm.run_to(self.cycle)

    def touch(self):
        self.cpu()
        self.sync()

    def pad_init(self, number, mode, pull, value):
        self.touch()
        pad = self.pads[number]
        if mode == 1:  # OUT
            if value is not None:
                pad.value = 1 if value else 0
            pad.function, pad.output = "SIO", True
        elif mode == 0:  # IN
            pad.function, pad.output = "SIO", False
        elif mode is not None:
            raise Unmodelled("Pin mode %r" % mode)
        pad.pull = pull or 0
        self.update_pad(pad)

    def update_pad(self, pad):
        if pad.function == "SIO" and pad.output:
            level = pad.value
        elif pad.function == "PIO0":
            level = self.pio_level.get(pad.number, 0)
        elif pad.external is not None:
            level = pad.external
        else:
            level = 1 if pad.pull == 1 else 0
        pad.set_level(self.cycle, level)

    def remove_jumper(self):
        self.pads[SAFE_MODE_PIN].external = None

    # the bus, as machine.mem32 sees it
    def read(self, address):
        self.cpu()
        if address == TIMER_RAWL:
            return self.now_us() & 0xFFFFFFFF
        if address == TIMER_RAWH:
            return self.now_us() >> 32
        if 0x20000000 <= address < 0x40000000 or address < 0x10000000:
            return _word_at(address)  # SRAM: the VM's memory
        raise Unmodelled("read of address 0x%08x" % address)

    def write(self, address, value):
        self.touch()
        value &= 0xFFFFFFFF
        if address == PIO_CTRL[0]:
            self.ctrl_writes += 1
            if (value >> 4) & 0xF:
                raise Unmodelled("PIO CTRL SM_RESTART")
            for sm in self.pio0:
                on = bool(value >> sm.index & 1)
                if on and not sm.enabled:
                    sm.enable(self.cycle)
                elif not on and sm.enabled:
                    sm.disable()
            return
        if address == PIO_CTRL[1]:
            self.pio1_enabled = value & 0xF
            return
        raise Unmodelled("write of address 0x%08x" % address)

    def level(self, number):
        self.sync()
        return self.pads[number].level()

    def rising_edges(self, number):
        self.sync()
        history = self.pads[number].history
        return [c for i, (c, level) in enumerate(history) if level and i]


# -- the modules ----------------------------------------------------------------------


def _machine(board):
    class Pin:
        """[machine_pin.c] a GPIO by number (its state is the pad's); ``init`` sets the
        value before the mode; ``Pin(n)`` alone changes nothing."""

        IN = 0
        OUT = 1
        PULL_UP = 1
        PULL_DOWN = 2

        def __init__(self, number, mode=None, pull=None, value=None):
            self.number = number
            if mode is not None or pull is not None or value is not None:
                self.init(mode, pull, value=value)

        def init(self, mode=None, pull=None, value=None):
            board.pad_init(self.number, mode, pull, value)

        def value(self):
            board.touch()
            return board.pads[self.number].level()

    class Mem32:
        def __getitem__(self, address):
            value = board.read(address)
            return value - (1 << 32) if value & 0x80000000 else value

        def __setitem__(self, address, value):
            board.write(address, value)

    class WDT:
        def __init__(self, id=0, timeout=5000):
            board.touch()
            board.watchdog_timeout = timeout * 1000 * CYCLES_PER_US
            self.feed()

        def feed(self):
            board.feeds += 1
            board.watchdog_deadline = board.cycle + board.watchdog_timeout

    def freq(hz=None):
        board.touch()
        if hz not in (None, 125_000_000):
            raise Unmodelled("a system clock other than 125 MHz")
        return 125_000_000 if hz is None else None

    return Namespace({"Pin": Pin, "mem32": Mem32(), "WDT": WDT, "freq": freq})


class Program:
    """What ``asm_pio`` returns: the name, words and settings of one program."""

    def __init__(self, name, words, wrap_target, wrap_top, sideset_count, sideset_opt, settings):
        self.name = name
        self.words = words
        self.wrap_target = wrap_target
        self.wrap_top = wrap_top
        self.sideset_count = sideset_count  # including the opt bit
        self.sideset_opt = sideset_opt
        self.settings = settings  # the asm_pio keyword arguments


class Emitter:
    """``rp2.asm_pio`` of both models: runs the decorated function twice (labels, then
    words) with the instruction names as its globals, as [rp2.py] does; encodings
    [DS 3.4]. Only the instructions and options the firmware's programs use."""

    CONSTANTS = {
        "gpio": 0, "pins": 0, "x": 1, "y": 2, "null": 3, "pindirs": 4, "pc": 5,
        "status": 5, "isr": 6, "osr": 7, "exec": 8, "not_x": 1, "x_dec": 2, "not_y": 3,
        "y_dec": 4, "x_not_y": 5, "pin": 6, "not_osre": 7, "noblock": 0x01, "block": 0x21,
        "iffull": 0x40, "ifempty": 0x40, "clear": 0x40,
    }  # fmt: skip

    def __init__(self, settings):
        self.settings = settings
        sideset = settings.get("sideset_init")
        self.sideset_count = (
            0 if sideset is None else (1 if isinstance(sideset, int) else len(sideset))
        )
        self.labels = {}

    def assemble(self, function):
        names = dict(self.CONSTANTS)
        names["invert"] = lambda value: value | 0x08
        names["reverse"] = lambda value: value | 0x10
        for name in ("wrap_target", "wrap", "label", "word", "jmp", "wait", "push", "pull", "mov"):
            names[name] = getattr(self, "_" + name)
        namespace = function.__globals__
        saved = dict(namespace)
        namespace.clear()
        namespace.update(names)
        try:
            self._pass(function, 0)
            self.opt = self.sideset_count and self.num_sideset != len(self.words)
            self._pass(function, 1)
        finally:
            namespace.clear()
            namespace.update(saved)
        count = self.sideset_count + (1 if self.opt else 0)
        top = self.wrap_top if self.wrap_top is not None else len(self.words) - 1
        return Program(
            function.__name__,
            self.words,
            self.wrap_bottom,
            top,
            count,
            bool(self.opt),
            self.settings,
        )

    def _pass(self, function, number):
        self.pass_number = number
        self.words = []
        self.num_sideset = 0
        self.wrap_bottom = 0
        self.wrap_top = None
        function()

    # directives
    def _wrap_target(self):
        self.wrap_bottom = len(self.words)

    def _wrap(self):
        self.wrap_top = len(self.words) - 1

    def _label(self, name):
        if self.pass_number == 0:
            self.labels[name] = len(self.words)

    # instructions
    def _word(self, value, label=None):
        if label is not None:
            value |= self.labels.get(label, 0)
        self.words.append(value)
        return self

    def side(self, value):
        self.num_sideset += 1
        if self.pass_number:
            count = self.sideset_count + (1 if self.opt else 0)
            bits = value << (13 - count)
            if self.opt:
                bits |= 1 << 12
            self.words[-1] |= bits
        return self

    def __getitem__(self, delay):
        self.words[-1] |= delay << 8
        return self

    def _jmp(self, condition, label=None):
        if label is None:
            condition, label = 0, condition
        return self._word(condition << 5, label)

    def _wait(self, polarity, source, index):
        source = 1 if source == 6 else (0 if source == 0 else 2)
        return self._word(0x2000 | polarity << 7 | source << 5 | index)

    def _push(self, flags=0, more=0):
        flags |= more
        return self._word(0x8000 | ((flags | 0x20) if not flags & 1 else flags) & 0x60)

    def _pull(self, flags=0, more=0):
        flags |= more
        return self._word(0x8080 | ((flags | 0x20) if not flags & 1 else flags) & 0x60)

    def _mov(self, destination, source):
        return self._word(0xA000 | (4 if destination == 8 else destination) << 5 | source)


def _rp2(board):
    PIO = Namespace({"OUT_LOW": 2, "OUT_HIGH": 3, "JOIN_RX": 2, "JOIN_TX": 1})  # noqa: N806

    def asm_pio(**settings):
        def assemble(function):
            program = Emitter(settings).assemble(function)
            board.programs[program.name] = program.words
            return program

        return assemble

    class StateMachine:
        """[rp2_pio.c] init runs pio_sm_init (disabled, FIFOs cleared); a side-set pin
        goes to the PIO at the program's ``sideset_init`` level."""

        def __init__(self, sm_id, program=None, freq=-1, in_base=None, jmp_pin=None,
                     sideset_base=None):  # fmt: skip
            board.touch()
            self._id = sm_id
            if program is None:
                return
            if freq not in (-1, 125_000_000):
                raise Unmodelled("a PIO clock divider other than 1")
            if sm_id >= 4:
                return  # PIO1: the strobe timestampers (no edges in this model)
            sm = board.pio0[sm_id]
            if in_base is not None and in_base.number != 2:
                raise Unmodelled("a sequencer reading another pin than RS")
            pin = sm.pin if sideset_base is None else sideset_base.number
            sm.init(program, pin)
            if sideset_base is not None:
                board.pio_level[pin] = program.settings.get("sideset_init", 2) & 1
                pad = board.pads[pin]
                pad.function = "PIO0"
                board.update_pad(pad)

        def put(self, value, shift=0):
            board.touch()
            board.pio0[self._id].put(value << shift)

    class DMA:
        """[rp2_dma.c] the lowest free channel; ``close`` only unclaims it; ``active(0)``
        aborts; ``config`` writes the registers (``trigger``: and starts it)."""

        def __init__(self):
            board.touch()
            self._ch = claim_dma_channel(board.dma.channels)
            self.channel = self._ch.index

        def pack_ctrl(self, **fields):
            return pack_dma_ctrl(self.channel, fields)

        def config(self, read=None, write=None, count=None, ctrl=None, trigger=False):
            board.touch()
            ch = self._ch
            if read is not None:
                ch.read_addr = _address(read)
            if write is not None:
                ch.write_addr = _address(write)
            if count is not None:
                ch.reload = count
            if ctrl is not None:
                ch.ctrl = ctrl
            if trigger:
                self._start()

        def _start(self):
            ch = self._ch
            if ch.busy:
                raise Unmodelled("a trigger of a busy DMA channel")
            if ch.ctrl & 1:
                ch.busy = True
                ch.count = ch.reload

        def active(self, value=None):
            board.touch()
            if value is not None:
                if value:
                    self._start()
                else:
                    self._ch.busy = False
                    self._ch.count = 0
            return self._ch.busy

        @property
        def count(self):
            board.touch()
            if board.count_fault:
                board.count_fault = False
                raise OSError(5)  # a test's injected fault: EIO
            return self._ch.count

        @property
        def ctrl(self):
            board.touch()
            return self._ch.ctrl | (self._ch.busy << 24)

        @ctrl.setter
        def ctrl(self, value):
            board.touch()
            self._ch.ctrl = value & ~(1 << 24)

        def close(self):
            if self._ch is not None:
                self._ch.claimed = False
                self._ch = None

    return Namespace({"PIO": PIO, "asm_pio": asm_pio, "StateMachine": StateMachine, "DMA": DMA})


def time_functions(board):
    """The ``time`` functions the firmware uses, on ``board``'s clock (``rp2_model``'s
    too): [extmod/modtime.c, ports/rp2/mphalport.h] ``ticks_us`` is TIMERAWL masked to 30
    bits, ``ticks_diff`` the signed difference of two wrapping tick values."""

    def ticks_us():
        board.cpu()
        return board.now_us() & (TICKS_US_PERIOD - 1)

    def ticks_diff(a, b):
        half = TICKS_US_PERIOD // 2
        return ((a - b + half) & (TICKS_US_PERIOD - 1)) - half

    def sleep_us(us):
        board.cpu(max(us, 0) * CYCLES_PER_US)

    return {"ticks_us": ticks_us, "ticks_diff": ticks_diff, "sleep_us": sleep_us}


class _Stream:
    def __init__(self, board, out):
        self.board = board
        self.out = out
        self.buffer = self

    def read(self, n):
        self.board.cpu()
        data = bytes(self.board.rx[:n])
        self.board.rx = self.board.rx[n:]
        return data

    def write(self, data):
        self.board.cpu()
        self.board.to_host.extend(data)
        return len(data)


def _sys(board):
    return Namespace(
        {"platform": "rp2", "stdin": _Stream(board, False), "stdout": _Stream(board, True)}
    )


def poll_type(cpu, readable, writable):
    """[extmod/modselect.c] ``select.poll`` over the USB streams (``rp2_model``'s too):
    stdin is readable while ``readable()``, stdout writable while ``writable()``; each
    poll costs ``cpu()``. Only ``poll(0)`` is modelled."""

    class Poll:
        def __init__(self):
            self._registered = []

        def register(self, stream, mask=POLLIN | POLLOUT):
            self._registered.append((stream, mask))

        def poll(self, timeout_ms=-1):
            if timeout_ms != 0:
                raise Unmodelled("poll with a timeout")
            cpu()
            ready = []
            for stream, mask in self._registered:
                flags = 0
                if mask & POLLIN and not stream.out and readable():
                    flags |= POLLIN
                if mask & POLLOUT and stream.out and writable():
                    flags |= POLLOUT
                if flags:
                    ready.append((stream, flags))
            return ready

    return Poll


def _select(board):
    poll = poll_type(board.cpu, lambda: bool(board.rx), lambda: True)
    return Namespace({"poll": poll, "POLLIN": POLLIN, "POLLOUT": POLLOUT})


def _os(board):
    uname = Namespace({"sysname": "rp2", "machine": "Raspberry Pi Pico with RP2040"})

    def urandom(n):
        board.seed = (board.seed * 1103515245 + 12345) & 0x7FFFFFFF
        return (board.seed | 1).to_bytes(4, "little")[:n]

    return Namespace({"uname": lambda: uname, "urandom": urandom})


def _gc(board):
    return Namespace({"collect": board.cpu})


def firmware(board):
    """``(hal_rp2, main)`` imported against ``board`` (``machine`` and ``rp2`` in
    ``sys.modules``; ``time``, ``sys``, ``os``, ``select``, ``gc`` bound in the
    firmware's modules), with the safe-mode jumper in while ``main`` is imported."""
    sys.modules["machine"] = _machine(board)
    sys.modules["rp2"] = _rp2(board)
    import hal_rp2

    bound = {
        "time": Namespace(time_functions(board)),
        "sys": _sys(board),
        "os": _os(board),
        "select": _select(board),
        "gc": _gc(board),
    }
    for name in bound:
        setattr(hal_rp2, name, bound[name])
    import main

    board.remove_jumper()
    return hal_rp2, main


def lifecycle(script):
    """Run ``main.MainLoop`` through ``script["steps"]``: ``["send", hex]`` (bytes from
    the host), ``["run", us]`` (loop turns), ``["levels"]`` (the RS, GS, LED pads now),
    ``["fault"]`` (the next ``DMA.count`` read raises OSError: an exception in a turn).
    Returns what the host received, the levels, every pad's rising edges (cycles = device
    ticks), the watchdog feeds, the PIO0 CTRL writes and the words ``asm_pio`` assembled."""
    board = Board()
    _hal, main = firmware(board)
    loop = main.MainLoop()
    levels = []
    for step in script["steps"]:
        if step[0] == "send":
            board.rx.extend(binascii.unhexlify(step[1]))
        elif step[0] == "run":
            end = board.cycle + step[1] * CYCLES_PER_US
            while board.cycle < end:
                loop.turn()
        elif step[0] == "levels":
            levels.append([board.level(pin) for pin in (2, 3, 4)])
        elif step[0] == "fault":
            board.count_fault = True
        else:
            raise ValueError("unknown step " + str(step[0]))
    return {
        "to_host": binascii.hexlify(bytes(board.to_host)).decode(),
        "levels": levels,
        "rises": {str(pin): board.rising_edges(pin) for pin in (2, 3, 4)},
        "feeds": board.feeds,
        "ctrl_writes": board.ctrl_writes,
        "frames_dropped": loop.serial.frames_dropped,
        "faults": loop.device.faults,
        "programs": board.programs,
    }
