"""Codec: COBS, framing, every message, the vectors and the generated spec tables."""

from __future__ import annotations

import contextlib
import json
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import docgen, vectors
from firmware_protocol.cobs import cobs_decode, cobs_encode
from firmware_protocol.errors import FrameError, MessageError
from firmware_protocol.framing import MAX_PAYLOAD_SIZE, FrameDecoder, encode_frame
from firmware_protocol.messages import (
    MESSAGE_CLASSES,
    Flags,
    SetSchedule,
    decode_payload,
    encode_payload,
    message_from_fields,
)

# Examples from Cheshire & Baker's COBS paper (as listed in most references).
COBS_EXAMPLES = [
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255)) + b"\x01"),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255)) + b"\x01"),
]


@pytest.mark.parametrize(("raw", "encoded"), COBS_EXAMPLES)
def test_cobs_known_examples(raw: bytes, encoded: bytes) -> None:
    assert cobs_encode(raw) == encoded
    assert cobs_decode(encoded) == raw


@given(st.binary(max_size=600))
def test_cobs_round_trip_has_no_zero(data: bytes) -> None:
    encoded = cobs_encode(data)
    assert 0 not in encoded
    assert cobs_decode(encoded) == data


def test_crc_is_iso_hdlc() -> None:
    assert zlib.crc32(b"123456789") == 0xCBF43926
    frame = encode_frame(b"\x02\x00\x01\x00\x00\x00")
    assert frame.endswith(b"\x00") and frame.count(0) == 1


def _vector_entries() -> list[dict]:
    return json.loads(vectors.VECTORS_PATH.read_text())


def test_vectors_file_is_generated_from_code() -> None:
    assert vectors.VECTORS_PATH.read_text() == vectors.render(), "run make vectors"


def test_vectors_cover_every_message_type() -> None:
    covered = {entry["message"] for entry in _vector_entries()}
    assert covered == {mtype.name for mtype in MESSAGE_CLASSES}


@pytest.mark.parametrize("entry", _vector_entries(), ids=lambda e: e["name"])
def test_vector_decodes_to_its_fields_and_back(entry: dict) -> None:
    frame = bytes.fromhex(entry["frame_hex"])
    payloads = list(FrameDecoder().feed(frame))
    assert len(payloads) == 1 and isinstance(payloads[0], bytes)
    packet = decode_payload(payloads[0])
    assert packet.message.TYPE.name == entry["message"]
    assert packet.seq == entry["seq"] and int(packet.flags) == entry["flags"]
    assert packet.message.fields_dict() == entry["fields"]
    rebuilt = message_from_fields(entry["message"], entry["fields"])
    assert encode_frame(encode_payload(rebuilt, entry["seq"], Flags(entry["flags"]))) == frame


def test_spec_tables_match_code() -> None:
    text = docgen.DOC_PATH.read_text()
    assert docgen.generated_section(text) == docgen.render_tables(), "run make vectors"


def test_wrong_body_length_and_unknown_type_are_message_errors() -> None:
    good = encode_payload(message_from_fields("PING", {"host_time_ns": 5}), 1)
    with pytest.raises(MessageError, match="PING body of 7 bytes"):
        decode_payload(good[:-1])
    with pytest.raises(MessageError, match="unknown message type 0x55"):
        decode_payload(b"\x55" + good[1:])
    with pytest.raises(MessageError, match="shorter than the header"):
        decode_payload(b"\x02\x00")


def test_schedule_array_count_must_match() -> None:
    schedule = SetSchedule(1000, 10, 10, 0, 0, 2, 0, 0, (0, 100), ())
    payload = encode_payload(schedule, 3)
    assert decode_payload(payload).message == schedule
    with pytest.raises(MessageError, match="too short for 2 gs_offsets"):
        decode_payload(payload[:-4])
    with pytest.raises(MessageError, match="gs_offsets_ticks has 1 items"):
        encode_payload(SetSchedule(1000, 10, 10, 0, 0, 2, 0, 0, (0,), ()), 3)
    with pytest.raises(MessageError, match="SET_SCHEDULE"):
        encode_payload(SetSchedule(-1, 10, 10, 0, 0, 0, 0, 0, (), ()), 3)


# -- fuzzing the decoder ----------------------------------------------------------------

_frames = [bytes.fromhex(entry["frame_hex"]) for entry in _vector_entries()]


@settings(max_examples=300)
@given(st.binary(max_size=2000))
def test_decoder_survives_random_bytes(data: bytes) -> None:
    decoder = FrameDecoder()
    for item in decoder.feed(data):
        # Only the protocol's own error, or a payload that passed the CRC.
        assert isinstance(item, bytes | FrameError)
        if isinstance(item, bytes):
            with contextlib.suppress(MessageError):
                decode_payload(item)


@st.composite
def _mutated_stream(draw):
    """A stream of valid frames with one frame's encoded bytes mutated."""
    indices = draw(st.lists(st.integers(0, len(_frames) - 1), min_size=3, max_size=8))
    victim = draw(st.integers(0, len(indices) - 1))
    frame = bytearray(_frames[indices[victim]][:-1])  # mutate the body, not the delimiter
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "insert", "delete", "replace"]))
        pos = draw(st.integers(0, max(0, len(frame) - 1)))
        if kind == "flip" and frame:
            frame[pos] ^= 1 << draw(st.integers(0, 7))
        elif kind == "insert":
            frame.insert(pos, draw(st.integers(0, 255)))
        elif kind == "delete" and len(frame) > 1:
            del frame[pos]
        elif frame:
            frame[pos] = draw(st.integers(0, 255))
    return indices, victim, bytes(frame) + b"\x00"


@settings(max_examples=400)
@given(_mutated_stream(), st.integers(1, 64))
def test_mutated_frame_is_rejected_and_costs_only_itself(case, chunk: int) -> None:
    indices, victim, mutated = case
    original = _frames[indices[victim]]
    stream = b"".join(mutated if i == victim else _frames[k] for i, k in enumerate(indices))
    decoder = FrameDecoder()
    payloads = []
    for start in range(0, len(stream), chunk):  # arbitrary chunking, as serial reads come
        payloads += [p for p in decoder.feed(stream[start : start + chunk]) if isinstance(p, bytes)]
    expected = [
        list(FrameDecoder().feed(_frames[k]))[0] for i, k in enumerate(indices) if i != victim
    ]
    if mutated == original:
        return
    # Every other frame is decoded; the mutated one never yields a wrong payload.
    original_payload = list(FrameDecoder().feed(original))[0]
    others = [p for p in payloads if p != original_payload]
    assert others == [p for p in expected if p != original_payload]
    assert len(payloads) <= len(expected) + 1


def test_garbage_between_frames_then_resync() -> None:
    decoder = FrameDecoder()
    garbage = bytes(range(1, 200)) * 3  # no delimiter for 597 bytes: over-long, discarded
    items = list(decoder.feed(garbage + b"\x00" + _frames[1] + _frames[2]))
    assert isinstance(items[0], FrameError)
    assert [i for i in items if isinstance(i, bytes)] == [
        list(FrameDecoder().feed(_frames[1]))[0],
        list(FrameDecoder().feed(_frames[2]))[0],
    ]
    assert decoder.stats.frames_bad == 1 and decoder.stats.frames_ok == 2


def test_oversized_payload_refused() -> None:
    with pytest.raises(FrameError, match="exceeds"):
        encode_frame(bytes(MAX_PAYLOAD_SIZE + 1))
