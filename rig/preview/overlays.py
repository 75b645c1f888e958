"""Overlays that show how well the registered GS image lies on the RS image."""

from __future__ import annotations

import cv2
import numpy as np

CHECKER_TILE_PX = 25


def false_colour(rs_luma: np.ndarray, gs_luma: np.ndarray) -> np.ndarray:
    """RGB with RS in magenta and GS in green: grey where aligned, colour fringes where not."""
    return np.dstack([rs_luma, gs_luma, rs_luma])


def checkerboard(rs_luma: np.ndarray, gs_luma: np.ndarray, tile_px: int = CHECKER_TILE_PX):
    """Alternating tiles of RS and GS: edges break at tile borders where misaligned."""
    rows, cols = np.indices(rs_luma.shape) // tile_px
    return np.where((rows + cols) % 2 == 0, rs_luma, gs_luma)


def edge_overlay(rs_luma: np.ndarray, gs_luma: np.ndarray) -> np.ndarray:
    """RS edges in red and GS edges in cyan over a dimmed RS image (white where both agree)."""
    rs_edges = cv2.Canny(rs_luma, 60, 150) > 0
    gs_edges = cv2.Canny(gs_luma, 60, 150) > 0
    out = np.repeat((rs_luma // 3)[..., None], 3, axis=2)
    out[rs_edges] = (255, 40, 40)
    out[gs_edges] = (40, 220, 255)
    out[rs_edges & gs_edges] = (255, 255, 255)
    return out
