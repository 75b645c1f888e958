"""The simulated sync MCU: the firmware's own core behind a pseudo-terminal.

The host opens :attr:`SimMcu.port` with pyserial exactly like a real board's USB serial
port. Behind it runs the RP2040 firmware's protocol core (``device.py``, through
``firmware/host_tools/sim_core.py``; engine ``cpython`` in-process or ``micropython``
in the MicroPython VM, see :mod:`rig.backends.sim.mcu_core`) on simulated hardware:

- a timer with offset and drift:
  ``device_us = host_us + clock_offset_us + drift_ppm * 1e-6 * (host_us - start_us)``,
  restarting at zero on a reset;
- the PIO trigger outputs (:mod:`rig.backends.sim.mcu_pio`): every edge at its exact
  device time, handed to the trigger listeners (the simulated cameras) when it is due;
- strobe input capture (:meth:`SimMcu.strobe_edge`);
- the USB link: latency and jitter, corrupted and dropped bytes, both directions.

One thread runs the board: it waits (``select``) for bytes from the host, a wake-up
(strobe edge, reset, stall, stop) or the next due time (a delayed chunk, a trigger
edge, a scheduled fault), then runs one turn of the firmware core. With zero USB
latency a received frame is answered in the same turn, with no thread hand-off.
Faults: :meth:`reset` (new boot id, state lost), :meth:`stall` (the firmware hangs: no
replies, no events, USB input lost; the PIO keeps running and the strobe DMA keeps
filling its rings, so strobe edges beyond a ring's 256 words per input are lost and
reported as event loss), ``reset_after_s`` and
``stall_after_s``, a different ``protocol_version`` in INFO, ``late_start`` (the run of
that START starts ``late_start_us`` late: the firmware stops it and sends
SCHEDULE_UNDERFLOW).

The simulator's truth (:class:`SimMcuTruth`) is measured at the core; production code
only sees any of it through the protocol.
"""

from __future__ import annotations

import collections
import contextlib
import os
import random
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field

from firmware_protocol.framing import decode_frame_body
from firmware_protocol.messages import PROTOCOL_VERSION, Channel, Message, decode_payload
from rig.backends.sim.mcu_core import ENGINES, StepOutcome, make_core
from rig.backends.sim.mcu_pio import EdgeOnLine, TriggerOutputs

TRUTH_HISTORY = 2_000  # events the truth keeps (the newest), about 15 s at three anchors
TX_BACKLOG_FRAMES = 512  # frames the USB side holds before the firmware's writes are lost
IDLE_WAIT_S = 0.1


@dataclass
class SimMcuConfig:
    """Behaviour of the simulated MCU and its USB link. Zero rates mean "no fault"."""

    tick_hz: int = 10_000_000  # the firmware's ticks.py at this rate (docs/simulator.md)
    clock_offset_us: float = 1_000_000.0  # device minus host time at start (plus -start)
    drift_ppm: float = 0.0
    usb_latency_us: float = 150.0  # one way
    usb_jitter_us: float = 50.0  # uniform 0..jitter added one way
    corrupt_rate: float = 0.0  # fraction of bytes altered, each direction
    drop_rate: float = 0.0  # fraction of bytes lost, each direction
    reset_after_s: float | None = None
    stall_after_s: float | None = None
    stall_s: float = 0.0
    late_start: int = 0  # this START (1: the first of the boot) starts late (a GC pause) ...
    late_start_us: float = 500.0  # ... by this much
    protocol_version: int = PROTOCOL_VERSION
    engine: str = "cpython"  # or "micropython": the core in the MicroPython VM
    strobe_loopback: dict[str, int] = field(default_factory=dict)  # "rs"/"gs"/"led" -> input
    reenumerate_on_reset: bool = False  # a reset makes the USB port vanish, a new one appear
    reenumerate_gap_s: float = 0.5  # how long no port is there (the rig reopens the pty)
    seed: int | None = None

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, not {self.engine!r}")
        if self.tick_hz <= 0 or self.tick_hz % 1_000_000:
            raise ValueError(f"tick_hz must be a whole number of MHz, not {self.tick_hz}")
        for name in self.strobe_loopback:
            if name.upper() not in Channel.__members__:
                raise ValueError(f"strobe_loopback: unknown trigger line {name!r}")


@dataclass
class SimMcuTruth:
    """What the simulator knows and the host must infer; for tests and benchmarks."""

    applied: collections.Counter = field(default_factory=collections.Counter)  # seq -> times
    duplicates: int = 0
    # The newest TRUTH_HISTORY events (a daemon on the simulated rig runs for days).
    events_emitted: collections.deque[tuple[int, Message]] = field(
        default_factory=lambda: collections.deque(maxlen=TRUTH_HISTORY)
    )
    events_sent: int = 0  # every event queued for sending since start
    events_overrun: int = 0
    resets: int = 0
    bytes_corrupted: int = 0
    bytes_dropped: int = 0


class SimMcu:
    """A simulated sync MCU on a pty; use as a context manager or call start()/stop()."""

    def __init__(self, config: SimMcuConfig | None = None) -> None:
        self.config = config or SimMcuConfig()
        self.truth = SimMcuTruth()
        self._rng = random.Random(self.config.seed)
        self._listeners: list[Callable[[EdgeOnLine], None]] = []
        self._lock = threading.Lock()
        self._rx_line: collections.deque[tuple[int, bytes]] = collections.deque()
        self._tx_line: collections.deque[tuple[int, bytes]] = collections.deque()
        self._strobes: list[tuple[int, int, int]] = []
        self._loopback = {
            Channel[name.upper()]: index for name, index in self.config.strobe_loopback.items()
        }
        self._running = False
        self._started = False
        self._reset_requested = False
        self._stall_until_ns = 0
        self._reset_after_s = self.config.reset_after_s  # one-shot faults
        self._stall_after_s = self.config.stall_after_s
        self._thread: threading.Thread | None = None
        self._start_ns = time.monotonic_ns()
        self._clock_origin(self._start_ns, self.config.clock_offset_us)
        self._boot_id = self._new_boot_id()

    # -- lifecycle -----------------------------------------------------------------

    def start(self) -> SimMcu:
        """Load the firmware core, create the pty and start the board's thread."""
        c = self.config
        self._core = make_core(c.engine, c.tick_hz, c.protocol_version)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self.port = os.ttyname(self._slave)
        self._running = True
        if not self._started:  # a start after re-enumerating keeps the clock the reset restarted
            self._started = True
            self._start_ns = time.monotonic_ns()
            self._clock_origin(self._start_ns, c.clock_offset_us)
        self._boot_core(time.monotonic_ns())
        self._thread = threading.Thread(target=self._run, name="sim-mcu", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread, the core and close the pty."""
        self._running = False
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._core.close()
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            os.close(fd)

    def __enter__(self) -> SimMcu:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- hooks for tests and the simulated cameras -----------------------------------

    def add_trigger_listener(self, listener: Callable[[EdgeOnLine], None]) -> None:
        """Call ``listener`` (from the board's thread) on every trigger edge."""
        self._listeners.append(listener)

    def strobe_edge(self, input_index: int, rising: bool, device_time_ticks: int) -> None:
        """Report an edge on a strobe input at ``device_time_ticks`` (input capture)."""
        with self._lock:
            self._strobes.append((input_index, int(rising), device_time_ticks))
        self._wake()

    def reset(self) -> None:
        """Reset the MCU as a watchdog or power glitch would: new boot id, state lost."""
        with self._lock:
            self._reset_requested = True
        self._wake()

    def stall(self, duration_s: float) -> None:
        """Hang the firmware for ``duration_s`` (no replies, no events, USB input lost)."""
        self._stall_until_ns = time.monotonic_ns() + int(duration_s * 1e9)
        self._wake()

    @property
    def boot_id(self) -> int:
        """Current boot id (truth)."""
        return self._boot_id

    def device_ticks_at(self, host_ns: int) -> int:
        """True device time in ticks at host monotonic time ``host_ns``."""
        return int(self.device_us_at(host_ns) * self.config.tick_hz // 1_000_000)

    def lines_driven_until_us(self) -> float:
        """Device time up to which every trigger edge has been handed to the listeners."""
        return self._lines_driven_until_ticks * 1e6 / self.config.tick_hz

    def device_us_at(self, host_ns: int) -> float:
        """True device time in microseconds at host monotonic time ``host_ns``."""
        host_us = host_ns / 1000.0
        drift = self.config.drift_ppm * 1e-6 * (host_us - self._origin_host_us)
        return host_us + self._origin_offset_us + drift

    def true_offset_us(self, host_ns: int) -> float:
        """True device-minus-host offset in microseconds at ``host_ns``."""
        return self.device_us_at(host_ns) - host_ns / 1000.0

    def host_ns_at(self, device_us: float) -> int:
        """Host monotonic time at which the device clock reads ``device_us``."""
        k = 1.0 + self.config.drift_ppm * 1e-6
        host_us = (
            device_us - self._origin_offset_us + k * self._origin_host_us - self._origin_host_us
        ) / k
        return int(host_us * 1000.0)

    # -- boots -----------------------------------------------------------------------

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"\x01")

    def _clock_origin(self, host_ns: int, offset_us: float) -> None:
        self._origin_host_us = host_ns / 1000.0
        self._origin_offset_us = offset_us

    def _new_boot_id(self) -> int:
        return self._rng.getrandbits(32) or 1

    def _boot_core(self, now_ns: int) -> None:
        """Boot the firmware core; its BOOT event goes out on the next turn."""
        self._core.boot(self._boot_id, self.device_ticks_at(now_ns))
        frame_edges = self._core.modules["schedule_rules"].frame_edges
        self._outputs = TriggerOutputs(frame_edges, self.config.tick_hz, self._boot_id)
        self._lines_driven_until_ticks = self.device_ticks_at(now_ns)  # a reset restarts it
        self._events_lost_seen = 0
        self._starts = 0  # STARTs the core applied, this boot
        self._turn_due = True

    def _reboot(self, now_ns: int) -> None:
        self._boot_id = self._new_boot_id()
        self._clock_origin(now_ns, -now_ns / 1000.0)  # the timer restarts at zero
        self._rx_line.clear()
        self._tx_line.clear()
        self.truth.resets += 1
        self._boot_core(now_ns)

    # -- the USB link ----------------------------------------------------------------

    def _usb_delay_ns(self) -> int:
        c = self.config
        if not c.usb_latency_us and not c.usb_jitter_us:
            return 0
        return int((c.usb_latency_us + self._rng.uniform(0, c.usb_jitter_us)) * 1000)

    def _damage(self, data: bytes) -> bytes:
        c = self.config
        if not c.corrupt_rate and not c.drop_rate:
            return data
        out = bytearray()
        for byte in data:
            roll = self._rng.random()
            if roll < c.drop_rate:
                self.truth.bytes_dropped += 1
                continue
            if roll < c.drop_rate + c.corrupt_rate:
                self.truth.bytes_corrupted += 1
                byte ^= self._rng.randrange(1, 256)
            out.append(byte)
        return bytes(out)

    def _receive_usb(self, now_ns: int) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        if now_ns < self._stall_until_ns:
            return  # a hung MCU loses what arrives
        data = self._damage(data)
        last_due = self._rx_line[-1][0] if self._rx_line else 0
        self._rx_line.append((max(now_ns + self._usb_delay_ns(), last_due), data))

    def _transmit(self, frame: bytes, now_ns: int) -> None:
        if len(self._tx_line) >= TX_BACKLOG_FRAMES:
            return
        last_due = self._tx_line[-1][0] if self._tx_line else 0
        self._tx_line.append((max(now_ns + self._usb_delay_ns(), last_due), frame))

    def _flush_tx(self, now_ns: int) -> None:
        while self._tx_line and self._tx_line[0][0] <= now_ns:
            _, frame = self._tx_line.popleft()
            # Nobody reading the port: the bytes are lost, as on real USB.
            with contextlib.suppress(BlockingIOError, OSError):
                os.write(self._master, self._damage(frame))

    # -- the board's thread ------------------------------------------------------------

    def _run(self) -> None:
        watched = [self._master, self._wake_r]
        while self._running:
            timeout_s = self._wait_s(time.monotonic_ns())
            try:
                ready, _, _ = select.select(watched, [], [], timeout_s)
            except (OSError, ValueError):
                return
            now = time.monotonic_ns()
            if self._wake_r in ready:
                with contextlib.suppress(BlockingIOError):
                    os.read(self._wake_r, 4096)
            if self._master in ready:
                try:
                    self._receive_usb(now)
                except OSError:
                    return
            self._turn(now)

    def _wait_s(self, now_ns: int) -> float:
        """Seconds until something is due (a delayed chunk, an edge, a fault)."""
        if self._turn_due:
            return 0.0
        due = [now_ns + int(IDLE_WAIT_S * 1e9)]
        if self._stall_until_ns > now_ns:
            due.append(self._stall_until_ns)  # the USB queues wait for the firmware
        else:
            due.extend(line[0][0] for line in (self._rx_line, self._tx_line) if line)
        if (edge_ticks := self._outputs.next_edge_ticks()) is not None:
            due.append(self.host_ns_at(edge_ticks * 1e6 / self.config.tick_hz))
        for after_s in (self._reset_after_s, self._stall_after_s):
            if after_s is not None:
                due.append(self._start_ns + int(after_s * 1e9))
        return max(0.0, (min(due) - now_ns) / 1e9)

    def _turn(self, now_ns: int) -> None:
        """One turn of the board: faults, trigger lines, then the firmware core."""
        self._scheduled_faults(now_ns)
        with self._lock:
            reset, self._reset_requested = self._reset_requested, False
            strobes, self._strobes = self._strobes, []
        if reset:
            self._reboot(now_ns)
        now_ticks = self.device_ticks_at(now_ns)
        if now_ns < self._stall_until_ns:
            # The firmware hangs; the PIO and the strobe DMA keep running: captured edges
            # wait in the DMA rings for the core (which loses the oldest beyond a ring).
            self._drive_lines(now_ticks, strobes)
            with self._lock:
                self._strobes[:0] = strobes
            return
        # The firmware handles each message when it arrives: the lines carry the edges up
        # to then first, so a STOP ends them where the firmware counts them, however late
        # a loaded host runs this turn.
        while self._rx_line and self._rx_line[0][0] <= now_ns:
            due, data = self._rx_line.popleft()
            due_ticks = self.device_ticks_at(due)
            self._drive_lines(due_ticks, strobes)
            self._turn_due = False
            late_ticks = self._late_start_ticks()
            outcome = self._core.step([(due_ticks, data)], [], due_ticks, late_ticks)
            # Its replies leave when it handled the message: a late turn of this thread
            # must not lengthen only the way back (the clock model would see a link
            # asymmetry the board does not have).
            self._apply(outcome, due)
        edges = self._drive_lines(now_ticks, strobes)
        if strobes or edges or self._turn_due:
            self._turn_due = False
            self._apply(self._core.step([], strobes, now_ticks), now_ns)
        self._flush_tx(now_ns)

    def _drive_lines(self, until_ticks: int, strobes: list[tuple[int, int, int]]) -> int:
        """Hand the trigger edges up to ``until_ticks`` to the listeners; count them.

        An edge on a line looped back to a strobe input adds its capture to ``strobes``.
        """
        edges = self._outputs.edges_until(until_ticks)
        for edge in edges:
            for listener in self._listeners:
                listener(edge)
            if edge.channel in self._loopback:
                strobes.extend(self._looped_back(edge))
        # Only now: a camera asking "did a pulse come by then?" has seen every one.
        self._lines_driven_until_ticks = max(self._lines_driven_until_ticks, until_ticks)
        return len(edges)

    def _looped_back(self, edge: EdgeOnLine) -> list[tuple[int, int, int]]:
        """A trigger line wired to a strobe input: its rising and falling edge, captured."""
        index = self._loopback[edge.channel]
        pulse_ticks = round(edge.pulse_us * self.config.tick_hz / 1e6)
        rise = edge.device_time_ticks
        return [(index, 1, rise), (index, 0, rise + pulse_ticks)]

    def _late_start_ticks(self) -> int:
        """How late a run started in this turn starts (0 unless it is ``late_start``'s)."""
        if self._starts + 1 != self.config.late_start:
            return 0
        return round(self.config.late_start_us * self.config.tick_hz / 1e6)

    def _apply(self, outcome: StepOutcome, now_ns: int) -> None:
        for call in outcome.outputs:
            if call[0] == "start":
                self._outputs.start(call[1], call[2], call[3])
                self._starts += 1
            else:
                self._outputs.stop(keep_rs_train=call[1], stop_ticks=call[2])
        truth = self.truth
        truth.applied.update(outcome.applied)
        truth.duplicates += outcome.duplicates
        for seq, frame in outcome.events:
            message = decode_payload(decode_frame_body(frame[:-1])).message
            truth.events_emitted.append((seq, message))
            truth.events_sent += 1
        self._turn_due = self._turn_due or outcome.strobes_waiting > 0
        truth.events_overrun += outcome.events_lost - self._events_lost_seen
        self._events_lost_seen = outcome.events_lost
        for frame in outcome.frames:
            self._transmit(frame, now_ns)

    def _scheduled_faults(self, now_ns: int) -> None:
        elapsed_s = (now_ns - self._start_ns) / 1e9
        if self._reset_after_s is not None and elapsed_s >= self._reset_after_s:
            self._reset_after_s = None
            with self._lock:
                self._reset_requested = True
        if self._stall_after_s is not None and elapsed_s >= self._stall_after_s:
            self._stall_after_s = None
            self._stall_until_ns = now_ns + int(self.config.stall_s * 1e9)
