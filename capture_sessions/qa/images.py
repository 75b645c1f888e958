"""Reading pair images (PNG or TIFF, mono, RGB or RGBA) as RGB-ordered or mono uint8 arrays."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from capture_sessions.tiff import decode_tiff


def read_image(path: Path) -> np.ndarray:
    """(H, W) mono or (H, W, 3|4) RGB(A) array, uint8 or uint16, as stored in ``path``.

    A TIFF the recorder wrote is decoded by ``capture_sessions.tiff`` (read-only, a view
    of the file's bytes); every other file by OpenCV.
    """
    data = Path(path).read_bytes()
    if data[:4] == b"II*\0":
        try:
            recorded = decode_tiff(data)
        except ValueError as error:
            raise OSError(f"cannot read {path} as an image: {error}") from None
        if recorded is not None:
            return recorded
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise OSError(f"cannot read {path} as an image")
    if image.ndim == 3 and image.shape[2] == 1:
        return image[..., 0]
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA)
    return image


def as_rgb8(image: np.ndarray) -> tuple[np.ndarray, bool]:
    """uint8 (H, W, 3) RGB of ``image`` and whether it was mono (replicated to 3 channels)."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2), True
    return np.ascontiguousarray(image[..., :3]), False


def write_png_rgb(path: Path, rgb: np.ndarray) -> None:
    """Write a uint8 RGB array as an 8-bit 3-channel PNG."""
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
