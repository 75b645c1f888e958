"""Rays through a camera's pixel grid and its coarse columns, with the bounds that cull planes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.distortion import distort_normalised, normalised_to_pixels

COARSE_STEP_PX = 8  # columns between the samples at which every plane is evaluated


def coarse_columns(width: int, step: int) -> np.ndarray:
    """Column positions of the coarse samples: ``j * step - (step + 1) / 2``, j = 0..C-1.

    They sit where ``cv2.resize`` by ``step`` puts its source samples once the first
    ``step`` output columns are dropped (:func:`rig.backends.sim.raster.rasterise`), and
    reach past both image edges. Span ``j`` (between samples ``j`` and ``j + 1``) holds
    the ``step`` pixels ``j * step - step / 2 .. j * step + step / 2 - 1``.
    """
    count = int(np.ceil((width - 1 + step + 0.5) / step + 0.5))
    return np.arange(count) * step - (step + 1) / 2


@dataclass(frozen=True, eq=False)
class RayGrid:
    """Rays through a pixel grid, at every pixel and at every ``coarse_step_px``-th column.

    ``dirs`` (rows, 3, W) float32 are directions in the posed frame (what ``r_wc`` maps
    to world); ``coarse_dirs`` (rows, 3, C) the same at the columns :func:`coarse_columns`
    (between pixels, from before the first to past the last). ``cam_from_frame`` rotates
    them into the camera frame, where every ray has z > 0 and ``(x/z, y/z)`` are its
    undistorted normalized coordinates; the per-row and per-column min/max of those
    coordinates bound which pixels can see a plane. ``dirs_by_pixel`` (rows * W, 3) holds
    ``dirs`` pixel by pixel, row-major, for gathering.
    ``k`` and ``dist`` project camera-frame points to pixels (polygon corners, for culling).
    """

    dirs: np.ndarray
    dirs_by_pixel: np.ndarray
    coarse_dirs: np.ndarray
    coarse_step_px: int
    cam_from_frame: np.ndarray
    k: np.ndarray
    dist: np.ndarray
    row_bounds: np.ndarray  # (rows, 4): min x, max x, min y, max y (normalized)
    col_bounds: np.ndarray  # (W, 4)

    @classmethod
    def from_camera_rays(
        cls,
        rays_cam: np.ndarray,
        coarse_rays_cam: np.ndarray,
        coarse_step_px: int,
        cam_from_frame: np.ndarray,
        k: np.ndarray,
        dist: np.ndarray,
    ) -> RayGrid:
        """Grid from camera-frame rays (rows, W, 3) and (rows, C, 3), z > 0, and the rotation."""
        if not (np.all(rays_cam[..., 2] > 0) and np.all(coarse_rays_cam[..., 2] > 0)):
            raise ValueError("RayGrid needs every ray in front of the camera (z > 0)")
        width = rays_cam.shape[1]
        if coarse_rays_cam.shape[1] != coarse_columns(width, coarse_step_px).size:
            raise ValueError("coarse rays must be at coarse_columns(width, coarse_step_px)")
        xy = rays_cam[..., :2] / rays_cam[..., 2:3]

        def bounds(axis: int) -> np.ndarray:
            lo, hi = xy.min(axis=axis), xy.max(axis=axis)
            return np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=1)

        def posed(rays: np.ndarray) -> np.ndarray:
            frame_rays = rays @ cam_from_frame  # cam_from_frame.T @ d, row-vector form
            return np.ascontiguousarray(frame_rays.transpose(0, 2, 1), dtype=np.float32)

        dirs = posed(rays_cam)
        return cls(
            dirs=dirs,
            dirs_by_pixel=np.ascontiguousarray(dirs.transpose(0, 2, 1).reshape(-1, 3)),
            coarse_dirs=posed(coarse_rays_cam),
            coarse_step_px=coarse_step_px,
            cam_from_frame=np.asarray(cam_from_frame, dtype=np.float64),
            k=np.asarray(k, dtype=np.float64),
            dist=np.asarray(dist, dtype=np.float64),
            row_bounds=bounds(1),
            col_bounds=bounds(0),
        )

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, W) of the pixel grid."""
        return self.dirs.shape[0], self.dirs.shape[2]

    def corners_in_camera(
        self, corners_w: np.ndarray, r_wc: np.ndarray, c_w: np.ndarray
    ) -> np.ndarray:
        """Camera-frame positions (N, P, K, 3) of polygon points (P, K, 3) at N poses."""
        n_polygons, n_points = corners_w.shape[:2]
        to_cam = np.asarray(r_wc).reshape(-1, 3, 3) @ self.cam_from_frame.T  # (N, 3, 3)
        c_cam = np.asarray(c_w).reshape(-1, 1, 3) @ to_cam  # (N, 1, 3)
        return (corners_w.reshape(-1, 3) @ to_cam - c_cam).reshape(-1, n_polygons, n_points, 3)

    def corner_pixels(self, corners_cam: np.ndarray) -> np.ndarray:
        """Distorted pixels (..., 2) of corners (..., 3) in front of the camera; nan behind."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            z = np.where(corners_cam[..., 2:3] > 1e-9, corners_cam[..., 2:3], np.nan)
            xy = np.clip(corners_cam[..., :2] / z, -1e3, 1e3)
            return normalised_to_pixels(self.k, distort_normalised(self.dist, xy))

    def blocks_seeing(
        self, points_cam: np.ndarray, pose_rows: np.ndarray
    ) -> list[tuple[slice, slice] | None]:
        """Per convex polygon, the rows and columns of the pixels that can see it.

        ``points_cam`` (M, P, K, 3) from :meth:`corners_in_camera`: the polygons' outline
        points at the poses of rows ``pose_rows`` (M,), increasing (M = 1: one pose for all
        rows). In front of the camera a polygon's image is the hull of its points' images,
        so a pixel whose normalized coordinates fall outside the points' box cannot see it.
        A row between two of those rows takes the union of their boxes (the motion between
        them is smooth), and every box is one pixel wider. None: no pixel can see the
        polygon; a point at or behind the camera plane: all can.
        """
        cam = points_cam
        n_rows, width = self.shape
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = cam[..., 0] / cam[..., 2], cam[..., 1] / cam[..., 2]
        box = np.stack([x.min(-1), x.max(-1), y.min(-1), y.max(-1)], axis=-1)  # (M, P, 4)
        is_min = np.array([True, False, True, False])
        if box.shape[0] > 1:  # each row: the union of the boxes at the poses around it
            between = np.searchsorted(pose_rows, np.arange(n_rows), "right") - 1
            between = np.clip(between, 0, box.shape[0] - 2)
            before, after = box[between], box[between + 1]
            box = np.where(is_min, np.minimum(before, after), np.maximum(before, after))
        box = box + np.where(is_min, -1.0, 1.0) / np.diag(self.k)[[0, 0, 1, 1]]  # one pixel
        row_ok = boxes_overlap(self.row_bounds[:, None], box)  # (rows, P)
        # Each polygon's box over the rows that can see it, against the columns' bounds.
        box = np.broadcast_to(box, row_ok.shape + (4,))
        union = np.stack(
            [
                np.where(row_ok, box[..., 0], np.inf).min(0),
                np.where(row_ok, box[..., 1], -np.inf).max(0),
                np.where(row_ok, box[..., 2], np.inf).min(0),
                np.where(row_ok, box[..., 3], -np.inf).max(0),
            ],
            axis=-1,
        )  # (P, 4)
        col_ok = boxes_overlap(self.col_bounds[:, None], union)  # (W, P)
        behind = np.any(cam[..., 2] <= 1e-9, axis=(0, 2))  # (P,)
        rows, cols = _first_and_end(row_ok), _first_and_end(col_ok)
        blocks: list[tuple[slice, slice] | None] = []
        for i in range(cam.shape[1]):
            if behind[i]:
                blocks.append((slice(0, n_rows), slice(0, width)))
            elif rows[i] is None or cols[i] is None:
                blocks.append(None)
            else:
                blocks.append((rows[i], cols[i]))
        return blocks


def _first_and_end(ok: np.ndarray) -> list[slice | None]:
    """Per column of ``ok`` (n, P), the slice from its first to its last True (None: none)."""
    any_ok = ok.any(0)
    first = ok.argmax(0)
    end = ok.shape[0] - ok[::-1].argmax(0)
    pairs = zip(first.tolist(), end.tolist(), any_ok.tolist(), strict=True)
    return [slice(a, b) if hit else None for a, b, hit in pairs]


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Overlap of boxes (..., 4) = (min x, max x, min y, max y), broadcasting."""
    return (
        (a[..., 1] >= b[..., 0])
        & (a[..., 0] <= b[..., 1])
        & (a[..., 3] >= b[..., 2])
        & (a[..., 2] <= b[..., 3])
    )
