"""Wire frames for the firmware: ``COBS(payload || crc32_le(payload)) || 0x00``.

:class:`FrameReceiver` accumulates received bytes up to each 0x00 delimiter and hands
out payloads; a frame that fails COBS, length or CRC checks is reported as bad, and the
next delimiter resynchronises. Pure MicroPython.
"""

import struct

from wire_cobs import CobsError, cobs_decode, cobs_encode
from wire_crc32 import crc32

CRC_SIZE = 4
MAX_PAYLOAD_SIZE = 240
MAX_ENCODED_SIZE = MAX_PAYLOAD_SIZE + CRC_SIZE + 2
BAD_FRAME = None  # what FrameReceiver.feed yields for a frame that failed its checks


def encode_frame(payload):
    """Return the complete wire frame for ``payload``, including the final 0x00."""
    if len(payload) > MAX_PAYLOAD_SIZE:
        raise ValueError("payload too long")
    return cobs_encode(payload + struct.pack("<I", crc32(payload))) + b"\x00"


def decode_frame(encoded):
    """Return the payload of one frame (without its delimiter), or None if it is bad."""
    if len(encoded) > MAX_ENCODED_SIZE:
        return BAD_FRAME
    try:
        body = cobs_decode(encoded)
    except CobsError:
        return BAD_FRAME
    if len(body) < CRC_SIZE + 1:
        return BAD_FRAME
    payload = body[:-CRC_SIZE]
    if crc32(payload) != struct.unpack("<I", body[-CRC_SIZE:])[0]:
        return BAD_FRAME
    return payload


class FrameReceiver:
    """Splits a byte stream at 0x00; counts the bytes it had to discard."""

    def __init__(self):
        self._buffer = bytearray()
        self._overflowed = False
        self.bytes_discarded = 0

    def feed(self, data):
        """Feed received bytes; return the list of complete frames (payload or BAD_FRAME)."""
        frames = []
        start = 0
        n = len(data)
        while start < n or not n:
            end = data.find(b"\x00", start)
            self._append(data[start:] if end < 0 else data[start:end])
            if end < 0:
                break
            start = end + 1
            chunk, overflowed = self._buffer, self._overflowed
            self._buffer = bytearray()
            self._overflowed = False
            if overflowed:
                self.bytes_discarded += 1  # the delimiter that ended the over-long frame
                frames.append(BAD_FRAME)
            elif chunk:
                payload = decode_frame(bytes(chunk))
                if payload is BAD_FRAME:
                    self.bytes_discarded += len(chunk) + 1
                frames.append(payload)
        return frames

    def _append(self, data):
        """Buffer the bytes of a frame; an over-long frame is discarded up to its end."""
        if self._overflowed:
            self.bytes_discarded += len(data)
            return
        if len(self._buffer) + len(data) > MAX_ENCODED_SIZE:
            self.bytes_discarded += len(self._buffer) + len(data)
            self._buffer = bytearray()
            self._overflowed = True
            return
        self._buffer += data
