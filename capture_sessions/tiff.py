"""Baseline TIFF encoder: an 8-bit RGB or mono image to bytes in memory, in one strip.

The recorder writes these bytes itself (docs/decisions/0005): a full disk then raises
``ENOSPC`` in our own ``os.write`` instead of inside an image library that reports it
unreliably. The pair record travels as JSON in the standard ImageDescription tag, which
every TIFF reader (libtiff/OpenCV, OpenImageIO, Pillow) returns unchanged.
"""

from __future__ import annotations

import struct
import zlib
from typing import Any

import numpy as np

_SHORT, _LONG, _ASCII = 3, 4, 2
_TYPE_BYTES = {_SHORT: 2, _LONG: 4, _ASCII: 1}


def encode_tiff(
    image: np.ndarray, description: str, software: str, deflate_level: int | None
) -> tuple[list[Any], int]:
    """Baseline little-endian TIFF of an (H, W, 1|3) uint8 image in one strip.

    Returns the byte chunks to write (header+IFD, pixel strip) and their total length.
    ``deflate_level`` None writes uncompressed; otherwise Adobe deflate with the horizontal
    differencing predictor. ``description`` (ASCII) goes into ImageDescription.
    """
    height, width, channels = image.shape
    if deflate_level is None:
        strip: Any = memoryview(image).cast("B")
        compression = 1
    else:
        diff = image.copy()
        np.subtract(image[:, 1:], image[:, :-1], out=diff[:, 1:])  # wraps modulo 256
        strip = zlib.compress(diff, deflate_level)
        compression = 8
    entries: list[tuple[int, int, bytes]] = [
        (256, _LONG, struct.pack("<I", width)),
        (257, _LONG, struct.pack("<I", height)),
        (258, _SHORT, struct.pack(f"<{channels}H", *([8] * channels))),
        (259, _SHORT, struct.pack("<H", compression)),
        (262, _SHORT, struct.pack("<H", 2 if channels == 3 else 1)),  # RGB / BlackIsZero
        (270, _ASCII, description.encode("ascii") + b"\0"),
        (273, _LONG, b""),  # StripOffsets: filled in below
        (277, _SHORT, struct.pack("<H", channels)),
        (278, _LONG, struct.pack("<I", height)),
        (279, _LONG, struct.pack("<I", len(strip))),
        (284, _SHORT, struct.pack("<H", 1)),
        (305, _ASCII, software.encode("ascii", "replace") + b"\0"),
    ]
    if compression == 8:
        entries.append((317, _SHORT, struct.pack("<H", 2)))
    ifd_end = 8 + 2 + 12 * len(entries) + 4
    out_of_line = sum(len(p) + len(p) % 2 for _, _, p in entries if len(p) > 4)
    strip_offset = ifd_end + out_of_line
    header = bytearray(b"II*\0" + struct.pack("<IH", 8, len(entries)))
    extra = bytearray()
    for tag, type_, payload in entries:
        if tag == 273:
            payload = struct.pack("<I", strip_offset)
        count = len(payload) // _TYPE_BYTES[type_]
        if len(payload) <= 4:
            header += struct.pack("<HHI", tag, type_, count) + payload.ljust(4, b"\0")
        else:
            header += struct.pack("<HHII", tag, type_, count, ifd_end + len(extra))
            extra += payload + b"\0" * (len(payload) % 2)
    header += struct.pack("<I", 0) + extra
    return [bytes(header), strip], len(header) + len(strip)
