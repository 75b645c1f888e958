"""The message codec of the firmware: payload = header ``type flags seq`` || body.

Every body is a fixed little-endian layout; SET_SCHEDULE ends with two counted i32
arrays (``gs_offsets_ticks``, ``led_offsets_ticks``). Messages are plain dicts of
fields (MicroPython has no dataclasses); ``LAYOUTS`` names every field in wire order.
Pure MicroPython: signed fields go through struct, never int.from_bytes.
"""

import struct

PROTOCOL_VERSION = 2
HEADER_FORMAT = "<BBI"
HEADER_SIZE = 6
FLAG_RETRANSMIT = 0x01
FLAG_DUPLICATE = 0x02
KEEP_RS_TRAIN = 0x01  # STOP stop_flags bit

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

# type -> (name, fixed-part struct format, field names in wire order)
LAYOUTS = {
    HELLO: ("HELLO", "<HI", ("protocol_version", "host_nonce")),
    PING: ("PING", "<Q", ("host_time_ns",)),
    SET_SCHEDULE: (
        "SET_SCHEDULE",
        "<IIIIBBBB",
        (
            "rs_period_ticks",
            "rs_pulse_ticks",
            "gs_pulse_ticks",
            "led_pulse_ticks",
            "gs_mode",
            "gs_count",
            "led_count",
            "reserved",
        ),
    ),
    ARM: ("ARM", "<", ()),
    START: ("START", "<Q", ("start_time_ticks",)),
    STOP: ("STOP", "<I", ("stop_flags",)),
    RESET_COUNTERS: ("RESET_COUNTERS", "<", ()),
    INFO: (
        "INFO",
        "<IHBBBBBBBBHIIIIQ",
        (
            "boot_id",
            "protocol_version",
            "fw_major",
            "fw_minor",
            "fw_patch",
            "trigger_channels",
            "strobe_inputs",
            "has_led",
            "max_gs_offsets",
            "max_led_pulses",
            "reserved",
            "tick_hz",
            "min_pulse_ticks",
            "host_nonce",
            "next_event_seq",
            "device_time_ticks",
        ),
    ),
    PONG: ("PONG", "<IQQ", ("boot_id", "host_time_ns", "device_time_ticks")),
    SCHEDULE_ACK: ("SCHEDULE_ACK", "<II", ("boot_id", "schedule_crc32")),
    ARM_ACK: ("ARM_ACK", "<I", ("boot_id",)),
    START_ACK: ("START_ACK", "<IQ", ("boot_id", "start_time_ticks")),
    STOP_ACK: (
        "STOP_ACK",
        "<IIIIQ",
        ("boot_id", "rs_edges", "gs_edges", "led_edges", "stop_time_ticks"),
    ),
    RESET_COUNTERS_ACK: ("RESET_COUNTERS_ACK", "<I", ("boot_id",)),
    NACK: (
        "NACK",
        "<IBBBBqq",
        ("boot_id", "command_type", "code", "field_index", "reserved", "value", "limit"),
    ),
    TRIGGER_EDGE: (
        "TRIGGER_EDGE",
        "<BBHIIQ",
        ("channel", "slot", "reserved", "frame_index", "edge_counter", "device_time_ticks"),
    ),
    STROBE_EDGE: (
        "STROBE_EDGE",
        "<BBHIQ",
        ("input", "rising", "reserved", "edge_counter", "device_time_ticks"),
    ),
    ERROR_EVENT: ("ERROR_EVENT", "<HHIQ", ("code", "reserved", "detail", "device_time_ticks")),
    BOOT: ("BOOT", "<IQ", ("boot_id", "device_time_ticks")),
}
TYPE_BY_NAME = {layout[0]: code for code, layout in LAYOUTS.items()}
# SET_SCHEDULE's counted arrays: (field, count field), in wire order
SCHEDULE_ARRAYS = (("gs_offsets_ticks", "gs_count"), ("led_offsets_ticks", "led_count"))
MAX_GS_OFFSETS = 8
MAX_LED_PULSES = 16


class CodecError(ValueError):
    """A payload that does not parse; ``nack_code`` says why (UNKNOWN_TYPE, BAD_LENGTH)."""

    def __init__(self, nack_code, message):
        super().__init__(message)
        self.nack_code = nack_code


UNKNOWN_TYPE_CODE = 2
BAD_LENGTH_CODE = 3


def encode_body(message_type, fields):
    """Return the body bytes of a message given as a dict of fields."""
    name, fixed_format, names = LAYOUTS[message_type]
    out = struct.pack(fixed_format, *[fields[n] for n in names])
    if message_type == SET_SCHEDULE:
        for array, count_field in SCHEDULE_ARRAYS:
            items = fields[array]
            if len(items) != fields[count_field]:
                raise ValueError(name + ": " + array + " length differs from " + count_field)
            if items:
                out += struct.pack("<%di" % len(items), *items)
    return out


def encode_payload(message_type, seq, fields, flags=0):
    """Return ``header || body``."""
    return struct.pack(HEADER_FORMAT, message_type, flags, seq) + encode_body(message_type, fields)


def decode_payload(payload):
    """Parse a payload into ``(type, flags, seq, fields)``; raise CodecError if it is bad."""
    if len(payload) < HEADER_SIZE:
        raise CodecError(BAD_LENGTH_CODE, "payload shorter than the header")
    message_type, flags, seq = struct.unpack_from(HEADER_FORMAT, payload, 0)
    layout = LAYOUTS.get(message_type)
    if layout is None:
        raise CodecError(UNKNOWN_TYPE_CODE, "unknown message type")
    name, fixed_format, names = layout
    body_size = len(payload) - HEADER_SIZE
    fixed_size = struct.calcsize(fixed_format)
    if body_size < fixed_size:
        raise CodecError(BAD_LENGTH_CODE, name + " body too short")
    fields = {}
    for key, value in zip(names, struct.unpack_from(fixed_format, payload, HEADER_SIZE)):
        fields[key] = value
    offset = HEADER_SIZE + fixed_size
    if message_type == SET_SCHEDULE:
        limits = {"gs_count": MAX_GS_OFFSETS, "led_count": MAX_LED_PULSES}
        for array, count_field in SCHEDULE_ARRAYS:
            count = fields[count_field]
            if count > limits[count_field] or offset + 4 * count > len(payload):
                raise CodecError(BAD_LENGTH_CODE, name + " arrays do not fit the body")
            fields[array] = (
                list(struct.unpack_from("<%di" % count, payload, offset)) if count else []
            )
            offset += 4 * count
    if offset != len(payload):
        raise CodecError(BAD_LENGTH_CODE, name + " body has the wrong length")
    return message_type, flags & 0x03, seq, fields


def decode_seq(payload):
    """The header seq of a payload at least ``HEADER_SIZE`` long."""
    return struct.unpack_from(HEADER_FORMAT, payload, 0)[2]
