"""CRC-32/ISO-HDLC (what zlib.crc32 computes): the built-in one, or a 256-entry table.

``crc32`` is ``binascii.crc32`` where the interpreter has it (CPython; MicroPython builds
with the extra-features ROM level, the RP2040's among them), else :func:`table_crc32`,
pure MicroPython. Both give the same result (tests/test_firmware_codec.py).
"""

_POLYNOMIAL_REFLECTED = 0xEDB88320


def _make_table():
    table = []
    for index in range(256):
        crc = index
        for _ in range(8):
            crc = (crc >> 1) ^ _POLYNOMIAL_REFLECTED if crc & 1 else crc >> 1
        table.append(crc)
    return table


_TABLE = _make_table()


def table_crc32(data, crc=0):
    """Return the CRC-32 of ``data``, continuing from ``crc`` (0 to start), by table."""
    table = _TABLE
    crc ^= 0xFFFFFFFF
    for byte in data:
        crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


try:
    from binascii import crc32
except ImportError:
    crc32 = table_crc32
