"""How well each camera is exposed: its luma histogram and the shares clipped at either end.

Measured on the frames as the cameras deliver them (not registered: the registration's
empty border would count as dark), with the QA's own clipping levels
(``capture_sessions.qa.session``), so what the preview shows while exposure and gain are
adjusted (``rig camera set``) is what ``rig qa`` later flags as saturated or underexposed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capture_sessions.qa.session import DARK_LEVEL, SATURATED_LEVEL
from rig.preview.metrics import luma

HISTOGRAM_BINS = 64  # of 4 grey levels each


@dataclass(frozen=True)
class ExposureStats:
    """One frame's luma histogram and clipped shares (0..1)."""

    histogram: np.ndarray  # (HISTOGRAM_BINS,) pixel counts
    saturated_share: float  # at or above SATURATED_LEVEL
    dark_share: float  # at or below DARK_LEVEL


def exposure_stats(image: np.ndarray) -> ExposureStats:
    """The histogram and clipped shares of a mono or RGB uint8 frame."""
    grey = luma(image)
    counts = np.bincount(grey.ravel(), minlength=256)
    total = float(grey.size)
    return ExposureStats(
        histogram=counts.reshape(HISTOGRAM_BINS, -1).sum(axis=1),
        saturated_share=float(counts[SATURATED_LEVEL:].sum()) / total,
        dark_share=float(counts[: DARK_LEVEL + 1].sum()) / total,
    )
