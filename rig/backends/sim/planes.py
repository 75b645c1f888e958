"""A plane of the simulated world: a textured rectangle (or disc) with its own axes.

A plane with half sizes ``(hu, hv)`` spans local coordinates ``[-1, 1]^2``; its texture has
u along columns and v along rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, eq=False)
class Plane:
    """A textured rectangle (or disc) in the world; ``axes`` columns are u, v, normal."""

    name: str
    centre_m: np.ndarray
    axes: np.ndarray
    half_size_m: tuple[float, float]
    texture: np.ndarray  # (h, w, 3) float32 RGB in [0, 1]; u along columns, v along rows
    disc: bool = False

    def outline_m(self, points: int = 32) -> np.ndarray:
        """World points (points, 3) around the outline, in order: the rectangle's edges cut
        evenly (``points`` a multiple of 4), or a polygon around the disc (circumscribed)."""
        hu, hv = self.half_size_m
        if self.disc:
            angle = 2 * np.pi * (np.arange(points) + 0.5) / points
            scale = 1.0 / np.cos(np.pi / points)  # the polygon holds the disc
            local = np.stack([hu * np.cos(angle), hv * np.sin(angle)], axis=-1) * scale
            return self.centre_m + local @ self.axes[:, :2].T
        corners = self.corners_m()
        t = (np.arange(points // 4) / (points // 4))[:, None, None]
        edges = corners[None] + t * (np.roll(corners, -1, axis=0) - corners)[None]
        return np.swapaxes(edges, 0, 1).reshape(-1, 3)

    def corners_m(self) -> np.ndarray:
        """World corners (4, 3) of the rectangle (of the disc's bounding square)."""
        hu, hv = self.half_size_m
        signs = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
        return self.centre_m + (signs * (hu, hv)) @ self.axes[:, :2].T


def plane_axes(rotation_deg: Sequence[float], base: np.ndarray | None = None) -> np.ndarray:
    """Columns u, v, normal of a plane: ``base`` axes (default x, y, z) rotated."""
    rot, _ = cv2.Rodrigues(np.deg2rad(np.asarray(rotation_deg, dtype=np.float64)))
    return rot @ (np.eye(3) if base is None else base)
