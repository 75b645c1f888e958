"""COBS (Consistent Overhead Byte Stuffing) for the firmware: removes every 0x00.

The encoder is the canonical one: a block of 254 non-zero bytes is coded 0xFF and ends
the output if the data ends there (no trailing empty block). Pure MicroPython.
"""


class CobsError(ValueError):
    """A malformed COBS encoding."""


def cobs_encode(data):
    """Return the COBS encoding of ``data`` (no trailing delimiter).

    Block by block between the zeros (``bytes.split``, in C), not byte by byte.
    """
    out = bytearray()
    blocks = bytes(data).split(b"\x00")
    last = len(blocks) - 1
    for n, block in enumerate(blocks):
        full = False
        while len(block) >= 254:
            out.append(0xFF)
            out += block[:254]
            block = block[254:]
            full = True
        if not (full and not block and n == last):  # no empty block after a final full one
            out.append(len(block) + 1)
            out += block
    return bytes(out)


def cobs_decode(encoded):
    """Invert :func:`cobs_encode`; raise CobsError on a malformed encoding.

    In place: each code byte becomes the 0x00 that ends the block before it, or goes
    away if that block was a full one (code 0xFF, no 0x00 after it); the first goes away.
    """
    n = len(encoded)
    if n == 0:
        raise CobsError("empty COBS frame")
    if encoded.find(b"\x00") >= 0:
        raise CobsError("0x00 inside COBS frame")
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
        previous_full = code == 0xFF
        i += code
    if i != n:
        raise CobsError("COBS block runs past the frame end")
    decoded = bytearray()
    start = 0
    for position in dropped:
        decoded += out[start:position]
        start = position + 1
    decoded += out[start:]
    return bytes(decoded)
