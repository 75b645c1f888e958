"""Every message of the sync-MCU protocol, as fixed-layout little-endian structs.

A payload is ``header || body``. The header is ``type:u8 flags:u8 seq:u32`` (6 bytes).
Bodies are fixed layouts; SET_SCHEDULE ends with two counted arrays whose counts are
fields of the same body, so the MCU can parse every message into a static struct.

This module is the single source of truth: docs/protocol.md's tables and
firmware_protocol/vectors.json are generated from it and checked by the tests.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass, fields
from typing import Any, ClassVar

from .errors import MessageError

PROTOCOL_VERSION = 2
HEADER = struct.Struct("<BBI")
HEADER_SIZE = HEADER.size
MAX_GS_OFFSETS = 8
MAX_LED_PULSES = 16


class MessageType(enum.IntEnum):
    """Message type codes: 0x0_ commands, 0x8_ their replies, 0x4_ events, 0xFF NACK."""

    HELLO = 0x01
    PING = 0x02
    SET_SCHEDULE = 0x03
    ARM = 0x04
    START = 0x05
    STOP = 0x06
    RESET_COUNTERS = 0x07
    INFO = 0x81
    PONG = 0x82
    SCHEDULE_ACK = 0x83
    ARM_ACK = 0x84
    START_ACK = 0x85
    STOP_ACK = 0x86
    RESET_COUNTERS_ACK = 0x87
    NACK = 0xFF
    TRIGGER_EDGE = 0x40
    STROBE_EDGE = 0x41
    ERROR_EVENT = 0x42
    BOOT = 0x43


class Flags(enum.IntFlag):
    """Header flag bits."""

    NONE = 0
    RETRANSMIT = 0x01  # host: this command was sent before with the same seq
    DUPLICATE = 0x02  # MCU: reply to a command already applied; nothing was applied again


class StopFlags(enum.IntFlag):
    """STOP ``stop_flags`` bits."""

    NONE = 0
    KEEP_RS_TRAIN = 0x01  # the RS line keeps pulsing on its grid; the next START aligns to it


class Channel(enum.IntEnum):
    """Trigger output channels of the sync MCU."""

    RS = 0
    GS = 1
    LED = 2


class GsMode(enum.IntEnum):
    """How the GS offsets of a schedule are used."""

    PER_FRAME = 0  # every offset fires on every RS frame, in order
    ROUND_ROBIN = 1  # offset i fires on RS frames f with f % n == i


class NackCode(enum.IntEnum):
    """Why the MCU refused a command (NACK ``code``)."""

    BAD_FRAME = 1  # a frame failed COBS/CRC; sent with seq 0 so the host retransmits now
    UNKNOWN_TYPE = 2
    BAD_LENGTH = 3
    BAD_STATE = 4  # e.g. SET_SCHEDULE while running, START while not armed
    UNSUPPORTED_VERSION = 5
    PERIOD_TOO_SHORT = 10
    RS_PULSE_INVALID = 11
    GS_PULSE_INVALID = 12
    TOO_MANY_GS_OFFSETS = 13
    GS_OFFSET_OUT_OF_RANGE = 14
    GS_OFFSETS_TOO_CLOSE = 15
    BAD_GS_MODE = 16
    TOO_MANY_LED_PULSES = 17
    LED_OFFSET_OUT_OF_RANGE = 18
    LED_PULSE_INVALID = 19
    LED_UNSUPPORTED = 20
    NO_SCHEDULE = 21
    START_TIME_IN_PAST = 22
    TRAIN_MISMATCH = 23  # START while a kept RS train runs at another period or pulse


class McuErrorCode(enum.IntEnum):
    """Codes of unsolicited ERROR_EVENT messages."""

    EVENT_OVERRUN = 1  # the event queue overflowed; ``detail`` events were lost
    SCHEDULE_UNDERFLOW = 2  # the outputs started ``detail`` us late: the run was stopped
    RX_OVERFLOW = 3  # the receive buffer overflowed; bytes were lost
    FIRMWARE_FAULT = 4  # an exception in the main loop: outputs low, loop restarted


@dataclass(frozen=True)
class FieldSpec:
    """One field of a body: struct code, unit, meaning; ``count_of`` for array lengths."""

    name: str
    code: str
    unit: str
    doc: str
    array_max: int = 0  # >0: a counted array of up to this many elements
    count_field: str = ""  # for arrays: the field holding the element count


def _f(name: str, code: str, unit: str, doc: str) -> FieldSpec:
    return FieldSpec(name, code, unit, doc)


@dataclass(frozen=True)
class Message:
    """Base of every message; subclasses declare ``TYPE`` and ``SPEC``."""

    TYPE: ClassVar[MessageType]
    SPEC: ClassVar[tuple[FieldSpec, ...]]
    DOC: ClassVar[str]

    def fields_dict(self) -> dict[str, Any]:
        """Return the body fields as a plain dict (arrays as lists)."""
        return {f.name: (list(v) if isinstance(v, tuple) else v) for f, v in self._items()}

    def _items(self):
        return [(f, getattr(self, f.name)) for f in fields(self)]


def _fixed_struct(spec: tuple[FieldSpec, ...]) -> struct.Struct:
    return struct.Struct("<" + "".join(f.code for f in spec if not f.array_max))


@dataclass(frozen=True)
class Hello(Message):
    TYPE = MessageType.HELLO
    DOC = "Host opens a link session (new nonce: never a duplicate); the MCU replies INFO."
    SPEC = (
        _f("protocol_version", "H", "", "protocol version the host speaks"),
        _f("host_nonce", "I", "", "random per host session, echoed in INFO"),
    )
    protocol_version: int
    host_nonce: int


@dataclass(frozen=True)
class Ping(Message):
    TYPE = MessageType.PING
    DOC = "Clock-sync probe; the MCU replies PONG with its time as soon as it parses it."
    SPEC = (_f("host_time_ns", "Q", "ns", "host monotonic send time, echoed in PONG"),)
    host_time_ns: int


@dataclass(frozen=True)
class SetSchedule(Message):
    TYPE = MessageType.SET_SCHEDULE
    DOC = (
        "Load a trigger schedule (only while stopped). RS fires every rs_period_ticks; "
        "each GS offset is relative to the RS rising edge of its frame (negative: GS "
        "fires before RS, taken from the previous period); LED pulse j fires on RS "
        "frames f with f % led_count == j, at its offset from that frame's RS edge."
    )
    SPEC = (
        _f("rs_period_ticks", "I", "ticks", "RS trigger period"),
        _f("rs_pulse_ticks", "I", "ticks", "RS pulse width (high time)"),
        _f("gs_pulse_ticks", "I", "ticks", "GS pulse width"),
        _f("led_pulse_ticks", "I", "ticks", "LED pulse width"),
        _f("gs_mode", "B", "", "0 PER_FRAME, 1 ROUND_ROBIN"),
        _f("gs_count", "B", "", f"number of GS offsets, 0..{MAX_GS_OFFSETS}"),
        _f("led_count", "B", "", f"number of LED offsets, 0..{MAX_LED_PULSES}"),
        _f("reserved", "B", "", "0"),
        FieldSpec(
            "gs_offsets_ticks",
            "i",
            "ticks",
            "GS rising edge minus RS rising edge",
            MAX_GS_OFFSETS,
            "gs_count",
        ),
        FieldSpec(
            "led_offsets_ticks",
            "i",
            "ticks",
            "LED rising edge minus RS rising edge",
            MAX_LED_PULSES,
            "led_count",
        ),
    )
    rs_period_ticks: int
    rs_pulse_ticks: int
    gs_pulse_ticks: int
    led_pulse_ticks: int
    gs_mode: int
    gs_count: int
    led_count: int
    reserved: int
    gs_offsets_ticks: tuple[int, ...]
    led_offsets_ticks: tuple[int, ...]


@dataclass(frozen=True)
class Arm(Message):
    TYPE = MessageType.ARM
    DOC = "Check the loaded schedule and prepare outputs (lines stay low)."
    SPEC = ()


@dataclass(frozen=True)
class Start(Message):
    TYPE = MessageType.START
    DOC = "Start an armed schedule: the first RS edge at start_time_ticks (0: as soon as possible)."
    SPEC = (_f("start_time_ticks", "Q", "ticks", "device time of the first RS edge, or 0"),)
    start_time_ticks: int


@dataclass(frozen=True)
class Stop(Message):
    TYPE = MessageType.STOP
    DOC = (
        "Stop producing edges (lines go low); the schedule stays loaded, disarmed. With "
        "KEEP_RS_TRAIN the RS line keeps pulsing on its grid (not reported) for the next START."
    )
    SPEC = (_f("stop_flags", "I", "", "StopFlags: bit 0 KEEP_RS_TRAIN"),)
    stop_flags: int = 0


@dataclass(frozen=True)
class ResetCounters(Message):
    TYPE = MessageType.RESET_COUNTERS
    DOC = "Zero the per-channel edge counters and the RS frame index (not the event seq)."
    SPEC = ()


@dataclass(frozen=True)
class Info(Message):
    TYPE = MessageType.INFO
    DOC = "Reply to HELLO: versions, capabilities, boot id, device time."
    SPEC = (
        _f("boot_id", "I", "", "random, new on every MCU reset"),
        _f("protocol_version", "H", "", "protocol version the MCU speaks"),
        _f("fw_major", "B", "", "firmware version major"),
        _f("fw_minor", "B", "", "firmware version minor"),
        _f("fw_patch", "B", "", "firmware version patch"),
        _f("trigger_channels", "B", "", "trigger outputs (RS, GS, ...)"),
        _f("strobe_inputs", "B", "", "input-capture inputs for strobes"),
        _f("has_led", "B", "", "1 if the LED output exists"),
        _f("max_gs_offsets", "B", "", "max GS offsets per schedule"),
        _f("max_led_pulses", "B", "", "max LED offsets per schedule"),
        _f("reserved", "H", "", "0"),
        _f("tick_hz", "I", "Hz", "device clock rate (ticks per second)"),
        _f("min_pulse_ticks", "I", "ticks", "shortest pulse the outputs produce"),
        _f("host_nonce", "I", "", "echo of HELLO host_nonce"),
        _f("next_event_seq", "I", "", "seq the next event will carry"),
        _f("device_time_ticks", "Q", "ticks", "device time when INFO was built"),
    )
    boot_id: int
    protocol_version: int
    fw_major: int
    fw_minor: int
    fw_patch: int
    trigger_channels: int
    strobe_inputs: int
    has_led: int
    max_gs_offsets: int
    max_led_pulses: int
    reserved: int
    tick_hz: int
    min_pulse_ticks: int
    host_nonce: int
    next_event_seq: int
    device_time_ticks: int


@dataclass(frozen=True)
class Pong(Message):
    TYPE = MessageType.PONG
    DOC = "Reply to PING."
    SPEC = (
        _f("boot_id", "I", "", "current boot id"),
        _f("host_time_ns", "Q", "ns", "echo of PING host_time_ns"),
        _f("device_time_ticks", "Q", "ticks", "device time when the PING was parsed"),
    )
    boot_id: int
    host_time_ns: int
    device_time_ticks: int


@dataclass(frozen=True)
class ScheduleAck(Message):
    TYPE = MessageType.SCHEDULE_ACK
    DOC = "Reply to SET_SCHEDULE: accepted; crc32 of the SET_SCHEDULE body as loaded."
    SPEC = (
        _f("boot_id", "I", "", "current boot id"),
        _f("schedule_crc32", "I", "", "zlib.crc32 of the SET_SCHEDULE body bytes"),
    )
    boot_id: int
    schedule_crc32: int


@dataclass(frozen=True)
class ArmAck(Message):
    TYPE = MessageType.ARM_ACK
    DOC = "Reply to ARM."
    SPEC = (_f("boot_id", "I", "", "current boot id"),)
    boot_id: int


@dataclass(frozen=True)
class StartAck(Message):
    TYPE = MessageType.START_ACK
    DOC = "Reply to START with the device time the first RS edge will have."
    SPEC = (
        _f("boot_id", "I", "", "current boot id"),
        _f("start_time_ticks", "Q", "ticks", "device time of the first RS edge"),
    )
    boot_id: int
    start_time_ticks: int


@dataclass(frozen=True)
class StopAck(Message):
    TYPE = MessageType.STOP_ACK
    DOC = "Reply to STOP with the edges produced since START (or counter reset)."
    SPEC = (
        _f("boot_id", "I", "", "current boot id"),
        _f("rs_edges", "I", "", "RS edges produced"),
        _f("gs_edges", "I", "", "GS edges produced"),
        _f("led_edges", "I", "", "LED pulses produced"),
        _f("stop_time_ticks", "Q", "ticks", "device time the outputs stopped"),
    )
    boot_id: int
    rs_edges: int
    gs_edges: int
    led_edges: int
    stop_time_ticks: int


@dataclass(frozen=True)
class ResetCountersAck(Message):
    TYPE = MessageType.RESET_COUNTERS_ACK
    DOC = "Reply to RESET_COUNTERS."
    SPEC = (_f("boot_id", "I", "", "current boot id"),)
    boot_id: int


@dataclass(frozen=True)
class Nack(Message):
    TYPE = MessageType.NACK
    DOC = (
        "Refusal of the command with the same seq (nothing was applied). With code "
        "BAD_FRAME and seq 0 it reports an undecodable frame."
    )
    SPEC = (
        _f("boot_id", "I", "", "current boot id"),
        _f("command_type", "B", "", "type of the refused command (0 if unknown)"),
        _f("code", "B", "", "NackCode"),
        _f("field_index", "B", "", "array index of the bad element, 255 if none"),
        _f("reserved", "B", "", "0"),
        _f("value", "q", "", "the offending value"),
        _f("limit", "q", "", "the bound it violated"),
    )
    boot_id: int
    command_type: int
    code: int
    field_index: int
    reserved: int
    value: int
    limit: int


@dataclass(frozen=True)
class TriggerEdge(Message):
    TYPE = MessageType.TRIGGER_EDGE
    DOC = "A rising edge the MCU produced, timestamped by the timer hardware."
    SPEC = (
        _f("channel", "B", "", "Channel: 0 RS, 1 GS, 2 LED"),
        _f("slot", "B", "", "index into gs_offsets / led_offsets (0 for RS)"),
        _f("reserved", "H", "", "0"),
        _f("frame_index", "I", "", "RS frame this edge belongs to"),
        _f("edge_counter", "I", "", "per-channel edge count, from 0"),
        _f("device_time_ticks", "Q", "ticks", "rising edge time"),
    )
    channel: int
    slot: int
    reserved: int
    frame_index: int
    edge_counter: int
    device_time_ticks: int


@dataclass(frozen=True)
class StrobeEdge(Message):
    TYPE = MessageType.STROBE_EDGE
    DOC = "An edge on a strobe / exposure-active input, captured by timer input capture."
    SPEC = (
        _f("input", "B", "", "strobe input index"),
        _f("rising", "B", "", "1 rising, 0 falling"),
        _f("reserved", "H", "", "0"),
        _f("edge_counter", "I", "", "per-input edge count, from 0"),
        _f("device_time_ticks", "Q", "ticks", "captured edge time"),
    )
    input: int
    rising: int
    reserved: int
    edge_counter: int
    device_time_ticks: int


@dataclass(frozen=True)
class ErrorEvent(Message):
    TYPE = MessageType.ERROR_EVENT
    DOC = "An MCU-side fault."
    SPEC = (
        _f("code", "H", "", "McuErrorCode"),
        _f("reserved", "H", "", "0"),
        _f("detail", "I", "", "lost events / start lateness in us / lost bytes / faults"),
        _f("device_time_ticks", "Q", "ticks", "when it happened"),
    )
    code: int
    reserved: int
    detail: int
    device_time_ticks: int


@dataclass(frozen=True)
class Boot(Message):
    TYPE = MessageType.BOOT
    DOC = "Sent once after every MCU reset, with event seq 0."
    SPEC = (
        _f("boot_id", "I", "", "the new boot id"),
        _f("device_time_ticks", "Q", "ticks", "device time at boot"),
    )
    boot_id: int
    device_time_ticks: int


MESSAGE_CLASSES: dict[MessageType, type[Message]] = {
    cls.TYPE: cls
    for cls in (
        Hello,
        Ping,
        SetSchedule,
        Arm,
        Start,
        Stop,
        ResetCounters,
        Info,
        Pong,
        ScheduleAck,
        ArmAck,
        StartAck,
        StopAck,
        ResetCountersAck,
        Nack,
        TriggerEdge,
        StrobeEdge,
        ErrorEvent,
        Boot,
    )
}
EVENT_TYPES = frozenset(
    {MessageType.TRIGGER_EDGE, MessageType.STROBE_EDGE, MessageType.ERROR_EVENT, MessageType.BOOT}
)
REPLY_TYPE = {
    MessageType.HELLO: MessageType.INFO,
    MessageType.PING: MessageType.PONG,
    MessageType.SET_SCHEDULE: MessageType.SCHEDULE_ACK,
    MessageType.ARM: MessageType.ARM_ACK,
    MessageType.START: MessageType.START_ACK,
    MessageType.STOP: MessageType.STOP_ACK,
    MessageType.RESET_COUNTERS: MessageType.RESET_COUNTERS_ACK,
}


@dataclass(frozen=True)
class Packet:
    """A decoded payload: header fields plus the message."""

    seq: int
    flags: Flags
    message: Message


def encode_body(message: Message) -> bytes:
    """Return the body bytes of ``message`` (no header)."""
    spec = message.SPEC
    values = [getattr(message, f.name) for f in spec if not f.array_max]
    try:
        out = bytearray(_fixed_struct(spec).pack(*values))
        for f in spec:
            if f.array_max:
                items = getattr(message, f.name)
                if len(items) != getattr(message, f.count_field):
                    raise MessageError(
                        f"{f.name} has {len(items)} items, {f.count_field} says "
                        f"{getattr(message, f.count_field)}"
                    )
                if len(items) > f.array_max:
                    raise MessageError(f"{f.name} has {len(items)} items, at most {f.array_max}")
                out += struct.pack(f"<{len(items)}{f.code}", *items)
    except struct.error as error:
        raise MessageError(f"{message.TYPE.name}: {error}") from error
    return bytes(out)


def encode_payload(message: Message, seq: int, flags: Flags = Flags.NONE) -> bytes:
    """Return ``header || body`` for ``message``."""
    return HEADER.pack(int(message.TYPE), int(flags), seq) + encode_body(message)


def decode_payload(payload: bytes) -> Packet:
    """Parse a frame payload; raise MessageError for unknown types or wrong sizes."""
    if len(payload) < HEADER_SIZE:
        raise MessageError(f"payload of {len(payload)} bytes is shorter than the header")
    type_code, flags, seq = HEADER.unpack_from(payload)
    try:
        mtype = MessageType(type_code)
    except ValueError:
        raise MessageError(f"unknown message type 0x{type_code:02x}") from None
    cls = MESSAGE_CLASSES[mtype]
    body = payload[HEADER_SIZE:]
    fixed = _fixed_struct(cls.SPEC)
    if len(body) < fixed.size:
        raise MessageError(f"{mtype.name} body of {len(body)} bytes, expected {fixed.size}")
    fixed_values = dict(
        zip((f.name for f in cls.SPEC if not f.array_max), fixed.unpack_from(body), strict=True)
    )
    offset = fixed.size
    arrays = {}
    for f in cls.SPEC:
        if f.array_max:
            count = fixed_values[f.count_field]
            if count > f.array_max:
                raise MessageError(f"{mtype.name} {f.count_field}={count} exceeds {f.array_max}")
            item = struct.Struct(f"<{count}{f.code}")
            if len(body) < offset + item.size:
                raise MessageError(f"{mtype.name} body too short for {count} {f.name}")
            arrays[f.name] = item.unpack_from(body, offset)
            offset += item.size
    if offset != len(body):
        raise MessageError(f"{mtype.name} body of {len(body)} bytes, expected {offset}")
    return Packet(seq=seq, flags=Flags(flags & 0x03), message=cls(**fixed_values, **arrays))


def message_from_fields(type_name: str, values: dict[str, Any]) -> Message:
    """Build a message from its type name and a dict of fields (as in vectors.json)."""
    cls = MESSAGE_CLASSES[MessageType[type_name]]
    kwargs = {f.name: (tuple(values[f.name]) if f.array_max else values[f.name]) for f in cls.SPEC}
    return cls(**kwargs)


def body_size(cls: type[Message], **counts: int) -> int:
    """Size in bytes of ``cls``'s body for the given array counts."""
    size = _fixed_struct(cls.SPEC).size
    for f in cls.SPEC:
        if f.array_max:
            size += struct.calcsize("<" + f.code) * counts.get(f.count_field, 0)
    return size
