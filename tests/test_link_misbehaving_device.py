"""A device that answers, but not as the protocol says: clear errors, no resend storms."""

from __future__ import annotations

import json
import time

import pytest

from firmware_protocol.errors import LinkError
from firmware_protocol.framing import encode_frame
from firmware_protocol.link import open_link
from firmware_protocol.messages import (
    HEADER,
    MessageType,
    Nack,
    NackCode,
    Pong,
    encode_payload,
)
from rig.testing.cli import run_rig
from tests.support import ScriptedDevice, info_frame

NOT_SPEAKING = "not speaking the sync-MCU protocol"


def _nack(seq: int, code: NackCode) -> bytes:
    return encode_frame(encode_payload(Nack(0x1234, MessageType.HELLO, code, 255, 0, 0, 0), seq))


def _pong(packet, device_ticks: int | None = None, echo_ns: int = 0) -> bytes:
    """A PONG to ``packet`` (the device time is the host's, at 10 MHz, unless given)."""
    ticks = time.monotonic_ns() // 100 if device_ticks is None else device_ticks
    pong = Pong(0x1234, packet.message.host_time_ns + echo_ns, ticks)
    return encode_frame(encode_payload(pong, packet.seq))


def _answer_hello(packet, **info) -> bytes:
    """INFO to a HELLO (with ``info`` fields), a correct PONG to anything else."""
    if packet.message.TYPE != MessageType.HELLO:
        return _pong(packet)
    return info_frame(packet.seq, packet.message.host_nonce, **info)


def test_rig_mcu_info_against_a_device_that_nacks_hello() -> None:
    with ScriptedDevice(lambda p: _nack(p.seq, NackCode.UNKNOWN_TYPE)) as device:
        result = run_rig("mcu", "info", "--port", device.port, "--timeout-s", "0.5")
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    assert NOT_SPEAKING in result.stderr and "refused HELLO" in result.stderr


def test_rig_mcu_ping_against_an_info_with_tick_hz_0() -> None:
    with ScriptedDevice(lambda p: _answer_hello(p, tick_hz=0)) as device:
        result = run_rig("mcu", "ping", "--port", device.port, "--count", "2")
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    assert NOT_SPEAKING in result.stderr and "tick_hz 0" in result.stderr


def _answering_ping(answer_ping) -> ScriptedDevice:
    """A device that answers HELLO with a good INFO and PING with ``answer_ping(packet)``."""
    return ScriptedDevice(
        lambda p: _answer_hello(p) if p.message.TYPE == MessageType.HELLO else answer_ping(p)
    )


def _assert_ping_refused(port: str, match: str) -> None:
    link = open_link(port, command_timeout_s=0.5)
    try:
        with pytest.raises(LinkError, match=match):
            link.ping()
    finally:
        link.close()


@pytest.mark.parametrize("device_ticks", [0, 2**64 - 1])
def test_pong_times_that_cannot_be_are_refused(device_ticks: int) -> None:
    with _answering_ping(lambda p: _pong(p, device_ticks)) as device:
        _assert_ping_refused(device.port, f"PONG device time.*{NOT_SPEAKING}")
        result = run_rig("mcu", "ping", "--port", device.port, "--count", "3", "--json")
    assert result.returncode == 1, result.stdout + result.stderr
    report = json.loads(result.stdout)
    assert report["answered"] == 0 and report["lost"] == 3
    assert "PONG device time" in report["last_error"]


def _unknown_type(packet) -> bytes:
    return encode_frame(HEADER.pack(0x99, 0, packet.seq) + bytes(8))


def _bad_length_info(packet) -> bytes:
    return encode_frame(HEADER.pack(MessageType.INFO, 0, packet.seq) + bytes(7))


@pytest.mark.parametrize("answer", [_unknown_type, _bad_length_info], ids=["type", "length"])
def test_replies_that_are_no_message_do_not_start_a_resend_storm(answer) -> None:
    with ScriptedDevice(answer) as device:
        started = time.monotonic()
        with pytest.raises(LinkError, match=NOT_SPEAKING) as raised:
            open_link(device.port, command_timeout_s=1.0)
        assert time.monotonic() - started < 1.5
        hellos = sum(1 for p in device.received if p.message.TYPE == MessageType.HELLO)
    # One send per 30 ms attempt and a few quick resends; before, thousands in a second.
    assert hellos <= 45, hellos
    assert "powered" not in str(raised.value)


def test_a_nack_to_ping_is_a_clear_error() -> None:
    with _answering_ping(lambda p: _nack(p.seq, NackCode.BAD_STATE)) as device:
        _assert_ping_refused(device.port, f"refused PING.*{NOT_SPEAKING}")


def test_a_pong_that_does_not_echo_the_ping_is_refused() -> None:
    with _answering_ping(lambda p: _pong(p, echo_ns=1)) as device:
        _assert_ping_refused(device.port, f"does not echo.*{NOT_SPEAKING}")
