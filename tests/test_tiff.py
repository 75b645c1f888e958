"""The recorder's TIFF files: the fast decoder reads exactly what the encoder writes, and
declines every other TIFF, which the general reader then reads."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import OpenImageIO as oiio
import pytest

from capture_sessions.qa.images import read_image
from capture_sessions.tiff import decode_tiff, encode_tiff


def _write(path: Path, image: np.ndarray, deflate_level: int | None) -> bytes:
    """``image`` (H, W[, 3]) written as the recorder writes it; the file's bytes."""
    pixels = image if image.ndim == 3 else image[..., None]
    chunks, length = encode_tiff(pixels, '{"pair_index": 7}', "rig test", deflate_level)
    data = b"".join(bytes(chunk) for chunk in chunks)
    assert len(data) == length
    path.write_bytes(data)
    return data


def _oiio_pixels(path: Path) -> np.ndarray:
    """The pixels as OpenImageIO (not our decoder) reads them."""
    image_in = oiio.ImageInput.open(str(path))
    assert image_in is not None, oiio.geterror()
    try:
        return image_in.read_image(oiio.UINT8)
    finally:
        image_in.close()


@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("deflate_level", [None, 1, 6])
def test_decoder_reads_what_the_encoder_wrote(
    tmp_path: Path, channels: int, deflate_level: int | None
) -> None:
    rng = np.random.default_rng(channels * 10 + (deflate_level or 0))
    shape = (37, 53, 3) if channels == 3 else (37, 53)
    image = rng.integers(0, 256, shape, dtype=np.uint8)
    path = tmp_path / "pair.tif"
    data = _write(path, image, deflate_level)
    decoded = decode_tiff(data)
    assert decoded is not None and decoded.dtype == np.uint8
    assert np.array_equal(decoded, image)
    assert np.array_equal(_oiio_pixels(path).reshape(shape), decoded)
    assert np.array_equal(read_image(path), image)


def test_other_tiffs_are_declined_and_read_by_opencv(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (40, 30, 3), dtype=np.uint8)
    lzw = tmp_path / "opencv.tif"  # libtiff: LZW, its own strips
    assert cv2.imwrite(str(lzw), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert decode_tiff(lzw.read_bytes()) is None
    assert np.array_equal(read_image(lzw), rgb)

    deep = tmp_path / "16bit.tif"
    mono16 = rng.integers(0, 65536, (20, 10), dtype=np.uint16)
    assert cv2.imwrite(str(deep), mono16)
    assert decode_tiff(deep.read_bytes()) is None
    assert np.array_equal(read_image(deep), mono16)

    ours = bytearray(_write(tmp_path / "ours.tif", rgb, None))
    ours[:4] = b"MM\0*"  # the same bytes claimed big-endian: not ours
    assert decode_tiff(bytes(ours)) is None


def test_a_truncated_recorder_tiff_is_an_error_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "cut.tif"
    data = _write(path, np.zeros((30, 30), np.uint8), None)
    path.write_bytes(data[:-100])
    with pytest.raises(OSError, match=r"cut\.tif.*runs past the end"):
        read_image(path)
    deflated = _write(path, np.full((30, 30, 3), 9, np.uint8), 1)
    strip_start = deflated.index(b"\x78\x01")  # the zlib header of level 1
    corrupt = bytearray(deflated)
    corrupt[strip_start + 2 : strip_start + 6] = b"\xff\xff\xff\xff"
    path.write_bytes(bytes(corrupt))
    with pytest.raises(OSError, match=r"cut\.tif.*corrupt"):
        read_image(path)
