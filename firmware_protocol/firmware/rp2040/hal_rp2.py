"""Hardware layer of the RP2040 firmware: PIO state machines, DMA, timer, USB serial.

Pinout (GPIO): RS trigger GP2, GS trigger GP3, LED driver GP4, strobe inputs GP6 and GP7
(docs/firmware.md has the wiring). PIO0 runs the outputs (SM0 RS, SM1 GS, SM2 LED),
PIO1 the strobe timestampers (SM0, SM1). The programs come from ``pio_programs`` (one
pioasm text each), their FIFO words from ``pio_plan``.

Only this module and ``main`` touch ``machine``/``rp2``; verified on the host only by
mpy-cross (docs/firmware.md says what is verified how).
"""

import os
import sys
import time

import machine
import micropython
import pio_plan
import pio_programs
import rp2
import strobe_ring
from schedule_rules import earliest_offset_ticks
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
INPUT_SYNC_CYCLES = 2  # the GPIO input synchroniser delays every PIO input by 2 cycles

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
_START_SETUP_US = 500  # the SMs start this long before the first edge of a schedule
_START_SPIN_US = 2_000  # busy-wait the last part of the wait for the start cycle


def build_program(name):
    """The ``rp2.asm_pio`` program for pioasm program ``name`` of ``pio_programs``."""
    namespace = {"rp2": rp2}
    exec(pio_programs.asm_pio_source(name), namespace)
    return namespace[name]


def safe_mode_requested():
    """True if the safe-mode jumper ties SAFE_MODE_PIN to ground."""
    return machine.Pin(SAFE_MODE_PIN, machine.Pin.IN, machine.Pin.PULL_UP).value() == 0


def timer_us():
    """The 64-bit microsecond hardware timer."""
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


class _DmaRing:
    """Feeds ``words`` to a PIO0 TX FIFO forever: a data channel chained to a reload one."""

    def __init__(self, sm_index, words):
        self.words = words
        self._address = bytearray(4)
        self.data = rp2.DMA()
        self.reload = rp2.DMA()
        data_ctrl = self.data.pack_ctrl(
            size=2,
            inc_write=False,
            treq_sel=_DREQ_PIO0_TX0 + sm_index,
            chain_to=self.reload.channel,
        )
        self.data.config(
            read=words, write=_PIO0_TXF + 4 * sm_index, count=len(words), ctrl=data_ctrl
        )
        self._address[:] = _address_bytes(words)
        reload_ctrl = self.reload.pack_ctrl(size=2, inc_read=False, inc_write=False)
        trigger = _DMA_BASE + _DMA_CHANNEL_SIZE * self.data.channel + _DMA_AL3_READ_ADDR_TRIG
        self.reload.config(read=self._address, write=trigger, count=1, ctrl=reload_ctrl)

    def start(self):
        """Start feeding (the FIFO fills at once; the SM drains it)."""
        self.data.active(1)

    def close(self):
        """Stop both channels and free them."""
        self.reload.close()
        self.data.close()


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


class Rp2Hal:
    """The ``hal`` of ``device.Device`` plus the strobe inputs, on a Raspberry Pi Pico."""

    def __init__(self):
        micropython.kbd_intr(-1)  # 0x03 in binary frames must not raise KeyboardInterrupt
        machine.freq(SYS_CLOCK_HZ)
        self._programs = {name: build_program(name) for name in pio_programs.PROGRAMS}
        self._outputs = []
        self._rings = []
        self._start_at_us = None
        self._output_pins = [
            machine.Pin(p, machine.Pin.OUT, value=0) for p in (RS_PIN, GS_PIN, LED_PIN)
        ]
        self._strobe_sms = []
        self._strobe_captures = []
        for i, pin_number in enumerate(STROBE_PINS):
            pin = machine.Pin(pin_number, machine.Pin.IN)
            sm = rp2.StateMachine(
                4 + i, self._programs["strobe_timestamps"], freq=SYS_CLOCK_HZ, jmp_pin=pin
            )
            self._strobe_sms.append(sm)
            self._strobe_captures.append(_StrobeCapture(i))
        before = timer_us()
        machine.mem32[_PIO1_CTRL] = 0x303  # restart the clock dividers of SM0+SM1, enable both
        after = timer_us()
        self._strobe_start_us = (before + after) // 2

    def start(self, schedule, start_ticks):
        """Load ``schedule`` into PIO0 with the first RS edge at ``start_ticks``."""
        self.stop()
        earliest = earliest_offset_ticks(schedule)
        start_us = (start_ticks + earliest) // TICKS_PER_US - _START_SETUP_US
        first_rise_cycle = ticks_to_cycles(start_ticks - start_us * TICKS_PER_US)
        plans = [
            ("rs_pulse_train", RS_PIN, (pio_plan.rs_words(schedule, first_rise_cycle), None)),
            ("pulse_sequence", GS_PIN, pio_plan.gs_words(schedule, first_rise_cycle)),
            ("pulse_sequence", LED_PIN, pio_plan.led_words(schedule, first_rise_cycle)),
        ]
        mask = 0
        for sm_index, (name, pin_number, words) in enumerate(plans):
            if words is None:
                continue
            prologue, ring = words
            pin = machine.Pin(pin_number)
            sm = rp2.StateMachine(
                sm_index, self._programs[name], freq=SYS_CLOCK_HZ, sideset_base=pin
            )
            for word in prologue:
                sm.put(word)
            if ring:
                dma = _DmaRing(sm_index, _words_array(ring))
                dma.start()
                self._rings.append(dma)
            self._outputs.append(sm)
            mask |= 1 << sm_index
        self._start_mask = mask
        self._start_at_us = start_us

    def service(self):
        """Start the loaded state machines in one CTRL write when their start time comes."""
        if self._start_at_us is None:
            return
        if timer_us() < self._start_at_us - _START_SPIN_US:
            return
        while timer_us() < self._start_at_us:
            pass
        machine.mem32[_PIO0_CTRL] = (self._start_mask << 8) | self._start_mask
        self._start_at_us = None

    def stop(self):
        """Stop the outputs and drive them low."""
        machine.mem32[_PIO0_CTRL] = 0
        for dma in self._rings:
            dma.close()
        self._rings = []
        self._outputs = []
        self._start_at_us = None
        for pin in self._output_pins:
            pin.init(machine.Pin.OUT, value=0)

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


def _words_array(words):
    import array

    return array.array("I", [w & 0xFFFFFFFF for w in words])


class UsbSerial:
    """Binary access to the USB CDC serial port (stdin/stdout)."""

    def __init__(self):
        import select

        self._poll = select.poll()
        self._poll.register(sys.stdin, select.POLLIN)

    def read(self):
        """Bytes available now (possibly empty), without blocking."""
        data = bytearray()
        while self._poll.poll(0) and len(data) < 64:
            data += sys.stdin.buffer.read(1)
        return bytes(data)

    def write(self, frame):
        """Send one encoded frame."""
        sys.stdout.buffer.write(frame)


def sleep_briefly():
    """Yield the CPU for a moment in the main loop."""
    time.sleep_us(50)
