"""Consistent Overhead Byte Stuffing (COBS): removes every 0x00 from a byte string.

The encoded frame never contains 0x00, so 0x00 can delimit frames on the wire. Overhead
is one byte per 254 bytes of data (plus one). Reference: Cheshire & Baker, 1999.
"""

from __future__ import annotations

from .errors import FrameError


def cobs_encode(data: bytes) -> bytes:
    """Return the COBS encoding of ``data`` (no trailing delimiter).

    Block by block between the zeros (``bytes.split``), not byte by byte: a frame is a few
    slices, not a Python loop over its bytes.
    """
    out = bytearray()
    for block in bytes(data).split(b"\x00"):
        while len(block) >= 254:
            out.append(255)
            out += block[:254]
            block = block[254:]
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def cobs_decode(encoded: bytes) -> bytes:
    """Invert :func:`cobs_encode`; raise FrameError on a malformed encoding.

    In place: each code byte becomes the 0x00 that ends the block before it, or goes
    away if that block was a full one (code 255, no 0x00 after it); the first goes away.
    """
    n = len(encoded)
    if n == 0:
        raise FrameError("empty COBS frame")
    if 0 in encoded:
        raise FrameError(f"0x00 inside COBS frame at offset {encoded.index(0)}")
    out = bytearray(encoded)
    dropped = []
    i = 0
    previous_full = True
    while i < n:
        code = out[i]
        if previous_full:
            dropped.append(i)
        else:
            out[i] = 0
        previous_full = code == 255
        i += code
    if i != n:
        raise FrameError(f"COBS block at offset {i - code} runs past the frame end")
    for position in reversed(dropped):
        del out[position]
    return bytes(out)
