"""The RP2040 firmware's own codec (COBS, CRC-32, framing, messages) against the host's.

The firmware modules are MicroPython code imported here on CPython; the same modules
run in the MicroPython VM in test_firmware_device.py.
"""

import json
import struct
import zlib
from pathlib import Path

import pytest
from cobs import cobs as reference_cobs
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.cobs import cobs_decode as host_cobs_decode
from firmware_protocol.cobs import cobs_encode as host_cobs_encode
from firmware_protocol.framing import encode_frame as host_encode_frame
from firmware_protocol.messages import (
    MAX_GS_OFFSETS,
    MAX_LED_PULSES,
    MESSAGE_CLASSES,
    Flags,
    SetSchedule,
    decode_payload,
    encode_payload,
    message_from_fields,
)
from firmware_protocol.pio_trace import firmware_module

VECTORS = json.loads((Path(__file__).parent.parent / "firmware_protocol/vectors.json").read_text())
fw_cobs = firmware_module("wire_cobs")
fw_crc = firmware_module("wire_crc32")
fw_framing = firmware_module("wire_framing")
fw_codec = firmware_module("wire_codec")


@pytest.mark.parametrize("vector", VECTORS, ids=[v["name"] for v in VECTORS])
def test_vectors_decode_to_their_fields_and_encode_to_the_same_bytes(vector):
    frame = bytes.fromhex(vector["frame_hex"])
    payload = fw_framing.decode_frame(frame[:-1])
    message_type, flags, seq, fields = fw_codec.decode_payload(payload)
    assert fw_codec.LAYOUTS[message_type][0] == vector["message"]
    assert (flags, seq, fields) == (vector["flags"], vector["seq"], vector["fields"])
    encoded = fw_framing.encode_frame(fw_codec.encode_payload(message_type, seq, fields, flags))
    assert encoded.hex() == vector["frame_hex"]


def test_every_host_message_type_has_the_same_layout_name():
    assert {m.name for m in MESSAGE_CLASSES} == set(fw_codec.TYPE_BY_NAME)
    for message_type in MESSAGE_CLASSES:
        assert fw_codec.TYPE_BY_NAME[message_type.name] == int(message_type)


@pytest.mark.parametrize("name", ["crc32", "table_crc32"])
def test_crc32_check_value_and_zlib(name):
    crc32 = getattr(fw_crc, name)
    assert crc32(b"123456789") == 0xCBF43926
    data = bytes(range(256)) * 3
    assert crc32(data) == zlib.crc32(data)
    assert crc32(data[100:], crc32(data[:100])) == zlib.crc32(data)


@given(st.binary(max_size=600))
@settings(max_examples=300)
def test_cobs_matches_the_reference_package(data):
    encoded = fw_cobs.cobs_encode(data)
    assert encoded == reference_cobs.encode(data)
    assert 0 not in encoded
    assert fw_cobs.cobs_decode(encoded) == data


@pytest.mark.parametrize("length", [253, 254, 255, 508, 509])
@pytest.mark.parametrize("tail", [b"", b"\x00", b"\x00\x07"])
def test_cobs_at_the_254_byte_block_boundary(length, tail):
    data = bytes((i % 255) + 1 for i in range(length)) + tail
    encoded = fw_cobs.cobs_encode(data)
    assert encoded == reference_cobs.encode(data)
    assert fw_cobs.cobs_decode(encoded) == data
    assert reference_cobs.decode(encoded) == data
    # the host's encoder ends a final full block with an empty one; both decoders agree
    assert host_cobs_decode(encoded) == data
    assert fw_cobs.cobs_decode(host_cobs_encode(data)) == data


@pytest.mark.parametrize("bad", [b"", b"\x00", b"\x05\x01\x02", b"\x02\x00"])
def test_cobs_decode_rejects_malformed_input(bad):
    with pytest.raises(fw_cobs.CobsError):
        fw_cobs.cobs_decode(bad)


def test_frame_receiver_resynchronises_after_garbage_and_counts_it():
    receiver = fw_framing.FrameReceiver()
    payload = b"\x02\x00\x01\x00\x00\x00" + bytes(8)
    good = host_encode_frame(payload)
    corrupted = bytearray(good)
    corrupted[3] ^= 0x40
    frames = receiver.feed(b"\x00" + bytes(corrupted) + good[:5])
    assert frames == [fw_framing.BAD_FRAME]
    assert receiver.bytes_discarded == len(corrupted)
    assert receiver.feed(good[5:]) == [payload]
    overlong = b"\x01" * (fw_framing.MAX_ENCODED_SIZE + 10) + b"\x00"
    discarded_before = receiver.bytes_discarded
    assert receiver.feed(overlong + good) == [fw_framing.BAD_FRAME, payload]
    assert receiver.bytes_discarded - discarded_before == len(overlong)


def _field_value(code: str):
    bits = struct.calcsize(code) * 8
    if code.islower():
        return st.integers(-(1 << (bits - 1)), (1 << (bits - 1)) - 1)
    return st.integers(0, (1 << bits) - 1)


@st.composite
def host_messages(draw):
    message_type = draw(st.sampled_from(sorted(MESSAGE_CLASSES)))
    cls = MESSAGE_CLASSES[message_type]
    values = {}
    for spec in cls.SPEC:
        if not spec.array_max:
            values[spec.name] = draw(_field_value(spec.code))
    if cls is SetSchedule:
        values["gs_count"] = draw(st.integers(0, MAX_GS_OFFSETS))
        values["led_count"] = draw(st.integers(0, MAX_LED_PULSES))
        for name, count in (("gs_offsets_ticks", "gs_count"), ("led_offsets_ticks", "led_count")):
            values[name] = draw(
                st.lists(_field_value("i"), min_size=values[count], max_size=values[count])
            )
    message = message_from_fields(message_type.name, values)
    seq = draw(st.integers(0, 0xFFFFFFFF))
    flags = draw(st.sampled_from([Flags.NONE, Flags.RETRANSMIT, Flags.DUPLICATE]))
    return message, seq, flags


@given(host_messages())
@settings(max_examples=400)
def test_host_to_firmware_and_back(item):
    message, seq, flags = item
    frame = host_encode_frame(encode_payload(message, seq, flags))
    message_type, fw_flags, fw_seq, fields = fw_codec.decode_payload(
        fw_framing.decode_frame(frame[:-1])
    )
    assert (message_type, fw_flags, fw_seq, fields) == (
        int(message.TYPE),
        int(flags),
        seq,
        message.fields_dict(),
    )
    again = fw_framing.encode_frame(fw_codec.encode_payload(message_type, fw_seq, fields, fw_flags))
    assert again == frame
    packet = decode_payload(fw_codec.encode_payload(message_type, fw_seq, fields, fw_flags))
    assert (packet.message, packet.seq, packet.flags) == (message, seq, flags)


@pytest.mark.parametrize(
    ("payload", "code"),
    [
        (b"\x01\x00\x01\x00", fw_codec.BAD_LENGTH_CODE),
        (b"\x33\x00\x01\x00\x00\x00", fw_codec.UNKNOWN_TYPE_CODE),
        (b"\x02\x00\x01\x00\x00\x00" + bytes(7), fw_codec.BAD_LENGTH_CODE),
        (b"\x03\x00\x01\x00\x00\x00" + bytes(16) + b"\x00\x09\x00\x00", fw_codec.BAD_LENGTH_CODE),
        (b"\x03\x00\x01\x00\x00\x00" + bytes(16) + b"\x00\x01\x00\x00", fw_codec.BAD_LENGTH_CODE),
    ],
    ids=["short-header", "unknown-type", "ping-short", "too-many-gs", "gs-array-missing"],
)
def test_decode_errors_carry_their_nack_code(payload, code):
    with pytest.raises(fw_codec.CodecError) as error:
        fw_codec.decode_payload(payload)
    assert error.value.nack_code == code
