"""COBS (Consistent Overhead Byte Stuffing) for the firmware: removes every 0x00.

The encoder is the canonical one: a block of 254 non-zero bytes is coded 0xFF and ends
the output if the data ends there (no trailing empty block). Pure MicroPython.
"""


class CobsError(ValueError):
    """A malformed COBS encoding."""


def cobs_encode(data):
    """Return the COBS encoding of ``data`` (no trailing delimiter)."""
    out = bytearray(1)
    code_index = 0
    code = 1
    ended_full_block = False
    for byte in data:
        ended_full_block = False
        if byte == 0:
            out[code_index] = code
            code_index = len(out)
            out.append(0)
            code = 1
            continue
        out.append(byte)
        code += 1
        if code == 0xFF:
            out[code_index] = code
            code_index = len(out)
            out.append(0)
            code = 1
            ended_full_block = True
    if ended_full_block:
        out.pop()  # the data ended right after a full 254-byte block: no empty block
    else:
        out[code_index] = code
    return bytes(out)


def cobs_decode(encoded):
    """Invert :func:`cobs_encode`; raise CobsError on a malformed encoding."""
    n = len(encoded)
    if n == 0:
        raise CobsError("empty COBS frame")
    if encoded.find(b"\x00") >= 0:
        raise CobsError("0x00 inside COBS frame")
    out = bytearray()
    i = 0
    while i < n:
        code = encoded[i]
        end = i + code
        if end > n:
            raise CobsError("COBS block runs past the frame end")
        out += encoded[i + 1 : end]
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)
