"""The simulated LED: an emissive disc and how much of an exposure window it is on.

The LED emits ``on_level`` times the fraction of the exposure window it is on
(docs/timing-model.md, "Timing calibration with the LED"):
``overlap(window, on-intervals) / window length``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from rig.backends.sim.planes import Plane, Vec3, plane_axes
from strictdata import from_dict as config_from_dict


@dataclass(frozen=True)
class LedConfig:
    """An emissive disc; identity rotation = facing the rig at rest."""

    centre_m: Vec3 = (0.55, -0.45, 2.3)
    radius_m: float = 0.03
    rotation_deg: Vec3 = (0.0, 0.0, 0.0)
    off_level: float = 0.05
    on_level: float = 0.85  # added to off_level when on for the whole exposure
    on_intervals_us: tuple[tuple[float, float], ...] = ()

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LedConfig:
        """Parse a plain dict; unknown keys are an error."""
        return config_from_dict(cls, d, cls.__name__)


def led_plane(cfg: LedConfig) -> Plane:
    """The LED disc, textured with its off level."""
    return Plane(
        name="led",
        centre_m=np.asarray(cfg.centre_m, dtype=np.float64),
        axes=plane_axes(cfg.rotation_deg),
        half_size_m=(cfg.radius_m, cfg.radius_m),
        texture=np.full((4, 4, 3), cfg.off_level, dtype=np.float32),
        disc=True,
    )


def led_on_fraction(led: LedConfig | None, start_us: np.ndarray, end_us: np.ndarray) -> np.ndarray:
    """Fraction (N,) of each window ``[start_us, end_us]`` during which the LED is on."""
    start_us = np.atleast_1d(np.asarray(start_us, dtype=np.float64))
    end_us = np.atleast_1d(np.asarray(end_us, dtype=np.float64))
    if led is None or not led.on_intervals_us:
        return np.zeros(np.broadcast(start_us, end_us).shape)
    on = np.asarray(led.on_intervals_us, dtype=np.float64).reshape(-1, 2)
    lo = np.maximum(start_us[..., None], on[:, 0])
    hi = np.minimum(end_us[..., None], on[:, 1])
    overlap_us = np.clip(hi - lo, 0.0, None).sum(axis=-1)
    return overlap_us / (end_us - start_us)
