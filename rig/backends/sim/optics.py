"""Camera optics of the simulator: intrinsics, pixel rays, projection, and the beam splitter.

The lens model (pinhole + OpenCV radial-tangential distortion, pixel convention, the exact
inversion) is :mod:`calibration.distortion`, the one the registration maps use; so
``cv2.undistortPoints`` / ``cv2.initUndistortRectifyMap`` with the same K and coefficients
invert :func:`project`.

Beam splitter (docs/timing-model.md, "Registration through the mirror"): the GS camera
looks at the scene through a mirror.
It is modelled as a *virtual* camera whose frame is rotated from the RS (rig) frame by a
small rotation ``R_s`` and whose centre sits at ``baseline_m`` in the RS frame, followed by
the reflection ``M = diag(-1, 1, 1)`` into the GS sensor's own (physical) frame, in which
its own intrinsics and distortion apply. A rig-frame point ``X`` is at
``A @ (X - b)`` in the GS camera frame, with ``A = M @ R_s.T`` (det -1). Undistorted GS
pixels map to undistorted RS pixels by ``H = K_rs @ A.T @ inv(K_gs)``, exact when the
baseline is zero; the left-right flip makes the upper-left 2x2 determinant negative.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from calibration.distortion import distort_normalised, normalised_to_pixels, undistort_to_normalised
from calibration.model import CENTRE_PX, FOCAL_PX, IMAGE_PX
from strictdata import from_dict as config_from_dict
from strictdata import limited

MIRROR_X = np.diag([-1.0, 1.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """Resolution, pinhole parameters (pixels) and distortion ``(k1, k2, p1, p2, k3)``."""

    width_px: int = limited(640, **IMAGE_PX)
    height_px: int = limited(400, **IMAGE_PX)
    fx_px: float = limited(500.0, **FOCAL_PX)
    fy_px: float = limited(500.0, **FOCAL_PX)
    cx_px: float = limited(319.5, **CENTRE_PX)
    cy_px: float = limited(199.5, **CENTRE_PX)
    dist: tuple[float, float, float, float, float] = (-0.12, 0.05, 4e-4, -3e-4, 0.0)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Intrinsics:
        """Parse a plain dict; unknown keys are an error."""
        return config_from_dict(cls, d, cls.__name__)

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix."""
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    @property
    def dist_coeffs(self) -> np.ndarray:
        """Distortion coefficients as a (5,) float64 array, OpenCV order."""
        return np.asarray(self.dist, dtype=np.float64)


@dataclass(frozen=True)
class BeamSplitter:
    """Pose of the GS camera relative to the RS camera through the beam splitter.

    ``rotation_deg`` is a rotation vector (degrees, RS axes) of the virtual GS camera,
    ``baseline_m`` its optical centre in the RS frame, ``mirrored`` the reflection.
    """

    rotation_deg: tuple[float, float, float] = limited((0.3, -0.4, 0.6), low=-180.0, high=180.0,
                                                       unit="deg")  # fmt: skip
    baseline_m: tuple[float, float, float] = limited((0.0, 0.0, 0.0), low=-1.0, high=1.0, unit="m")
    mirrored: bool = True

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BeamSplitter:
        """Parse a plain dict; unknown keys are an error."""
        return config_from_dict(cls, d, cls.__name__)

    def cam_from_rig(self) -> np.ndarray:
        """``A``: 3x3 orthogonal map from rig-frame directions to GS camera frame."""
        rot, _ = cv2.Rodrigues(np.deg2rad(np.asarray(self.rotation_deg, dtype=np.float64)))
        return (MIRROR_X if self.mirrored else np.eye(3)) @ rot.T

    def centre_in_rig_m(self) -> np.ndarray:
        """GS (virtual) optical centre in the rig frame, metres."""
        return np.asarray(self.baseline_m, dtype=np.float64)


def true_homography_gs_to_rs(
    k_rs: np.ndarray, k_gs: np.ndarray, splitter: BeamSplitter
) -> np.ndarray:
    """3x3 homography from undistorted GS pixels to undistorted RS pixels (H[2, 2] = 1).

    Exact for zero baseline; otherwise exact only for points at infinity.
    """
    h = np.asarray(k_rs) @ splitter.cam_from_rig().T @ np.linalg.inv(np.asarray(k_gs))
    return h / h[2, 2]


def pixel_rays(
    k: np.ndarray,
    dist: np.ndarray,
    width: int,
    height: int,
    rows: np.ndarray | None = None,
    columns: np.ndarray | None = None,
) -> np.ndarray:
    """Unit ray directions (len(rows), len(columns), 3) in the camera frame for pixel centres.

    ``rows`` defaults to all ``height`` rows, ``columns`` to all ``width`` columns (they may
    lie past the image); distortion is inverted to convergence.
    """
    rows = np.arange(height) if rows is None else np.asarray(rows)
    columns = np.arange(width) if columns is None else np.asarray(columns)
    u, v = np.meshgrid(columns.astype(np.float64), rows.astype(np.float64))
    xy = undistort_to_normalised(k, dist, np.stack([u, v], axis=-1))
    rays = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def project(k: np.ndarray, dist: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """Distorted pixels (..., 2) of camera-frame points (..., 3) (same as cv2.projectPoints)."""
    points_cam = np.asarray(points_cam, dtype=np.float64)
    xy = points_cam[..., :2] / points_cam[..., 2:3]
    return normalised_to_pixels(k, distort_normalised(dist, xy))
