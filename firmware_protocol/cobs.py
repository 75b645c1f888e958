"""Consistent Overhead Byte Stuffing (COBS): removes every 0x00 from a byte string.

The encoded frame never contains 0x00, so 0x00 can delimit frames on the wire. Overhead
is one byte per 254 bytes of data (plus one). Reference: Cheshire & Baker, 1999.
"""

from __future__ import annotations

from .errors import FrameError


def cobs_encode(data: bytes) -> bytes:
    """Return the COBS encoding of ``data`` (no trailing delimiter)."""
    out = bytearray()
    block = bytearray()
    for byte in data:
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(byte)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(encoded: bytes) -> bytes:
    """Invert :func:`cobs_encode`; raise FrameError on a malformed encoding."""
    out = bytearray()
    i = 0
    n = len(encoded)
    if n == 0:
        raise FrameError("empty COBS frame")
    while i < n:
        code = encoded[i]
        if code == 0:
            raise FrameError(f"0x00 inside COBS frame at offset {i}")
        end = i + code
        if end > n:
            raise FrameError(f"COBS block at offset {i} runs past the frame end")
        block = encoded[i + 1 : end]
        if 0 in block:
            raise FrameError(f"0x00 inside COBS block at offset {i}")
        out += block
        i = end
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)
