"""Procedural plane textures: multi-scale band-limited noise, edges, stripes, checkers.

Straight edges, stripes and checker patches on top of the noise make displacement
measurable everywhere; the final blur band-limits the texture so it samples without aliasing.
"""

from __future__ import annotations

import cv2
import numpy as np

BAND_LIMIT_SIGMA_TEXELS = 0.8


def octave_noise(rng: np.random.Generator, h: int, w: int, cell: int) -> np.ndarray:
    """Smooth noise (h, w) with feature size ~``cell`` texels (bicubic-upsampled white)."""
    gh, gw = h // cell + 4, w // cell + 4
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    up = cv2.resize(grid, (gw * cell, gh * cell), interpolation=cv2.INTER_CUBIC)
    return up[cell : cell + h, cell : cell + w]


def procedural_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Band-limited RGB texture (h, w, 3): multi-scale noise, edges, stripes, checkers."""
    lum = sum(octave_noise(rng, h, w, c) * c**0.3 for c in (3, 6, 12, 24, 48, 96))
    lum = 0.5 + 0.15 * (lum - lum.mean()) / lum.std()
    n_patches = max(3, h * w // 20000)
    for _ in range(n_patches):
        ph, pw = (max(2, int(rng.uniform(0.04, 0.2) * s)) for s in (h, w))
        y0, x0 = int(rng.integers(0, h - ph + 1)), int(rng.integers(0, w - pw + 1))
        yy, xx = np.mgrid[y0 : y0 + ph, x0 : x0 + pw].astype(np.float32)
        kind = rng.integers(3)
        period = rng.uniform(6.0, 24.0)
        if kind == 0:  # flat patch: straight edges
            pattern = np.full((ph, pw), rng.uniform(-0.2, 0.2), dtype=np.float32)
        elif kind == 1:  # stripes at a random angle
            angle = rng.uniform(0.0, np.pi)
            phase = (xx * np.cos(angle) + yy * np.sin(angle)) / period
            pattern = 0.18 * np.sign(np.sin(2.0 * np.pi * phase))
        else:  # checker
            pattern = 0.36 * ((np.floor(xx / period) + np.floor(yy / period)) % 2) - 0.18
        lum[y0 : y0 + ph, x0 : x0 + pw] += pattern
    chroma = np.stack([octave_noise(rng, h, w, 48) for _ in range(3)], axis=-1)
    tint = rng.uniform(0.7, 1.0, size=3).astype(np.float32)
    rgb = lum[..., None] * tint * (1.0 + 0.15 * chroma)
    rgb = cv2.GaussianBlur(rgb.astype(np.float32), (0, 0), BAND_LIMIT_SIGMA_TEXELS)
    return np.clip(rgb, 0.02, 0.98).astype(np.float32)
