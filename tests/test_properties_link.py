"""Property: whatever a device sends back, the link ends each command in a reply or a
ProtocolError, soon, and without flooding the device with resends.

A scripted device on a pty answers each command the host sends with the next of a list
of drawn answers: raw bytes, frames of random payloads, frames with a valid header and a
random body, well-formed messages of any type with random fields (and the command's seq,
or another), nothing, or the right answer.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable, Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol.errors import McuResetError, ProtocolError
from firmware_protocol.framing import encode_frame
from firmware_protocol.link import QUICK_RESENDS, EventRecord, ResetNotice, open_link
from firmware_protocol.messages import (
    HEADER,
    MESSAGE_CLASSES,
    REPLY_TYPE,
    Arm,
    ArmAck,
    MessageType,
    Packet,
    encode_payload,
)
from tests.support import ScriptedDevice, info_frame

COMMAND_TIMEOUT_S = 0.1
ATTEMPT_TIMEOUT_S = 0.02
Answer = Callable[[Packet], bytes]
FIELD_RANGES = {
    code: (-(1 << (8 * size - 1)), (1 << (8 * size - 1)) - 1)
    if code.islower()
    else (0, (1 << (8 * size)) - 1)
    for code, size in ((c, struct.calcsize(c)) for c in "BHIQbhiq")
}


def _right(packet: Packet) -> bytes:
    """What a good device answers (INFO, PONG at the host's clock, ARM_ACK)."""
    message = packet.message
    if message.TYPE == MessageType.HELLO:
        return info_frame(packet.seq, message.host_nonce)
    if message.TYPE == MessageType.PING:
        pong = MESSAGE_CLASSES[MessageType.PONG](
            0x1234, message.host_time_ns, time.monotonic_ns() // 100
        )
        return encode_frame(encode_payload(pong, packet.seq))
    return encode_frame(encode_payload(ArmAck(0x1234), packet.seq))


def _seq(same: bool, other: int) -> Callable[[Packet], int]:
    return lambda packet: packet.seq if same else other


seqs = st.builds(_seq, st.booleans(), st.integers(0, 2**32 - 1))


@st.composite
def _message(draw) -> Answer:
    """A well-formed message of any type with random fields (INFO may echo the nonce)."""
    mtype = draw(st.sampled_from(sorted(MESSAGE_CLASSES)))
    cls = MESSAGE_CLASSES[mtype]
    values = {
        f.name: (() if f.array_max else draw(st.integers(*FIELD_RANGES[f.code]))) for f in cls.SPEC
    }
    for f in cls.SPEC:
        if f.array_max:
            values[f.count_field] = 0
    seq, echo = draw(seqs), draw(st.booleans())

    def answer(packet: Packet) -> bytes:
        fields = dict(values)
        if echo and "host_nonce" in fields and packet.message.TYPE == MessageType.HELLO:
            fields["host_nonce"] = packet.message.host_nonce
        if echo and "host_time_ns" in fields and packet.message.TYPE == MessageType.PING:
            fields["host_time_ns"] = packet.message.host_time_ns
        return encode_frame(encode_payload(cls(**fields), seq(packet)))

    return answer


answers = st.one_of(
    st.binary(max_size=60).map(lambda data: lambda packet: data),
    st.binary(min_size=1, max_size=60).map(lambda data: lambda packet: encode_frame(data)),
    st.builds(
        lambda code, flags, seq, body: (
            lambda packet: encode_frame(HEADER.pack(code, flags, seq(packet)) + body)
        ),
        st.sampled_from([int(t) for t in MessageType]) | st.integers(0, 255),
        st.integers(0, 255),
        seqs,
        st.binary(max_size=48),
    ),
    _message(),
    st.just(lambda packet: b""),
    st.just(_right),
)


@pytest.fixture(scope="module")
def device() -> Iterator[ScriptedDevice]:
    with ScriptedDevice(_right) as running:
        yield running


def _commands(link) -> Iterator[Callable[[], object]]:
    yield link.ping
    yield lambda: link.request(Arm())
    yield link.ping


@settings(
    max_examples=80,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(script=st.lists(answers, min_size=1, max_size=6))
def test_any_answer_ends_in_a_reply_or_a_protocol_error(
    device: ScriptedDevice, script: list[Answer]
) -> None:
    replies = iter(script)
    last = script[-1]
    device.answer = lambda packet: next(replies, last)(packet)
    device.received.clear()
    started = time.monotonic()
    commands = 1
    try:
        link = open_link(
            device.port, command_timeout_s=COMMAND_TIMEOUT_S, attempt_timeout_s=ATTEMPT_TIMEOUT_S
        )
    except ProtocolError:
        link = None
    if link is not None:
        try:
            assert link.info.capabilities.tick_hz > 0
            for command in _commands(link):
                commands += 1
                try:
                    command()
                except McuResetError:
                    commands += 1
                    try:
                        link.handshake()
                    except ProtocolError:
                        break
                except ProtocolError:
                    pass
            while (item := link.get_event(0)) is not None:
                assert isinstance(item, EventRecord | ResetNotice)
        finally:
            link.close()
    per_command = 2 + QUICK_RESENDS + COMMAND_TIMEOUT_S / ATTEMPT_TIMEOUT_S
    assert len(device.received) <= commands * per_command, len(device.received)
    assert time.monotonic() - started < 1.0 + commands * 2 * COMMAND_TIMEOUT_S
    assert {p.message.TYPE for p in device.received} <= set(REPLY_TYPE)
