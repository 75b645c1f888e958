"""CRC-32/ISO-HDLC (what zlib.crc32 computes), table driven, pure MicroPython."""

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


def crc32(data, crc=0):
    """Return the CRC-32 of ``data``, continuing from ``crc`` (0 to start)."""
    table = _TABLE
    crc ^= 0xFFFFFFFF
    for byte in data:
        crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF
