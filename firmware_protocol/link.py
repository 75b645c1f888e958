"""Host side of the MCU link: handshake, stop-and-wait commands with retransmit, events.

One command is in flight at a time. Each carries a fresh sequence number; the host
resends it (same seq, RETRANSMIT flag) when no reply arrives within the attempt timeout,
or at once when the MCU reports a garbled frame; the MCU answers a repeated seq from its
reply cache without applying the command again. Replies carry the MCU's boot id, so a
reply from a reset MCU is never taken for a reply from the one we configured.

Events are numbered by the MCU (header seq); gaps are counted as lost events, a restart
of the numbering or a BOOT event with a new boot id is reported as an MCU reset.

A device that answers, but not as the protocol says, is named as such
(:class:`DeviceProtocolError`): a NACK to HELLO or PING (never refused), an INFO with
impossible capabilities, a PONG that does not echo its PING or whose device time cannot
follow the previous stamp, replies that are no valid message. Such replies never make the
host resend at once, and garbled frames do so only a few times per command, so a
misbehaving device cannot start a resend storm.
"""

from __future__ import annotations

import os
import queue
import select
import threading
import time
from dataclasses import dataclass, field

import serial

from .errors import (
    DeviceProtocolError,
    FrameError,
    IncompatibleProtocolError,
    LinkError,
    LinkTimeoutError,
    McuResetError,
    MessageError,
    NackError,
)
from .framing import FrameDecoder, encode_frame
from .messages import (
    EVENT_TYPES,
    MAX_GS_OFFSETS,
    MAX_LED_PULSES,
    PROTOCOL_VERSION,
    REPLY_TYPE,
    Boot,
    Flags,
    Hello,
    Info,
    Message,
    MessageType,
    Nack,
    NackCode,
    Packet,
    Ping,
    decode_payload,
    encode_payload,
)
from .schedule import NO_INDEX, Capabilities, ScheduleViolation

DEFAULT_BAUDRATE = 1_000_000
EVENT_QUEUE_SIZE = 65536
REPL_MARKS = (b">>> ", b"MicroPython v", b"raw REPL", b'Type "help()"')
READ_CHUNK_BYTES = 4096
WRITE_TIMEOUT_S = 1.0
UNFRAMED_TAIL_BYTES = 512  # received bytes kept, before the first valid frame, to name them
QUICK_RESENDS = 4  # resends at once (garbled frame, BAD_FRAME NACK) per command; then on timeout
CLOCK_RATE_TOLERANCE = 0.01  # a device clock this far off its tick_hz is not a crystal's drift
CLOCK_SLACK_TICKS = 2  # device-time quantisation allowed on top


@dataclass(frozen=True)
class DeviceInfo:
    """What the handshake learned about the MCU."""

    port: str
    boot_id: int
    protocol_version: int
    firmware_version: str
    capabilities: Capabilities

    def as_dict(self) -> dict:
        """JSON-ready form (used by ``rig mcu info --json``)."""
        caps = self.capabilities
        return {
            "port": self.port,
            "protocol_version": self.protocol_version,
            "firmware_version": self.firmware_version,
            "boot_id": f"{self.boot_id:08x}",
            "capabilities": {
                "tick_hz": caps.tick_hz,
                "min_pulse_ticks": caps.min_pulse_ticks,
                "trigger_channels": caps.trigger_channels,
                "strobe_inputs": caps.strobe_inputs,
                "has_led": caps.has_led,
                "max_gs_offsets": caps.max_gs_offsets,
                "max_led_pulses": caps.max_led_pulses,
            },
        }


@dataclass(frozen=True)
class Reply:
    """A command's reply with when it arrived and how many sends it took."""

    message: Message
    flags: Flags
    attempts: int
    received_ns: int
    sent_ns: int  # the first send (a retransmission's reply may be the first one's)


@dataclass(frozen=True)
class PingSample:
    """One clock-sync exchange: host send and receive times, device time in between."""

    host_send_ns: int
    host_recv_ns: int
    device_ticks: int

    @property
    def rtt_us(self) -> float:
        """Round-trip time in microseconds."""
        return (self.host_recv_ns - self.host_send_ns) / 1000.0


@dataclass(frozen=True)
class EventRecord:
    """An event from the MCU: its seq, the message, host receive time, events lost before it."""

    seq: int
    message: Message
    host_time_ns: int
    lost_before: int


@dataclass(frozen=True)
class ResetNotice:
    """Put in the event queue when the link detects an MCU reset."""

    old_boot_id: int
    new_boot_id: int | None
    host_time_ns: int
    reason: str


@dataclass
class LinkStats:
    """Counters of everything the link saw, for status displays and tests."""

    commands: int = 0
    retransmits: int = 0
    duplicate_replies: int = 0
    stale_replies: int = 0
    frames_bad: int = 0
    messages_bad: int = 0
    bad_frame_nacks: int = 0
    events_received: int = 0
    events_lost: int = 0
    events_dropped_host: int = 0
    resets_detected: int = 0
    bytes_received: int = 0


@dataclass
class _Pending:
    seq: int
    command: MessageType
    done: threading.Event = field(default_factory=threading.Event)
    resend_now: bool = False  # the reader saw a garbled frame: send again at once
    quick_resends: int = 0  # resends at once so far (at most QUICK_RESENDS)
    unusable: int = 0  # replies that were no valid answer: undecodable, or of the wrong type
    last_unusable: str = ""
    reply: Packet | None = None
    sent_ns: int = 0
    received_ns: int = 0


class McuLink:
    """A reliable link to a sync MCU over a serial device or pty (pyserial opens it).

    Reading and writing go straight to the port's file descriptor: a reader thread
    dispatches events, and a thread waiting for a reply reads the port itself.
    """

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = DEFAULT_BAUDRATE,
        attempt_timeout_s: float = 0.03,
        command_timeout_s: float = 2.0,
    ) -> None:
        self.port = port
        self.attempt_timeout_s = attempt_timeout_s
        self.command_timeout_s = command_timeout_s
        self.stats = LinkStats()
        self.events: queue.Queue[EventRecord | ResetNotice] = queue.Queue(EVENT_QUEUE_SIZE)
        self.info: DeviceInfo | None = None
        self._next_seq = int.from_bytes(os.urandom(2), "little") + 1
        self._command_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._pending: _Pending | None = None
        self._expected_event_seq: int | None = None
        self._reset: McuResetError | None = None
        self._reader_error: Exception | None = None
        self._closing = threading.Event()
        self._frames_ok = 0
        self._unframed_tail = bytearray()
        self._last_stamp: PingSample | None = None  # the newest device time taken, bracketed
        try:
            self._serial = serial.serial_for_url(port, baudrate=baudrate)
        except (serial.SerialException, ValueError, OSError) as error:
            raise LinkError(
                f"cannot open serial port {port!r}: {error}. Check the path "
                "(ls /dev/ttyACM* /dev/ttyUSB*), that the MCU is plugged in, and that you "
                "may access it (group 'dialout')."
            ) from error
        self._serial.reset_input_buffer()
        self._fd = self._serial.fileno()
        os.set_blocking(self._fd, False)
        self._decoder = FrameDecoder()
        self._io_lock = threading.Lock()  # held by whichever thread reads the port
        self._reader = threading.Thread(target=self._read_loop, name="mcu-link-rx", daemon=True)
        self._reader.start()

    # -- public API ------------------------------------------------------------------

    def handshake(self) -> DeviceInfo:
        """Send HELLO, check the protocol version and adopt the MCU's boot id.

        Called on open and again after an McuResetError to resynchronise.
        """
        nonce = int.from_bytes(os.urandom(4), "little")
        try:
            reply = self._transact(
                Hello(PROTOCOL_VERSION, nonce), check_boot=False, what="handshake"
            )
        except NackError as error:
            raise self._not_speaking("handshake", f"it refused HELLO ({error})") from None
        info = reply.message
        if not isinstance(info, Info) or info.host_nonce != nonce:
            raise LinkError(f"{self.port}: handshake answered by a stale or foreign INFO")
        if info.protocol_version != PROTOCOL_VERSION:
            raise IncompatibleProtocolError(
                f"{self.port}: the MCU speaks protocol version {info.protocol_version}, "
                f"this host speaks version {PROTOCOL_VERSION}. Flash firmware built for "
                f"protocol {PROTOCOL_VERSION}, or install the host version that matches "
                "the firmware."
            )
        if problem := _impossible_info(info):
            raise self._not_speaking("handshake", f"its INFO reports {problem}")
        caps = Capabilities(
            tick_hz=info.tick_hz,
            min_pulse_ticks=info.min_pulse_ticks,
            max_gs_offsets=info.max_gs_offsets,
            max_led_pulses=info.max_led_pulses,
            has_led=bool(info.has_led),
            strobe_inputs=info.strobe_inputs,
            trigger_channels=info.trigger_channels,
        )
        with self._state_lock:
            self.info = DeviceInfo(
                port=self.port,
                boot_id=info.boot_id,
                protocol_version=info.protocol_version,
                firmware_version=f"{info.fw_major}.{info.fw_minor}.{info.fw_patch}",
                capabilities=caps,
            )
            self._expected_event_seq = info.next_event_seq
            self._reset = None
            self._last_stamp = PingSample(reply.sent_ns, reply.received_ns, info.device_time_ticks)
        return self.info

    def request(self, command: Message, *, timeout_s: float | None = None) -> Reply:
        """Send ``command`` and return its reply; raise NackError if the MCU refused it.

        Raises McuResetError if the MCU reset since the handshake (call handshake()
        again), LinkTimeoutError if no reply came within the command timeout.
        """
        if self.info is None:
            raise LinkError("handshake() must succeed before commands are sent")
        with self._state_lock:
            if self._reset is not None:
                raise self._reset
        return self._transact(command, check_boot=True, timeout_s=timeout_s)

    def ping(self) -> PingSample:
        """Send one PING; return the exchange's host times and the device stamp.

        DeviceProtocolError for a NACK, a PONG that does not echo the PING, or a device
        time that cannot follow the previous stamp (the sample is not taken).
        """
        command = Ping(time.monotonic_ns())
        try:
            reply = self.request(command)
        except NackError as error:
            raise self._not_speaking("PING", f"it refused PING ({error})") from None
        pong = reply.message
        if pong.host_time_ns != command.host_time_ns:
            raise self._not_speaking(
                "PING", f"its PONG does not echo the PING's time ({pong.host_time_ns})"
            )
        # The echoed send time is that of the PING the MCU stamped, even for a duplicate.
        sample = PingSample(pong.host_time_ns, reply.received_ns, pong.device_time_ticks)
        with self._state_lock:
            if problem := self._impossible_stamp(sample):
                raise self._not_speaking("PING", problem)
            self._last_stamp = sample
        return sample

    def _impossible_stamp(self, sample: PingSample) -> str:
        """Why ``sample``'s device time cannot follow the last stamp ("" if it can).

        Each stamp was taken between its exchange's send and receive, so the device time
        between two stamps is the host time between them within those brackets, at the
        device's rate within CLOCK_RATE_TOLERANCE.
        """
        last, info = self._last_stamp, self.info
        if last is None or info is None:
            return ""
        ticks_per_ns = info.capabilities.tick_hz / 1e9
        shortest = (sample.host_send_ns - last.host_recv_ns) * ticks_per_ns
        longest = (sample.host_recv_ns - last.host_send_ns) * ticks_per_ns
        low = shortest - CLOCK_RATE_TOLERANCE * abs(shortest) - CLOCK_SLACK_TICKS
        high = longest + CLOCK_RATE_TOLERANCE * abs(longest) + CLOCK_SLACK_TICKS
        elapsed = sample.device_ticks - last.device_ticks
        if low <= elapsed <= high:
            return ""
        hz = info.capabilities.tick_hz
        return (
            f"PONG device time {sample.device_ticks} ticks is {elapsed / hz:+.6f} s from the "
            f"previous stamp, but {low / hz:.6f} to {high / hz:.6f} s passed on the host"
        )

    def get_event(self, timeout_s: float) -> EventRecord | ResetNotice | None:
        """Return the next event or reset notice, or None after ``timeout_s``."""
        try:
            return self.events.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def close(self) -> None:
        """Stop the reader thread and close the port. Safe to call twice."""
        self._closing.set()
        self._reader.join(timeout=1.0)
        self._serial.close()

    def __enter__(self) -> McuLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- sending -----------------------------------------------------------------------

    def _transact(
        self,
        command: Message,
        *,
        check_boot: bool,
        timeout_s: float | None = None,
        what: str = "",
    ) -> Reply:
        with self._command_lock:
            seq = self._next_seq
            self._next_seq = (self._next_seq + 1) & 0xFFFFFFFF or 1
            pending = _Pending(seq=seq, command=command.TYPE)
            with self._state_lock:
                self._pending = pending
            self.stats.commands += 1
            deadline = time.monotonic() + (timeout_s or self.command_timeout_s)
            attempts = 0
            try:
                while True:
                    flags = Flags.RETRANSMIT if attempts else Flags.NONE
                    pending.resend_now = False
                    if not attempts:
                        pending.sent_ns = time.monotonic_ns()
                    self._write(encode_frame(encode_payload(command, seq, flags)))
                    attempts += 1
                    if attempts > 1:
                        self.stats.retransmits += 1
                    wait_until = min(deadline, time.monotonic() + self.attempt_timeout_s)
                    self._await_reply(pending, wait_until)
                    if pending.done.is_set():
                        break
                    if self._at_repl():
                        raise self._repl_error(what or command.TYPE.name)
                    if self._reader_error is not None:
                        raise LinkError(f"{self.port}: link lost: {self._reader_error}")
                    if time.monotonic() >= deadline:
                        raise self._timeout_error(command, pending, attempts, what)
            finally:
                with self._state_lock:
                    self._pending = None
        return self._finish(command, pending, attempts, check_boot)

    def _await_reply(self, pending: _Pending, wait_until: float) -> None:
        """Wait for the reply, a resend request or ``wait_until``.

        The waiting thread reads the port itself (taking turns with the reader thread,
        which may dispatch the reply first), so a reply normally reaches its caller
        without a thread hand-off.
        """
        while not pending.done.is_set() and not pending.resend_now:
            remaining = wait_until - time.monotonic()
            if remaining <= 0 or self._reader_error is not None:
                return
            if not self._io_lock.acquire(timeout=min(remaining, 0.005)):
                continue  # the reader thread is reading (and dispatching) a long burst
            try:
                if pending.done.is_set() or pending.resend_now:
                    return
                ready, _, _ = select.select([self._fd], [], [], min(remaining, 0.005))
                if ready:
                    self._receive_available()
            finally:
                self._io_lock.release()

    def _finish(self, command: Message, pending: _Pending, attempts: int, check_boot: bool):
        packet = pending.reply
        assert packet is not None
        if Flags.DUPLICATE in packet.flags:
            self.stats.duplicate_replies += 1
        boot_id = packet.message.boot_id
        if check_boot and self.info is not None and boot_id != self.info.boot_id:
            error = self._note_reset(boot_id, "a reply carried a new boot id")
            raise error
        if isinstance(packet.message, Nack):
            raise _nack_error(command, packet.message)
        return Reply(packet.message, packet.flags, attempts, pending.received_ns, pending.sent_ns)

    def _at_repl(self) -> bool:
        """True if what came back, and no valid frame, looks like the MicroPython REPL."""
        tail = bytes(self._unframed_tail)
        return not self._frames_ok and any(mark in tail for mark in REPL_MARKS)

    def _repl_error(self, label: str) -> LinkError:
        return LinkError(
            f"{self.port}: {label}: the board is at the MicroPython REPL, not running the "
            "firmware. Install it (rig firmware install --port PORT); if it is installed, "
            "remove the safe-mode jumper (GP22 to GND) and reset the board."
        )

    def _not_speaking(self, label: str, problem: str) -> DeviceProtocolError:
        return DeviceProtocolError(
            f"{self.port}: {label}: {problem}. The device is not speaking the sync-MCU "
            f"protocol {PROTOCOL_VERSION} correctly: check that it runs the rig firmware "
            "(rig mcu info; rig firmware install --port PORT) and is not a faulty device."
        )

    def _timeout_error(
        self, command: Message, pending: _Pending, attempts: int, what: str
    ) -> LinkError:
        got = self.stats.bytes_received
        ok = self._frames_ok
        label = what or command.TYPE.name
        if self._at_repl():
            return self._repl_error(label)
        if got and not ok:
            return LinkError(
                f"{self.port}: {label}: received {got} bytes but no valid frame. This port "
                "is not speaking the sync-MCU protocol: wrong device, wrong firmware, or "
                "a console is attached to it."
            )
        if pending.unusable:
            return self._not_speaking(
                label,
                f"no valid reply in {attempts} attempts, but {pending.unusable} replies that "
                f"were none (last: {pending.last_unusable})",
            )
        return LinkTimeoutError(
            f"{self.port}: {label} not acknowledged after {attempts} attempts in "
            f"{self.command_timeout_s:.1f} s. Check that the MCU is powered, runs the rig "
            "firmware, and that nothing else holds the port."
        )

    def _write(self, frame: bytes) -> None:
        view = memoryview(frame)
        try:
            while view:
                try:
                    view = view[os.write(self._fd, view) :]
                except BlockingIOError:
                    if not select.select([], [self._fd], [], WRITE_TIMEOUT_S)[1]:
                        raise OSError("write timed out") from None
        except OSError as error:
            raise LinkError(f"{self.port}: write failed: {error}") from error

    # -- receiving ---------------------------------------------------------------------

    def _read_loop(self) -> None:
        while not self._closing.is_set() and self._reader_error is None:
            try:
                ready, _, _ = select.select([self._fd], [], [], 0.05)
            except (OSError, ValueError) as error:
                if not self._closing.is_set():
                    self._reader_error = error
                return
            if ready:
                with self._io_lock:
                    self._receive_available()

    def _receive_available(self) -> None:
        """Read what the port holds and dispatch every complete frame (io lock held)."""
        try:
            if not select.select([self._fd], [], [], 0)[0]:
                return  # the other thread read it first
            data = os.read(self._fd, READ_CHUNK_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as error:
            if not self._closing.is_set():
                self._reader_error = error
            return
        if not data:
            if not self._closing.is_set():
                self._reader_error = OSError(
                    "the device reports data but returned none (unplugged?)"
                )
            return
        now = time.monotonic_ns()
        self.stats.bytes_received += len(data)
        if not self._frames_ok:
            self._unframed_tail += data
            del self._unframed_tail[:-UNFRAMED_TAIL_BYTES]
        decoder = self._decoder
        for item in decoder.feed(data):
            if isinstance(item, FrameError):
                self.stats.frames_bad += 1
                self._request_resend()
                continue
            self._frames_ok = decoder.stats.frames_ok
            try:
                packet = decode_payload(item)
            except MessageError as error:  # a valid frame: resending would get it again
                self.stats.messages_bad += 1
                self._note_unusable(str(error))
                continue
            self._dispatch(packet, now)

    def _request_resend(self) -> None:
        pending = self._pending
        if pending is not None and pending.quick_resends < QUICK_RESENDS:
            pending.quick_resends += 1
            pending.resend_now = True

    def _note_unusable(self, what: str) -> None:
        """A reply that was no valid answer: named if the command times out."""
        pending = self._pending
        if pending is not None:
            pending.unusable += 1
            pending.last_unusable = what

    def _dispatch(self, packet: Packet, now_ns: int) -> None:
        mtype = packet.message.TYPE
        if mtype in EVENT_TYPES:
            self._on_event(packet, now_ns)
            return
        if mtype == MessageType.NACK and packet.message.code == NackCode.BAD_FRAME:
            self.stats.bad_frame_nacks += 1
            self._request_resend()
            return
        with self._state_lock:
            pending = self._pending
            matches = (
                pending is not None
                and packet.seq == pending.seq
                and mtype in (REPLY_TYPE[pending.command], MessageType.NACK)
                and not pending.done.is_set()
            )
            if matches:
                pending.reply = packet
                pending.received_ns = now_ns
                pending.done.set()
                return
        self.stats.stale_replies += 1
        if pending is not None and packet.seq == pending.seq:
            self._note_unusable(f"{mtype.name} with the seq of {pending.command.name}")

    def _on_event(self, packet: Packet, now_ns: int) -> None:
        with self._state_lock:
            if self.info is None or self._expected_event_seq is None:
                return  # before the handshake there is no baseline to count against
            message = packet.message
            if isinstance(message, Boot):
                if message.boot_id != self.info.boot_id:
                    self._note_reset_locked(message.boot_id, "the MCU announced a new boot")
                return
            expected = self._expected_event_seq
            if packet.seq < expected:
                self._note_reset_locked(
                    None, f"event numbering restarted (seq {packet.seq}, expected {expected})"
                )
                return
            if self._reset is not None:
                return  # events of a reset MCU are not this session's
            lost = packet.seq - expected
            self._expected_event_seq = packet.seq + 1
        self.stats.events_lost += lost
        self.stats.events_received += 1
        self._enqueue(EventRecord(packet.seq, message, now_ns, lost))

    def _note_reset(self, new_boot_id: int | None, reason: str) -> McuResetError:
        with self._state_lock:
            return self._note_reset_locked(new_boot_id, reason)

    def _note_reset_locked(self, new_boot_id: int | None, reason: str) -> McuResetError:
        if self._reset is None:
            old = self.info.boot_id if self.info else 0
            new = f"{new_boot_id:08x}" if new_boot_id is not None else "unknown"
            self._reset = McuResetError(
                f"{self.port}: MCU reset detected ({reason}; boot id {old:08x} -> {new}). "
                "Its schedule and counters are gone: handshake again and re-apply them.",
                old,
                new_boot_id,
            )
            self.stats.resets_detected += 1
            self._enqueue(ResetNotice(old, new_boot_id, time.monotonic_ns(), reason))
        return self._reset

    def _enqueue(self, item: EventRecord | ResetNotice) -> None:
        try:
            self.events.put_nowait(item)
        except queue.Full:
            self.stats.events_dropped_host += 1


def _impossible_info(info: Info) -> str:
    """What in ``info`` no device can have ("" if nothing)."""
    if info.tick_hz == 0:
        return "tick_hz 0"
    if info.min_pulse_ticks == 0:
        return "min_pulse_ticks 0"
    if info.max_gs_offsets > MAX_GS_OFFSETS or info.max_led_pulses > MAX_LED_PULSES:
        return (
            f"max_gs_offsets {info.max_gs_offsets} and max_led_pulses {info.max_led_pulses} "
            f"(a schedule carries at most {MAX_GS_OFFSETS} and {MAX_LED_PULSES})"
        )
    return ""


def _nack_error(command: Message, nack: Nack) -> NackError:
    try:
        code = NackCode(nack.code)
        text = ScheduleViolation(code, nack.field_index, nack.value, nack.limit).describe()
        text = f"{code.name}: {text}"
    except (ValueError, KeyError):
        where = f" at index {nack.field_index}" if nack.field_index != NO_INDEX else ""
        text = f"code {nack.code}{where} (value {nack.value}, limit {nack.limit})"
    return NackError(
        f"MCU refused {command.TYPE.name}: {text}",
        nack.code,
        nack.field_index,
        nack.value,
        nack.limit,
    )


def open_link(port: str, **kwargs: float) -> McuLink:
    """Open ``port`` and complete the handshake; close the port again if it fails."""
    link = McuLink(port, **kwargs)
    try:
        link.handshake()
    except BaseException:
        link.close()
        raise
    return link
