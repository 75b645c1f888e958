"""The camera's rotation between two of its images, from corners tracked from one to the other.

Corners (Shi-Tomasi) of the first image are tracked into the second by pyramidal
Lucas-Kanade and back; a track that does not come back within ``ROUND_TRIP_PX`` is dropped.
The rotation comes from the essential matrix of the tracks (five points, USAC, on the
pinhole's normalised coordinates), which leaves the camera's translation out of it: a
hand-held camera moves as it turns, and a rotation-only fit (Kabsch of the tracks'
bearings) would take the parallax of near things for rotation. Of the essential matrix's
two rotations, the one nearer the rotation-only fit is kept. When the rotation alone
explains the tracks to ``PARALLAX_PX`` there is no translation to see, the essential matrix
is not defined, and the rotation-only fit is the answer. The images must be
undistorted pinhole views (a session's output images are: ``OutputCrop.camera_matrix``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.rotations import best_rotation

MAX_CORNERS = 600
CORNER_QUALITY = 0.01
CORNER_SPACING_PX = 7
TRACK_WINDOW_PX = 21
PYRAMID_LEVELS = 4
ROUND_TRIP_PX = 0.5
RANSAC_PX = 0.5  # inlier distance to the epipolar line, pixels
PARALLAX_PX = 0.25  # tracks the rotation alone explains this well: no translation to see
MIN_TRACKS = 30


@dataclass(frozen=True)
class FrameRotation:
    """The camera's attitude in the second image in its axes of the first (as a gyro's
    integral: a world direction ``d`` in the first camera's axes is ``rotation.T @ d`` in
    the second's), and how many tracks agreed on it."""

    rotation: np.ndarray  # (3, 3)
    tracks: int
    inliers: int
    parallax_px: float  # median track residual of the rotation alone: the translation's part


def frame_rotation(
    first: np.ndarray, second: np.ndarray, camera_matrix: np.ndarray
) -> FrameRotation | None:
    """The rotation between two uint8 grey images of one pinhole camera (3x3 K); None when
    fewer than ``MIN_TRACKS`` corners track between them (no texture, or too far apart)."""
    start, end = _tracks(first, second)
    if len(start) < MIN_TRACKS:
        return None
    inverse = np.linalg.inv(camera_matrix)
    rays_a = np.column_stack([start, np.ones(len(start))]) @ inverse.T
    rays_b = np.column_stack([end, np.ones(len(end))]) @ inverse.T
    essential, mask = cv2.findEssentialMat(
        rays_a[:, :2], rays_b[:, :2], np.eye(3), cv2.USAC_ACCURATE, 0.999,
        RANSAC_PX / camera_matrix[0, 0],
    )  # fmt: skip
    found = essential is not None and essential.shape == (3, 3)
    inliers = mask.ravel() > 0 if found else np.ones(len(start), dtype=bool)
    rotation_only = best_rotation(_unit(rays_a[inliers]), _unit(rays_b[inliers]))
    predicted = rays_a[inliers] @ rotation_only @ camera_matrix.T  # K R.T d, as rows
    parallax_px = float(
        np.median(np.linalg.norm(predicted[:, :2] / predicted[:, 2:] - end[inliers], axis=1))
    )
    if parallax_px <= PARALLAX_PX:  # the images show no translation: the rotation is all
        return FrameRotation(rotation_only, len(start), int(inliers.sum()), parallax_px)
    if not found:
        return None
    first_option, second_option, _ = cv2.decomposeEssentialMat(essential)
    # cv2 gives the point map x_b = R x_a: the attitude is its transpose
    candidates = (first_option.T, second_option.T)
    rotation = min(candidates, key=lambda r: float(np.abs(r - rotation_only).sum()))
    return FrameRotation(rotation, len(start), int(inliers.sum()), parallax_px)


def _unit(rays: np.ndarray) -> np.ndarray:
    """The rays (N, 3) scaled to unit length (bearings)."""
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _tracks(first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners of ``first`` (N, 2) and where they are in ``second``, tracked both ways."""
    corners = cv2.goodFeaturesToTrack(first, MAX_CORNERS, CORNER_QUALITY, CORNER_SPACING_PX)
    if corners is None:
        return np.zeros((0, 2)), np.zeros((0, 2))
    window = (TRACK_WINDOW_PX, TRACK_WINDOW_PX)
    ahead, found, _ = cv2.calcOpticalFlowPyrLK(first, second, corners, None, winSize=window,
                                               maxLevel=PYRAMID_LEVELS)  # fmt: skip
    back, returned, _ = cv2.calcOpticalFlowPyrLK(second, first, ahead, None, winSize=window,
                                                 maxLevel=PYRAMID_LEVELS)  # fmt: skip
    round_trip = np.linalg.norm((back - corners).reshape(-1, 2), axis=1)
    good = (found.ravel() == 1) & (returned.ravel() == 1) & (round_trip < ROUND_TRIP_PX)
    return corners.reshape(-1, 2)[good].astype(np.float64), ahead.reshape(-1, 2)[good].astype(
        np.float64
    )
