"""Rotation matrices and rotation vectors (axis times angle, radians), many at a time."""

from __future__ import annotations

import numpy as np


def rotation_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) from rotation vectors (N, 3) in radians (Rodrigues).

    Uses sinc forms, so it is exact and smooth through zero angle.
    """
    rotvec = np.asarray(rotvec, dtype=np.float64).reshape(-1, 3)
    theta = np.linalg.norm(rotvec, axis=1)
    a = np.sinc(theta / np.pi)  # sin(theta) / theta
    b = 0.5 * np.sinc(theta / (2.0 * np.pi)) ** 2  # (1 - cos(theta)) / theta^2
    x, y, z = rotvec.T
    zero = np.zeros_like(x)
    skew = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=1).reshape(-1, 3, 3)
    return np.eye(3) + a[:, None, None] * skew + b[:, None, None] * (skew @ skew)


def rotvec_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3) in radians of rotation matrices (N, 3, 3) with angles below pi."""
    r = np.asarray(rotation, dtype=np.float64).reshape(-1, 3, 3)
    trace = np.trace(r, axis1=1, axis2=2)
    angle = np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))
    skew = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], 1)
    scale = np.where(angle < 1e-8, 0.5, angle / (2.0 * np.sin(np.maximum(angle, 1e-8))))
    return skew * scale[:, None]


def rotation_angle_deg(rotation: np.ndarray) -> np.ndarray:
    """The angle (N,) in degrees of each rotation matrix (N, 3, 3)."""
    return np.rad2deg(np.linalg.norm(rotvec_from_rotation(rotation), axis=1))


def best_rotation(targets: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """The rotation ``R`` (3, 3) minimising the sum of ``|target - R @ source|^2`` over
    matched vectors (N, 3) (Kabsch, orthogonal Procrustes)."""
    u, _, vt = np.linalg.svd(np.asarray(targets).T @ np.asarray(sources))
    handedness = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    return u @ handedness @ vt
