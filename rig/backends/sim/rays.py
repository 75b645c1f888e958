"""Rays through a camera's pixel grid, with the bounds that cull planes a pixel cannot see."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class RayGrid:
    """Rays through a pixel grid, with bounds that make plane culling exact.

    ``dirs`` (rows, 3, W) float32 are directions in the posed frame (what ``r_wc`` maps
    to world). ``cam_from_frame`` rotates them into the camera frame, where every ray
    has z > 0 and ``(x/z, y/z)`` are its undistorted normalized coordinates; the per-row
    and per-column min/max of those coordinates bound which pixels can see a plane.
    """

    dirs: np.ndarray
    cam_from_frame: np.ndarray
    row_bounds: np.ndarray  # (rows, 4): min x, max x, min y, max y (normalized)
    col_bounds: np.ndarray  # (W, 4)

    @classmethod
    def from_camera_rays(cls, rays_cam: np.ndarray, cam_from_frame: np.ndarray) -> RayGrid:
        """Grid from camera-frame rays (rows, W, 3) with z > 0 and the frame rotation."""
        if not np.all(rays_cam[..., 2] > 0):
            raise ValueError("RayGrid needs every ray in front of the camera (z > 0)")
        xy = rays_cam[..., :2] / rays_cam[..., 2:3]

        def bounds(axis: int) -> np.ndarray:
            lo, hi = xy.min(axis=axis), xy.max(axis=axis)
            return np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=1)

        frame_rays = rays_cam @ cam_from_frame  # cam_from_frame.T @ d, row-vector form
        return cls(
            dirs=np.ascontiguousarray(frame_rays.transpose(0, 2, 1), dtype=np.float32),
            cam_from_frame=np.asarray(cam_from_frame, dtype=np.float64),
            row_bounds=bounds(1),
            col_bounds=bounds(0),
        )

    def blocks_seeing(
        self, corners_w: np.ndarray, r_wc: np.ndarray, c_w: np.ndarray
    ) -> list[tuple[slice, slice] | None]:
        """Per convex polygon (P, 4, 3), the rows and columns of the pixels that can see it.

        In front of the camera a polygon's image is the hull of its corners' images, so a
        pixel whose normalized coordinates fall outside the corners' box at its row's pose
        cannot see it. None: no pixel can; a corner at or behind the camera plane: all.
        """
        n_polygons = corners_w.shape[0]
        to_cam = np.asarray(r_wc).reshape(-1, 3, 3) @ self.cam_from_frame.T  # (N, 3, 3)
        c_cam = np.asarray(c_w).reshape(-1, 1, 3) @ to_cam  # (N, 1, 3)
        cam = (corners_w.reshape(-1, 3) @ to_cam - c_cam).reshape(-1, n_polygons, 4, 3)
        n_rows, width = self.dirs.shape[0], self.dirs.shape[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = cam[..., 0] / cam[..., 2], cam[..., 1] / cam[..., 2]
        box = np.stack([x.min(-1), x.max(-1), y.min(-1), y.max(-1)], axis=-1)  # (N, P, 4)
        box = np.broadcast_to(box, (n_rows,) + box.shape[1:])
        behind = np.any(cam[..., 2] <= 1e-9, axis=(0, 2))  # (P,)
        row_ok = boxes_overlap(self.row_bounds[:, None], box)  # (rows, P)
        blocks: list[tuple[slice, slice] | None] = []
        for i in range(n_polygons):
            if behind[i]:
                blocks.append((slice(0, n_rows), slice(0, width)))
                continue
            rows = np.flatnonzero(row_ok[:, i])
            if rows.size == 0:
                blocks.append(None)
                continue
            seen = box[rows, i]
            union = np.array(
                [seen[:, 0].min(), seen[:, 1].max(), seen[:, 2].min(), seen[:, 3].max()]
            )
            cols = np.flatnonzero(boxes_overlap(self.col_bounds, union))
            if cols.size == 0:
                blocks.append(None)
                continue
            blocks.append((slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)))
        return blocks


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Overlap of boxes (..., 4) = (min x, max x, min y, max y), broadcasting."""
    return (
        (a[..., 1] >= b[..., 0])
        & (a[..., 0] <= b[..., 1])
        & (a[..., 3] >= b[..., 2])
        & (a[..., 2] <= b[..., 3])
    )
