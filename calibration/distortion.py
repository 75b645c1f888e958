"""The lens model: pinhole + OpenCV radial-tangential distortion, forwards and inverted.

Three coordinate kinds, each array (..., 2):

- *normalised*: ``(x / z, y / z)`` of a camera-frame point (no units);
- *undistorted pixels*: normalised coordinates through the camera matrix ``K`` (what an
  ideal pinhole camera would see);
- *raw pixels*: the distorted normalised coordinates through ``K`` (what the sensor delivers).

Pixel convention: OpenCV's, pixel (u, v) = (column, row) has its centre at integer
coordinates. Distortion coefficients are ``(k1, k2, p1, p2, k3)`` in OpenCV's order (fewer
are padded with zeros), so ``cv2.projectPoints`` and ``cv2.undistortPoints`` with the same
``K`` and coefficients agree with these functions. The inversion is Newton's method run to
convergence (below 1e-8 px for any focal length under 1e4 px), not a fixed iteration count.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

UNDISTORT_TOL = 1e-12  # normalised units: below 1e-8 px for any focal length < 1e4 px
UNDISTORT_MAX_ITER = 50


def _coefficients(dist: Sequence[float] | np.ndarray) -> tuple[float, float, float, float, float]:
    """``(k1, k2, p1, p2, k3)`` from up to five coefficients (missing ones are zero)."""
    values = [float(v) for v in np.asarray(dist, dtype=np.float64).reshape(-1)]
    if len(values) > 5:
        raise ValueError(f"the lens model has 5 coefficients (k1, k2, p1, p2, k3), got {values}")
    k1, k2, p1, p2, k3 = values + [0.0] * (5 - len(values))
    return k1, k2, p1, p2, k3


def pixels_to_normalised(camera_matrix: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Normalised coordinates (..., 2) of pixels (..., 2) through the pinhole ``K`` alone."""
    k = np.asarray(camera_matrix, dtype=np.float64)
    pixels = np.asarray(pixels, dtype=np.float64)
    x = (pixels[..., 0] - k[0, 2]) / k[0, 0]
    y = (pixels[..., 1] - k[1, 2]) / k[1, 1]
    return np.stack([x, y], axis=-1)


def normalised_to_pixels(camera_matrix: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) of normalised coordinates (..., 2) through the pinhole ``K`` alone."""
    k = np.asarray(camera_matrix, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([k[0, 0] * xy[..., 0] + k[0, 2], k[1, 1] * xy[..., 1] + k[1, 2]], axis=-1)


def distort_normalised(dist: Sequence[float] | np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Distorted normalised coordinates (..., 2) of undistorted normalised ones (..., 2)."""
    k1, k2, p1, p2, k3 = _coefficients(dist)
    xy = np.asarray(xy, dtype=np.float64)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def undistort_normalised(
    dist: Sequence[float] | np.ndarray, xy_distorted: np.ndarray
) -> np.ndarray:
    """Invert :func:`distort_normalised` (..., 2) by Newton iteration to convergence.

    Raises ``ValueError`` if some point does not converge (distortion not invertible there).
    """
    k1, k2, p1, p2, k3 = _coefficients(dist)
    target = np.asarray(xy_distorted, dtype=np.float64)
    xy = target.copy()
    for _ in range(UNDISTORT_MAX_ITER):
        residual = distort_normalised(dist, xy) - target
        if np.max(np.abs(residual), initial=0.0) < UNDISTORT_TOL:
            return xy
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        j_xx = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
        j_xy = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
        j_yy = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
        det = j_xx * j_yy - j_xy * j_xy
        step_x = (j_yy * residual[..., 0] - j_xy * residual[..., 1]) / det
        step_y = (j_xx * residual[..., 1] - j_xy * residual[..., 0]) / det
        xy = xy - np.stack([step_x, step_y], axis=-1)
    worst = np.max(np.abs(distort_normalised(dist, xy) - target))
    raise ValueError(f"distortion inversion did not converge (residual {worst:.3g})")


def undistort_to_normalised(
    camera_matrix: np.ndarray, dist: Sequence[float] | np.ndarray, raw_pixels: np.ndarray
) -> np.ndarray:
    """Undistorted normalised coordinates (..., 2) of raw pixels (..., 2)."""
    return undistort_normalised(dist, pixels_to_normalised(camera_matrix, raw_pixels))


def undistort_pixels(
    camera_matrix: np.ndarray, dist: Sequence[float] | np.ndarray, raw_pixels: np.ndarray
) -> np.ndarray:
    """Undistorted pixels (..., 2) of raw pixels (..., 2)."""
    return normalised_to_pixels(
        camera_matrix, undistort_to_normalised(camera_matrix, dist, raw_pixels)
    )


def distort_pixels(
    camera_matrix: np.ndarray, dist: Sequence[float] | np.ndarray, undistorted_pixels: np.ndarray
) -> np.ndarray:
    """Raw pixels (..., 2) of undistorted pixels (..., 2)."""
    xy = pixels_to_normalised(camera_matrix, undistorted_pixels)
    return normalised_to_pixels(camera_matrix, distort_normalised(dist, xy))
