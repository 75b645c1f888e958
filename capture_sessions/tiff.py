"""Baseline TIFF encoder (an 8-bit RGB or mono image in one strip) and its fast decoder.

The recorder writes these bytes itself (docs/decisions/0005): a full disk then raises
``ENOSPC`` in our own ``os.write`` instead of inside an image library that reports it
unreliably. The pair record travels as JSON in the standard ImageDescription tag, which
every TIFF reader (libtiff/OpenCV, OpenImageIO, Pillow) returns unchanged.

``decode_tiff`` reads back exactly what ``encode_tiff`` writes (a view of the strip, no
copy, when uncompressed) and declines anything else, which a general reader then reads:
QA reads every pair of a dataset, and libtiff costs six times as much for these files.
"""

from __future__ import annotations

import struct
import zlib
from typing import Any

import numpy as np

_SHORT, _LONG, _ASCII = 3, 4, 2
_TYPE_BYTES = {_SHORT: 2, _LONG: 4, _ASCII: 1}
_UNCOMPRESSED, _DEFLATE = 1, 8
_HORIZONTAL_PREDICTOR = 2
MAX_DECODED_BYTES = 1 << 28  # 256 MB: ten times a 4K RGB frame; a larger claim is refused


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
        compression = _UNCOMPRESSED
    else:
        diff = image.copy()
        np.subtract(image[:, 1:], image[:, :-1], out=diff[:, 1:])  # wraps modulo 256
        strip = zlib.compress(diff, deflate_level)
        compression = _DEFLATE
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
    if compression == _DEFLATE:
        entries.append((317, _SHORT, struct.pack("<H", _HORIZONTAL_PREDICTOR)))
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


def _ifd_values(data: bytes) -> dict[int, int] | None:
    """Tag -> value of the first IFD's single-valued SHORT/LONG entries (None: not one of
    ours: not little-endian TIFF, a second image, or a tag with several values). Values
    that lie past the end of the file raise ``ValueError``."""
    if len(data) < 8 or data[:4] != b"II*\0":
        return None
    (offset,) = struct.unpack_from("<I", data, 4)
    if offset + 2 > len(data):
        return None
    (count,) = struct.unpack_from("<H", data, offset)
    end = offset + 2 + 12 * count
    if end + 4 > len(data) or struct.unpack_from("<I", data, end)[0] != 0:
        return None  # truncated, or a second image follows
    values = {}
    for entry in range(count):
        tag, type_, n, value = struct.unpack_from("<HHII", data, offset + 2 + 12 * entry)
        if type_ in (_SHORT, _LONG):
            if tag == 258:  # BitsPerSample: one value per channel, all must be 8
                if n > 2 and value + 2 * n > len(data):
                    raise ValueError(
                        f"its BitsPerSample values ({n} at {value}) run past the end of the "
                        f"file ({len(data)} bytes: truncated?)"
                    )
                bits = data[value : value + 2 * n] if n > 2 else struct.pack("<I", value)
                if any(b != 8 for b in struct.unpack_from(f"<{n}H", bits)):
                    return None
                continue
            if n != 1:
                return None
            values[tag] = value & 0xFFFF if type_ == _SHORT else value
    return values


def decode_tiff(data: bytes) -> np.ndarray | None:
    """The (H, W) or (H, W, 3) uint8 image of a TIFF ``encode_tiff`` wrote, or None.

    None for any other TIFF (big-endian, tiled, several strips or images, other sample
    formats or compressions): read it with a general reader. A strip that does not fit
    the file raises ``ValueError``.
    """
    tags = _ifd_values(data)
    if tags is None:
        return None
    width, height = tags.get(256), tags.get(257)
    channels = tags.get(277, 1)
    compression = tags.get(259, _UNCOMPRESSED)
    predictor = tags.get(317, 1)
    offset, length = tags.get(273), tags.get(279)
    if (
        None in (width, height, offset, length)
        or channels not in (1, 3)
        or tags.get(262) != (2 if channels == 3 else 1)
        or tags.get(284, 1) != 1
        or tags.get(278, height) < height
        or tags.get(339, 1) != 1
        or (compression, predictor) not in ((_UNCOMPRESSED, 1), (_DEFLATE, _HORIZONTAL_PREDICTOR))
    ):
        return None
    size = width * height * channels
    if size > MAX_DECODED_BYTES:
        raise ValueError(
            f"it claims {width}x{height}x{channels} pixels, over {MAX_DECODED_BYTES} B"
        )
    if offset + length > len(data):
        raise ValueError(f"the strip ({length} bytes at {offset}) runs past the end of the file")
    if compression == _UNCOMPRESSED:
        if length != size:
            raise ValueError(
                f"the strip holds {length} bytes, {width}x{height}x{channels} need {size}"
            )
        pixels = np.frombuffer(data, np.uint8, size, offset)
    else:
        try:  # at most one byte more than the image needs: no inflating a small strip to GBs
            inflated = zlib.decompressobj().decompress(data[offset : offset + length], size + 1)
        except zlib.error as error:
            raise ValueError(f"the deflated strip is corrupt: {error}") from None
        if len(inflated) != size:
            raise ValueError(f"the strip inflates to {len(inflated)} bytes, not {size}")
        differences = np.frombuffer(inflated, np.uint8).reshape(height, width, channels)
        pixels = np.cumsum(differences, axis=1, dtype=np.uint8)  # undoes the predictor
    image = pixels.reshape(height, width, channels)
    return image[..., 0] if channels == 1 else image
