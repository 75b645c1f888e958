"""Folders of board views: listing, reading and pairing RS with GS (calibration.image_folders)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.charuco import CalibrationInputError
from calibration.image_folders import image_files, paired_files, read_image


def _write(folder: Path, *names: str, shape: tuple[int, ...] = (4, 6)) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        assert cv2.imwrite(str(folder / name), np.full(shape, 128, np.uint8))


def test_image_files_are_the_images_sorted_by_name(tmp_path: Path) -> None:
    _write(tmp_path, "b.png", "a.JPG", "c.tif")
    (tmp_path / "notes.txt").write_text("not an image")
    names = [p.name for p in image_files(tmp_path)]
    assert names == ["a.JPG", "b.png", "c.tif"]


def test_a_missing_or_empty_folder_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(CalibrationInputError, match="does not exist"):
        image_files(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("")
    with pytest.raises(CalibrationInputError, match="no images .* in .*empty"):
        image_files(tmp_path / "empty")


def test_read_image_gives_8_bit_grey(tmp_path: Path) -> None:
    colour = np.zeros((5, 7, 3), np.uint8)
    colour[..., 2] = 200  # red in OpenCV's BGR order
    assert cv2.imwrite(str(tmp_path / "v.png"), colour)
    image = read_image(tmp_path / "v.png")
    assert image.shape == (5, 7) and image.dtype == np.uint8
    assert abs(int(image[0, 0]) - 0.299 * 200) <= 1  # luma of pure red


def test_read_image_of_a_broken_file_is_an_input_error(tmp_path: Path) -> None:
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.raises(CalibrationInputError, match="cannot read image .*broken.png"):
        read_image(tmp_path / "broken.png")


def test_paired_files_pair_same_named_views(tmp_path: Path) -> None:
    _write(tmp_path / "rs", "v2.png", "v1.png")
    _write(tmp_path / "gs", "v1.png", "v2.png")
    pairs = paired_files(tmp_path / "rs", tmp_path / "gs")
    assert [(name, rs.parent.name, gs.parent.name) for name, rs, gs in pairs] == [
        ("v1.png", "rs", "gs"),
        ("v2.png", "rs", "gs"),
    ]


def test_unpaired_views_are_named_on_both_sides(tmp_path: Path) -> None:
    _write(tmp_path / "rs", "v1.png", "only_rs.png")
    _write(tmp_path / "gs", "v1.png", "only_gs.png")
    with pytest.raises(CalibrationInputError) as caught:
        paired_files(tmp_path / "rs", tmp_path / "gs")
    message = str(caught.value)
    assert message.startswith("RS and GS images do not pair")
    assert "1 in " in message and "(only_rs.png)" in message and "(only_gs.png)" in message
