"""Folders of board views: the image files of a folder, reading them, pairing RS with GS.

Calibration reads still views from folders (written by hand or by ``rig calibrate ...
--live N``); the two images of one board pose carry the same file name in the RS and the
GS folder. Problems are :class:`CalibrationInputError` whose message says what to fix.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from calibration.charuco import CalibrationInputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def image_files(directory: str | Path) -> list[Path]:
    """The image files of ``directory`` sorted by name; CalibrationInputError if there are none."""
    directory = Path(directory)
    if not directory.is_dir():
        raise CalibrationInputError(f"image folder {directory} does not exist")
    files = sorted(p for p in directory.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise CalibrationInputError(
            f"no images ({', '.join(IMAGE_SUFFIXES)}) in {directory}: point --images at the "
            "folder of board views"
        )
    return files


def read_image(path: Path) -> np.ndarray:
    """An 8-bit grey image; CalibrationInputError if it cannot be read."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise CalibrationInputError(f"cannot read image {path}")
    return image


def paired_files(rs_dir: str | Path, gs_dir: str | Path) -> list[tuple[str, Path, Path]]:
    """(name, RS file, GS file) for file names present in both folders; all must pair."""
    rs_files = {p.name: p for p in image_files(rs_dir)}
    gs_files = {p.name: p for p in image_files(gs_dir)}
    only_rs = sorted(set(rs_files) - set(gs_files))
    only_gs = sorted(set(gs_files) - set(rs_files))
    if only_rs or only_gs:
        parts = [
            f"{len(names)} in {folder} without a same-named image in {other} "
            f"({', '.join(names[:4])}{' ...' if len(names) > 4 else ''})"
            for names, folder, other in ((only_rs, rs_dir, gs_dir), (only_gs, gs_dir, rs_dir))
            if names
        ]
        raise CalibrationInputError(
            "RS and GS images do not pair: "
            + "; ".join(parts)
            + ". Name the two images of each board pose the same in both folders"
        )
    return [(name, rs_files[name], gs_files[name]) for name in sorted(rs_files)]
