"""The simulated sync MCU: the MCU side of docs/protocol.md on a pseudo-terminal.

The host opens :attr:`SimMcu.port` with pyserial exactly like a real board's USB serial
port. Inside, one "firmware" thread runs the main loop a real MCU would run: parse
received frames, answer commands, produce the trigger edges of the armed schedule at
their device times and report them as events. A reader thread models the USB link
(latency, jitter, corrupted and dropped bytes, both directions).

The device clock runs from the host monotonic clock with an offset and a drift:
``device_us = host_us + clock_offset_us + drift_ppm * 1e-6 * (host_us - start_us)``.
That is the simulator's truth; production code only sees it through the protocol.

In-process hooks for the simulated cameras: :meth:`add_trigger_listener` is called on
every edge (the trigger *lines*), :meth:`strobe_edge` feeds the input-capture pins.
"""

from __future__ import annotations

import collections
import contextlib
import heapq
import os
import random
import select
import threading
import time
import tty
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

from firmware_protocol.errors import FrameError, MessageError
from firmware_protocol.framing import FrameDecoder, encode_frame
from firmware_protocol.messages import (
    HEADER,
    MAX_GS_OFFSETS,
    MAX_LED_PULSES,
    PROTOCOL_VERSION,
    Arm,
    ArmAck,
    Boot,
    Channel,
    ErrorEvent,
    Flags,
    Hello,
    Info,
    McuErrorCode,
    Message,
    Nack,
    NackCode,
    Packet,
    Ping,
    Pong,
    ResetCounters,
    ResetCountersAck,
    ScheduleAck,
    SetSchedule,
    Start,
    StartAck,
    Stop,
    StopAck,
    StrobeEdge,
    TriggerEdge,
    decode_payload,
    encode_body,
    encode_payload,
)
from firmware_protocol.schedule import (
    NO_INDEX,
    Capabilities,
    ScheduledEdge,
    earliest_offset_ticks,
    frame_edges,
    validate_schedule,
)

FIRMWARE_VERSION = (0, 1, 0)
START_LEAD_US = 20_000  # START with time 0 fires the first edge this far ahead
MIN_START_LEAD_US = 1_000
LATE_EDGE_LIMIT_US = 1_000_000  # edges later than this are skipped (SCHEDULE_UNDERFLOW)
TX_BACKLOG_FRAMES = 512


@dataclass
class SimMcuConfig:
    """Behaviour of the simulated MCU and its USB link. Zero rates mean "no fault"."""

    tick_hz: int = 10_000_000
    clock_offset_us: float = 1_000_000.0  # device minus host time at start (plus -start)
    drift_ppm: float = 0.0
    usb_latency_us: float = 150.0  # one way
    usb_jitter_us: float = 50.0  # uniform 0..jitter added one way
    corrupt_rate: float = 0.0  # fraction of bytes altered, each direction
    drop_rate: float = 0.0  # fraction of bytes lost, each direction
    reset_after_s: float | None = None
    stall_after_s: float | None = None
    stall_s: float = 0.0
    protocol_version: int = PROTOCOL_VERSION
    min_pulse_ticks: int = 10  # 1 us at 10 MHz
    strobe_inputs: int = 2
    has_led: bool = True
    seed: int | None = None


@dataclass(frozen=True)
class EdgeOnLine:
    """A rising edge on a trigger line, as the simulated cameras see it."""

    channel: Channel
    slot: int
    frame_index: int
    edge_counter: int
    device_time_ticks: int
    device_time_us: float
    pulse_us: float
    boot_id: int


@dataclass
class SimMcuTruth:
    """What the simulator knows and the host must infer; for tests and benchmarks."""

    applied: collections.Counter = field(default_factory=collections.Counter)  # seq -> times
    duplicates: int = 0
    events_emitted: list[tuple[int, Message]] = field(default_factory=list)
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
        self._wake = threading.Condition()
        self._rx_line: collections.deque[tuple[int, bytes]] = collections.deque()
        self._tx_line: collections.deque[tuple[int, bytes]] = collections.deque()
        self._strobes: collections.deque[tuple[int, int, int]] = collections.deque()
        self._running = False
        self._reset_requested = False
        self._stall_until_ns = 0
        self._reset_after_s = self.config.reset_after_s  # one-shot faults
        self._stall_after_s = self.config.stall_after_s
        self._threads: list[threading.Thread] = []
        self._start_ns = time.monotonic_ns()
        self._boot(initial=True)

    # -- lifecycle -----------------------------------------------------------------

    def start(self) -> SimMcu:
        """Create the pty and start the firmware and USB threads."""
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self._running = True
        self._start_ns = time.monotonic_ns()
        self._clock_origin(self._start_ns, self.config.clock_offset_us)
        for target, name in ((self._usb_rx_loop, "sim-mcu-usb"), (self._firmware_loop, "sim-mcu")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def stop(self) -> None:
        """Stop the threads and close the pty."""
        self._running = False
        with self._wake:
            self._wake.notify_all()
        for thread in self._threads:
            thread.join(timeout=2.0)
        os.close(self._master)
        os.close(self._slave)

    def __enter__(self) -> SimMcu:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- hooks for tests and the simulated cameras -----------------------------------

    def add_trigger_listener(self, listener: Callable[[EdgeOnLine], None]) -> None:
        """Call ``listener`` (from the firmware thread) on every trigger edge."""
        self._listeners.append(listener)

    def strobe_edge(self, input_index: int, rising: bool, device_time_ticks: int) -> None:
        """Report an edge on a strobe input at ``device_time_ticks`` (input capture)."""
        with self._wake:
            self._strobes.append((input_index, int(rising), device_time_ticks))
            self._wake.notify()

    def reset(self) -> None:
        """Reset the MCU as a watchdog or power glitch would: new boot id, state lost."""
        with self._wake:
            self._reset_requested = True
            self._wake.notify()

    def stall(self, duration_s: float) -> None:
        """Hang the firmware for ``duration_s`` (no replies, no events, input lost)."""
        self._stall_until_ns = time.monotonic_ns() + int(duration_s * 1e9)

    @property
    def boot_id(self) -> int:
        """Current boot id (truth)."""
        return self._boot_id

    def device_ticks_at(self, host_ns: int) -> int:
        """True device time in ticks at host monotonic time ``host_ns``."""
        return int(self.device_us_at(host_ns) * self.config.tick_hz // 1_000_000)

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

    # -- device state --------------------------------------------------------------

    def _clock_origin(self, host_ns: int, offset_us: float) -> None:
        self._origin_host_us = host_ns / 1000.0
        self._origin_offset_us = offset_us

    def _boot(self, initial: bool = False) -> None:
        self._boot_id = self._rng.getrandbits(32) or 1
        self._event_seq = 0
        self._schedule: SetSchedule | None = None
        self._armed = False
        self._started = False
        self._start_ticks = 0
        self._next_frame = 0
        self._frame_base = 0
        self._edges: list[ScheduledEdge] = []
        self._edge_counters = {Channel.RS: 0, Channel.GS: 0, Channel.LED: 0}
        self._strobe_counters = collections.Counter()
        self._last_seq: int | None = None
        self._last_reply: tuple[Message, int] | None = None
        self._last_nonce: int | None = None
        self._overrun_pending = 0
        if not initial:
            now = time.monotonic_ns()
            # The timer restarts at zero on reset.
            self._clock_origin(now, -now / 1000.0)
            self.truth.resets += 1
            self._rx_line.clear()
            self._tx_line.clear()
            self._emit(Boot(self._boot_id, self.device_ticks_at(now)))

    @property
    def capabilities(self) -> Capabilities:
        """The capability set this MCU reports in INFO."""
        c = self.config
        return Capabilities(
            tick_hz=c.tick_hz,
            min_pulse_ticks=c.min_pulse_ticks,
            max_gs_offsets=MAX_GS_OFFSETS,
            max_led_pulses=MAX_LED_PULSES,
            has_led=c.has_led,
            strobe_inputs=c.strobe_inputs,
            trigger_channels=3 if c.has_led else 2,
        )

    # -- the USB link ----------------------------------------------------------------

    def _usb_delay_ns(self) -> int:
        c = self.config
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

    def _usb_rx_loop(self) -> None:
        while self._running:
            try:
                ready, _, _ = select.select([self._master], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(self._master, 4096)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                return
            now = time.monotonic_ns()
            if now < self._stall_until_ns:
                continue  # a hung MCU loses what arrives
            data = self._damage(data)
            with self._wake:
                due = max(now + self._usb_delay_ns(), self._rx_line[-1][0] if self._rx_line else 0)
                self._rx_line.append((due, data))
                self._wake.notify()

    def _transmit(self, frame: bytes) -> bool:
        """Queue a frame for the host; False if the USB backlog is full."""
        if len(self._tx_line) >= TX_BACKLOG_FRAMES:
            return False
        now = time.monotonic_ns()
        due = max(now + self._usb_delay_ns(), self._tx_line[-1][0] if self._tx_line else 0)
        self._tx_line.append((due, frame))
        return True

    def _flush_tx(self, now: int) -> None:
        while self._tx_line and self._tx_line[0][0] <= now:
            _, frame = self._tx_line.popleft()
            # Nobody reading the port: the bytes are lost, as on real USB.
            with contextlib.suppress(BlockingIOError, OSError):
                os.write(self._master, self._damage(frame))

    # -- the firmware main loop -----------------------------------------------------------

    def _firmware_loop(self) -> None:
        decoder = FrameDecoder()
        while self._running:
            now = time.monotonic_ns()
            if now < self._stall_until_ns:
                time.sleep((self._stall_until_ns - now) / 1e9)
                continue
            self._scheduled_faults(now)
            with self._wake:
                if self._reset_requested:
                    self._reset_requested = False
                    decoder = FrameDecoder()
                    self._boot()
                chunks = []
                while self._rx_line and self._rx_line[0][0] <= now:
                    chunks.append(self._rx_line.popleft()[1])
                strobes = list(self._strobes)
                self._strobes.clear()
            for chunk in chunks:
                for item in decoder.feed(chunk):
                    self._on_frame(item)
            for strobe in strobes:
                self._on_strobe(*strobe)
            self._produce_edges(now)
            self._flush_tx(time.monotonic_ns())
            with self._wake:
                next_due = self._next_due_ns()
                timeout = 0.005 if next_due is None else max(0.0, (next_due - now) / 1e9)
                if timeout > 0 and not self._reset_requested and not self._strobes:
                    self._wake.wait(min(timeout, 0.005))

    def _next_due_ns(self) -> int | None:
        candidates = []
        if self._rx_line:
            candidates.append(self._rx_line[0][0])
        if self._tx_line:
            candidates.append(self._tx_line[0][0])
        if self._edges:
            candidates.append(
                self.host_ns_at(self._edges[0].device_time_ticks * 1e6 / self.config.tick_hz)
            )
        return min(candidates) if candidates else None

    def _scheduled_faults(self, now: int) -> None:
        elapsed_s = (now - self._start_ns) / 1e9
        if self._reset_after_s is not None and elapsed_s >= self._reset_after_s:
            self._reset_after_s = None
            self.reset()
        if self._stall_after_s is not None and elapsed_s >= self._stall_after_s:
            self._stall_after_s = None
            self.stall(self.config.stall_s)

    def _emit(self, message: Message) -> None:
        """Send an event; report events lost to a full backlog first, once there is room."""
        if self._overrun_pending and len(self._tx_line) < TX_BACKLOG_FRAMES // 2:
            lost, self._overrun_pending = self._overrun_pending, 0
            self._send_event(ErrorEvent(McuErrorCode.EVENT_OVERRUN, 0, lost, self._now_ticks()))
        self._send_event(message)

    def _send_event(self, message: Message) -> None:
        seq = self._event_seq
        self._event_seq += 1
        if self._transmit(encode_frame(encode_payload(message, seq))):
            self.truth.events_emitted.append((seq, message))
        else:
            self._overrun_pending += 1
            self.truth.events_overrun += 1

    def _reply(self, seq: int, message: Message, flags: Flags = Flags.NONE) -> None:
        self._transmit(encode_frame(encode_payload(message, seq, flags)))

    def _now_ticks(self) -> int:
        return self.device_ticks_at(time.monotonic_ns())

    def _on_frame(self, item: bytes | FrameError) -> None:
        if isinstance(item, FrameError):
            self._reply(0, self._nack(0, NackCode.BAD_FRAME))
            return
        try:
            packet = decode_payload(item)
        except MessageError as error:
            seq, type_code = (HEADER.unpack_from(item)[2], item[0]) if len(item) >= 6 else (0, 0)
            code = NackCode.UNKNOWN_TYPE if "unknown" in str(error) else NackCode.BAD_LENGTH
            self._reply(seq, self._nack(type_code, code, value=len(item)))
            return
        self._on_command(packet)

    def _nack(
        self,
        command_type: int,
        code: NackCode,
        index: int = NO_INDEX,
        value: int = 0,
        limit: int = 0,
    ) -> Nack:
        return Nack(self._boot_id, command_type, int(code), index, 0, value, limit)

    def _on_command(self, packet: Packet) -> None:
        message = packet.message
        # A HELLO from a new host session (new nonce) is never a duplicate, whatever its seq.
        new_session = isinstance(message, Hello) and message.host_nonce != self._last_nonce
        if packet.seq == self._last_seq and self._last_reply is not None and not new_session:
            self.truth.duplicates += 1
            reply, seq = self._last_reply
            self._reply(seq, reply, Flags.DUPLICATE)
            return
        if isinstance(message, Hello):
            self._last_nonce = message.host_nonce
        reply = self._apply(message)
        self.truth.applied[packet.seq] += 1
        self._last_seq, self._last_reply = packet.seq, (reply, packet.seq)
        self._reply(packet.seq, reply)

    def _apply(self, m: Message) -> Message:
        boot = self._boot_id
        ticks = self._now_ticks()
        if isinstance(m, Hello):
            fw = FIRMWARE_VERSION
            caps = self.capabilities
            return Info(
                boot,
                self.config.protocol_version,
                *fw,
                caps.trigger_channels,
                caps.strobe_inputs,
                int(caps.has_led),
                caps.max_gs_offsets,
                caps.max_led_pulses,
                0,
                caps.tick_hz,
                caps.min_pulse_ticks,
                m.host_nonce,
                self._event_seq,
                ticks,
            )
        if isinstance(m, Ping):
            return Pong(boot, m.host_time_ns, ticks)
        if isinstance(m, SetSchedule):
            if self._started:
                return self._nack(m.TYPE, NackCode.BAD_STATE)
            violation = validate_schedule(m, self.capabilities)
            if violation is not None:
                return self._nack(
                    m.TYPE, violation.code, violation.field_index, violation.value, violation.limit
                )
            self._schedule, self._armed = m, False
            return ScheduleAck(boot, zlib.crc32(encode_body(m)))
        if isinstance(m, Arm):
            if self._schedule is None:
                return self._nack(m.TYPE, NackCode.NO_SCHEDULE)
            if self._started:
                return self._nack(m.TYPE, NackCode.BAD_STATE)
            self._armed = True
            return ArmAck(boot)
        if isinstance(m, Start):
            return self._start(m, ticks)
        if isinstance(m, Stop):
            self._started = self._armed = False
            self._edges.clear()
            c = self._edge_counters
            return StopAck(boot, c[Channel.RS], c[Channel.GS], c[Channel.LED], ticks)
        if isinstance(m, ResetCounters):
            if self._started:
                return self._nack(m.TYPE, NackCode.BAD_STATE)
            self._edge_counters = dict.fromkeys(self._edge_counters, 0)
            self._strobe_counters.clear()
            self._next_frame = 0
            return ResetCountersAck(boot)
        return self._nack(m.TYPE, NackCode.UNKNOWN_TYPE)

    def _start(self, m: Start, now_ticks: int) -> Message:
        if not self._armed or self._started or self._schedule is None:
            return self._nack(m.TYPE, NackCode.BAD_STATE)
        per_us = self.config.tick_hz // 1_000_000
        lead = -earliest_offset_ticks(self._schedule)
        if m.start_time_ticks == 0:
            start = now_ticks + START_LEAD_US * per_us + lead
        else:
            start = m.start_time_ticks
            earliest_ok = now_ticks + MIN_START_LEAD_US * per_us + lead
            if start < earliest_ok:
                return self._nack(
                    m.TYPE, NackCode.START_TIME_IN_PAST, value=start, limit=earliest_ok
                )
        self._started, self._start_ticks, self._next_frame = True, start, 0
        self._frame_base = self._edge_counters[Channel.RS]
        self._queue_frame()
        return StartAck(self._boot_id, start)

    def _queue_frame(self) -> None:
        assert self._schedule is not None
        for edge in frame_edges(self._schedule, self._start_ticks, self._next_frame):
            heapq.heappush(self._edges, edge)
        self._next_frame += 1

    def _produce_edges(self, now_ns: int) -> None:
        if not self._started:
            return
        now_ticks = self.device_ticks_at(now_ns)
        late_ticks = LATE_EDGE_LIMIT_US * self.config.tick_hz // 1_000_000
        skipped = 0
        while self._edges and self._edges[0].device_time_ticks <= now_ticks:
            edge = heapq.heappop(self._edges)
            if edge.channel == Channel.RS:
                self._queue_frame()  # the next frame's edges all lie after this RS edge
            if now_ticks - edge.device_time_ticks > late_ticks:
                skipped += 1
                continue
            self._fire(edge)
        if skipped:
            self._emit(ErrorEvent(McuErrorCode.SCHEDULE_UNDERFLOW, 0, skipped, now_ticks))

    def _fire(self, edge: ScheduledEdge) -> None:
        counter = self._edge_counters[edge.channel]
        self._edge_counters[edge.channel] = counter + 1
        frame_index = self._frame_base + edge.frame_index
        self._emit(
            TriggerEdge(edge.channel, edge.slot, 0, frame_index, counter, edge.device_time_ticks)
        )
        tick_us = 1e6 / self.config.tick_hz
        line = EdgeOnLine(
            edge.channel,
            edge.slot,
            frame_index,
            counter,
            edge.device_time_ticks,
            edge.device_time_ticks * tick_us,
            edge.pulse_ticks * tick_us,
            self._boot_id,
        )
        for listener in self._listeners:
            listener(line)

    def _on_strobe(self, input_index: int, rising: int, device_time_ticks: int) -> None:
        if input_index >= self.config.strobe_inputs:
            return
        counter = self._strobe_counters[input_index]
        self._strobe_counters[input_index] += 1
        self._emit(StrobeEdge(input_index, rising, 0, counter, device_time_ticks))
