"""Reading pair images (PNG or TIFF, mono, RGB or RGBA) as RGB-ordered or mono uint8 arrays."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from capture_sessions.names import shown
from capture_sessions.paths import SessionFileError
from capture_sessions.store import RecordedFile, read_recorded
from capture_sessions.tiff import decode_tiff


class ImageReadError(OSError):
    """An image file cannot be decoded (empty, cut short, not PNG or TIFF); names the file."""


def decode_image(data: bytes, name: str) -> np.ndarray:
    """(H, W) mono or (H, W, 3|4) RGB(A) array, uint8 or uint16, of an image file's bytes.

    A TIFF the recorder wrote is decoded by ``capture_sessions.tiff`` (a view of the
    bytes); every other file by OpenCV. ``name`` names the file in ``ImageReadError``.
    """
    if not data:
        raise ImageReadError(f"cannot read {name} as an image: it is empty (0 bytes)")
    if data[:4] == b"II*\0":
        try:
            recorded = decode_tiff(data)
        except ValueError as error:
            raise ImageReadError(f"cannot read {name} as an image: {error}") from None
        if recorded is not None:
            return recorded
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error:
        image = None
    if image is None:
        raise ImageReadError(
            f"cannot read {name} as an image ({len(data)} bytes: not a PNG or TIFF, or cut short)"
        )
    if image.ndim == 3 and image.shape[2] == 1:
        return image[..., 0]
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA)
    return image


def read_image(path: Path) -> np.ndarray:
    """``decode_image`` of the file at ``path`` (an image someone names, not a session's)."""
    if not Path(path).is_file():  # a FIFO would block the read
        raise ImageReadError(f"cannot read {path} as an image: it is not a regular file")
    return decode_image(Path(path).read_bytes(), str(path))


def read_pair_images(
    session_dir: Path, rs: RecordedFile, gs: RecordedFile, size_px: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """A recorded pair's RS and GS images: each file as the manifest recorded it
    (``read_recorded``: inside the session, size, crc32), decodable, and of the record's
    ``size_px`` (width, height); else ``SessionFileError`` saying which file and why."""
    images = []
    for recorded in (rs, gs):
        name = f"{recorded.what} {shown(recorded.rel_path)}"
        try:
            image = decode_image(read_recorded(session_dir, recorded), name)
        except ImageReadError as error:
            raise SessionFileError(str(error)) from None
        height, width = image.shape[:2]
        if (width, height) != size_px:
            raise SessionFileError(
                f"{name} is {width}x{height} px, the record says {size_px[0]}x{size_px[1]}"
            )
        images.append(image)
    return images[0], images[1]


def as_rgb8(image: np.ndarray) -> tuple[np.ndarray, bool]:
    """uint8 (H, W, 3) RGB of ``image`` and whether it was mono (replicated to 3 channels)."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2), True
    return np.ascontiguousarray(image[..., :3]), False


def png_rgb(rgb: np.ndarray) -> bytes:
    """A uint8 RGB array as the bytes of an 8-bit 3-channel PNG."""
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError("could not encode a PNG")
    return encoded.tobytes()
