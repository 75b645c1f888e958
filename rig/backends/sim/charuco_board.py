"""The simulated ChArUco board: its config, OpenCV board, textured plane and corner positions."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from rig.backends.sim.planes import Plane, Vec3, plane_axes
from strictdata import from_dict as config_from_dict

BOARD_BLUR_SIGMA_TEXELS = 1.0  # ~half an image pixel at the default board distance


@dataclass(frozen=True)
class CharucoConfig:
    """A ChArUco board on its own plane; rotation identity = board x right, y down."""

    squares: tuple[int, int] = (11, 8)  # (columns, rows)
    square_m: float = 0.06
    marker_m: float = 0.045
    dictionary: str = "DICT_5X5_100"
    centre_m: Vec3 = (-0.15, 0.0, 1.2)
    rotation_deg: Vec3 = (0.0, 0.0, 0.0)  # rotation vector, board-to-world
    texels_per_square: int = 48  # 24 leaves 5x5 markers undecodable at 640 px
    margin_squares: float = 0.5

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CharucoConfig:
        """Parse a plain dict; unknown keys are an error."""
        return config_from_dict(cls, d, cls.__name__)


def charuco_board(cfg: CharucoConfig) -> cv2.aruco.CharucoBoard:
    """OpenCV ChArUco board from its config."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, cfg.dictionary))
    return cv2.aruco.CharucoBoard(tuple(cfg.squares), cfg.square_m, cfg.marker_m, dictionary)


def charuco_plane(cfg: CharucoConfig) -> Plane:
    """The board plane: ``generateImage`` texture with a white margin."""
    cols, rows = cfg.squares
    tps = cfg.texels_per_square
    margin_px = round(cfg.margin_squares * tps)
    size_px = (cols * tps + 2 * margin_px, rows * tps + 2 * margin_px)
    image = charuco_board(cfg).generateImage(size_px, marginSize=margin_px)
    gray = cv2.GaussianBlur(image.astype(np.float32) / 255.0, (0, 0), BOARD_BLUR_SIGMA_TEXELS)
    texture = np.repeat((0.05 + 0.9 * gray)[..., None], 3, axis=2)
    metres_per_texel = cfg.square_m / tps
    return Plane(
        name="charuco",
        centre_m=np.asarray(cfg.centre_m, dtype=np.float64),
        axes=plane_axes(cfg.rotation_deg),
        half_size_m=(0.5 * size_px[0] * metres_per_texel, 0.5 * size_px[1] * metres_per_texel),
        texture=texture.astype(np.float32),
    )


def charuco_corners_world(cfg: CharucoConfig, plane: Plane) -> np.ndarray:
    """World positions (K, 3) m of the board's chessboard corners, in corner-id order."""
    cols, rows = cfg.squares
    local = charuco_board(cfg).getChessboardCorners()[:, :2].astype(np.float64)
    local -= 0.5 * cfg.square_m * np.array([cols, rows])
    return plane.centre_m + local @ plane.axes[:, :2].T
