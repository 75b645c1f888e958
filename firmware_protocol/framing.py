"""Frames on the wire: ``COBS(payload || crc32_le(payload)) || 0x00``.

crc32 is CRC-32/ISO-HDLC, the one :func:`zlib.crc32` computes. See docs/protocol.md.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass

from .cobs import cobs_decode, cobs_encode
from .errors import FrameError

DELIMITER = 0x00
CRC_SIZE = 4
MAX_PAYLOAD_SIZE = 240
# COBS adds one byte per 254 (one block here) plus the leading code byte.
MAX_ENCODED_SIZE = MAX_PAYLOAD_SIZE + CRC_SIZE + 2


def encode_frame(payload: bytes) -> bytes:
    """Return the complete wire frame for ``payload``, including the final 0x00."""
    if len(payload) > MAX_PAYLOAD_SIZE:
        raise FrameError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_SIZE}")
    body = payload + struct.pack("<I", zlib.crc32(payload))
    return cobs_encode(body) + b"\x00"


def decode_frame_body(encoded: bytes) -> bytes:
    """Decode one frame (without its delimiter) and return its payload; check the CRC."""
    if len(encoded) > MAX_ENCODED_SIZE:
        raise FrameError(f"frame of {len(encoded)} bytes exceeds {MAX_ENCODED_SIZE}")
    body = cobs_decode(encoded)
    if len(body) < CRC_SIZE + 1:
        raise FrameError(f"frame body of {len(body)} bytes is shorter than header + CRC")
    payload, crc_bytes = body[:-CRC_SIZE], body[-CRC_SIZE:]
    (crc,) = struct.unpack("<I", crc_bytes)
    if zlib.crc32(payload) != crc:
        raise FrameError("CRC mismatch")
    return payload


@dataclass
class DecoderStats:
    """Counts kept by a :class:`FrameDecoder` since it was made."""

    frames_ok: int = 0
    frames_bad: int = 0
    bytes_discarded: int = 0


class FrameDecoder:
    """Splits a byte stream at 0x00 delimiters and yields payloads or FrameErrors.

    A corrupted frame costs that frame only: the decoder resynchronises at the next
    delimiter. An over-long run without a delimiter is discarded as one bad frame.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self._overflowed = False
        self.stats = DecoderStats()

    def feed(self, data: bytes) -> Iterator[bytes | FrameError]:
        """Feed received bytes; yield each complete frame's payload or its FrameError."""
        start = 0
        while True:
            end = data.find(b"\x00", start)
            if end < 0:
                self._append(data[start:])
                return
            self._append(data[start:end])
            chunk, overflowed = bytes(self._buffer), self._overflowed
            self._buffer.clear()
            self._overflowed = False
            start = end + 1
            if not chunk and not overflowed:
                continue  # back-to-back delimiters: an idle line, not a frame
            try:
                if overflowed:
                    raise FrameError(f"no delimiter within {MAX_ENCODED_SIZE} bytes")
                payload = decode_frame_body(chunk)
            except FrameError as error:
                self.stats.frames_bad += 1
                self.stats.bytes_discarded += len(chunk) + 1
                yield error
            else:
                self.stats.frames_ok += 1
                yield payload

    def _append(self, data: bytes) -> None:
        if self._overflowed:
            self.stats.bytes_discarded += len(data)
            return
        self._buffer += data
        if len(self._buffer) > MAX_ENCODED_SIZE:
            self.stats.bytes_discarded += len(self._buffer)
            self._buffer.clear()
            self._overflowed = True
