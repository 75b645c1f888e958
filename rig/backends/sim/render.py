"""Render RS and GS frames of a :class:`~rig.backends.sim.scene.Scene` along a trajectory.

Timing follows docs/timing-model.md, Anchor formula, all in MCU microseconds:

- GS: the whole frame is exposed over ``[t_start_us, t_start_us + exposure_us]`` and
  rendered at the rig pose at mid-exposure; with ``n_subframes > 1`` it is the mean of
  ``n`` renders at the centres of ``n`` equal slices of the exposure (motion blur).
- RS: sensor row ``r`` (0 = first read out) is exposed over
  ``[t_first_row_start_us + r * line_time_us, ... + exposure_us]`` and rendered at the rig
  pose at its mid-exposure ``m_rs(r)``. ``bottom_up`` readout puts sensor row ``r`` on image
  row ``H - 1 - r``.
- The LED is integrated exactly over each row's (or sub-frame's) exposure window.

A :class:`Camera` holds the ray tables (distortion inverted to convergence), rotated
into the rig frame once; a frame's geometry is :mod:`rig.backends.sim.raster` (planes
evaluated at coarse columns, exact at every pixel where that could miss something) and its
texture one ``cv2.remap`` of the uint8 atlas. Output is uint8, RGB for colour cameras;
intensity 1.0 is 255 DN; noise is additive Gaussian (rounded to whole DN), a window of a
pre-drawn bank chosen by the camera seed and the frame time, so the same call always gives
the same image.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from calibration.timing_model import ReadoutDirection
from rig.backends.sim.optics import BeamSplitter, Intrinsics, pixel_rays
from rig.backends.sim.rays import COARSE_STEP_PX, RayGrid, coarse_columns
from rig.backends.sim.scene import Scene
from rig.backends.sim.trajectory import Trajectory
from strictdata import from_dict as config_from_dict

FULL_SCALE_DN = 255.0


@dataclass(frozen=True)
class CameraConfig:
    """One simulated camera. ``beam_splitter`` None = the RS camera, whose frame is the rig's."""

    intrinsics: Intrinsics = Intrinsics()
    colour: bool = True
    noise_sigma_dn: float = 2.0
    seed: int = 0
    beam_splitter: BeamSplitter | None = None

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CameraConfig:
        """Parse a plain dict; unknown keys are an error."""
        return config_from_dict(cls, d, cls.__name__)


RS_CAMERA_DEFAULT = CameraConfig()
GS_CAMERA_DEFAULT = CameraConfig(
    intrinsics=Intrinsics(
        fx_px=512.0, fy_px=511.0, cx_px=322.0, cy_px=197.5, dist=(-0.09, 0.03, -2e-4, 5e-4, 0.0)
    ),
    colour=False,
    seed=1,
    beam_splitter=BeamSplitter(),
)


class Camera:
    """A camera ready to render: config, K, distortion and its rig-frame :class:`RayGrid`."""

    def __init__(self, config: CameraConfig) -> None:
        self.config = config
        intr = config.intrinsics
        self.width_px, self.height_px = intr.width_px, intr.height_px
        self.K = intr.K
        self.dist = intr.dist_coeffs
        splitter = config.beam_splitter
        self.cam_from_rig = np.eye(3) if splitter is None else splitter.cam_from_rig()
        self.centre_in_rig_m = np.zeros(3) if splitter is None else splitter.centre_in_rig_m()
        rays_cam = pixel_rays(self.K, self.dist, self.width_px, self.height_px)
        step = COARSE_STEP_PX
        columns = coarse_columns(self.width_px, step)
        coarse_cam = pixel_rays(self.K, self.dist, self.width_px, self.height_px, columns=columns)
        self.grid = RayGrid.from_camera_rays(
            rays_cam, coarse_cam, step, self.cam_from_rig, self.K, self.dist
        )
        channels = 1 if not config.colour else 3
        self.noise = NoiseBank(
            config.seed, config.noise_sigma_dn, self.height_px, self.width_px, channels
        )

    @classmethod
    def from_config(cls, cfg: CameraConfig | Mapping[str, Any]) -> Camera:
        """Build from a :class:`CameraConfig` or a plain dict of its keys."""
        return cls(cfg if isinstance(cfg, CameraConfig) else CameraConfig.from_dict(cfg))

    def poses_at(self, trajectory: Trajectory, t_us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rig-to-world rotations (N, 3, 3) and this camera's centre in world (N, 3) at t_us."""
        r_wc, c_w = trajectory.pose_at(t_us)
        return r_wc, c_w + r_wc @ self.centre_in_rig_m


def rs_row_exposure_start_us(
    height_px: int,
    t_first_row_start_us: float,
    line_time_us: float,
    readout_direction: ReadoutDirection | str,
) -> np.ndarray:
    """Exposure start (H,) of each IMAGE row of an RS frame (docs/timing-model.md)."""
    sensor_start_us = t_first_row_start_us + np.arange(height_px) * float(line_time_us)
    if ReadoutDirection(readout_direction) is ReadoutDirection.BOTTOM_UP:
        return sensor_start_us[::-1].copy()
    return sensor_start_us


def rs_row_times_us(
    height_px: int,
    t_first_row_start_us: float,
    line_time_us: float,
    exposure_us: float,
    readout_direction: ReadoutDirection | str,
) -> np.ndarray:
    """Mid-exposure time (H,) of each IMAGE row of an RS frame."""
    start_us = rs_row_exposure_start_us(
        height_px, t_first_row_start_us, line_time_us, readout_direction
    )
    return start_us + 0.5 * exposure_us


def render_gs(
    scene: Scene,
    trajectory: Trajectory,
    cam: Camera,
    t_start_us: float,
    exposure_us: float,
    n_subframes: int = 1,
    signal_scale: float = 1.0,
) -> np.ndarray:
    """Global-shutter frame exposed over ``[t_start_us, t_start_us + exposure_us]``, uint8.

    ``signal_scale`` multiplies the light before the noise (exposure and gain against those
    the scene is lit for), saturating at 255.
    """
    if exposure_us <= 0 or n_subframes < 1:
        raise ValueError("render_gs needs exposure_us > 0 and n_subframes >= 1")
    edges_us = t_start_us + exposure_us * np.arange(n_subframes + 1) / n_subframes
    mid_us = 0.5 * (edges_us[:-1] + edges_us[1:])
    r_wc, origin_w = cam.poses_at(trajectory, mid_us)
    led_fraction = scene.led_on_fraction(edges_us[:-1], edges_us[1:])
    mono = not cam.config.colour
    dither = cam.noise.dither(t_start_us)
    if n_subframes == 1:
        image = scene.render_rows(r_wc, origin_w, cam.grid, led_fraction, mono, dither)
        return cam.noise.add(_scaled(image, signal_scale), t_start_us)
    total = np.zeros(cam.grid.shape + (() if mono else (3,)), dtype=np.float32)
    for i in range(n_subframes):
        image = scene.render_rows(
            r_wc[i : i + 1], origin_w[i : i + 1], cam.grid, led_fraction[i : i + 1], mono, dither
        )
        total += image
    image = np.rint(total / n_subframes).astype(np.uint8)
    return cam.noise.add(_scaled(image, signal_scale), t_start_us)


def render_rs(
    scene: Scene,
    trajectory: Trajectory,
    cam: Camera,
    t_first_row_start_us: float,
    line_time_us: float,
    exposure_us: float,
    readout_direction: ReadoutDirection | str = ReadoutDirection.TOP_DOWN,
    signal_scale: float = 1.0,
) -> np.ndarray:
    """Rolling-shutter frame, each row at its own mid-exposure pose, uint8 (``signal_scale``
    as for :func:`render_gs`)."""
    if exposure_us <= 0:
        raise ValueError("render_rs needs exposure_us > 0")
    start_us = rs_row_exposure_start_us(
        cam.height_px, t_first_row_start_us, line_time_us, readout_direction
    )
    r_wc, origin_w = cam.poses_at(trajectory, start_us + 0.5 * exposure_us)
    led_fraction = scene.led_on_fraction(start_us, start_us + exposure_us)
    dither = cam.noise.dither(t_first_row_start_us)
    mono = not cam.config.colour
    image = scene.render_rows(r_wc, origin_w, cam.grid, led_fraction, mono, dither)
    return cam.noise.add(_scaled(image, signal_scale), t_first_row_start_us)


def _scaled(image: np.ndarray, signal_scale: float) -> np.ndarray:
    """``image`` times ``signal_scale``, rounded and saturated (the image itself at 1)."""
    if signal_scale == 1.0:
        return image
    return cv2.convertScaleAbs(image, alpha=signal_scale)


class NoiseBank:
    """Additive Gaussian noise of ``sigma_dn``, rounded to whole DN, drawn once per camera.

    A frame takes a window of the bank at an offset that is a pure function of (seed,
    frame time); the noise is split into its positive and negative parts so that two
    saturating uint8 operations add it (as rounding the noisy intensity would saturate).
    """

    OFFSETS = 1 << 16  # distinct windows

    def __init__(self, seed: int, sigma_dn: float, height: int, width: int, channels: int) -> None:
        self.seed, self.sigma_dn = seed, sigma_dn
        self.shape = (height, width) if channels == 1 else (height, width, channels)
        self.size = height * width * channels
        if sigma_dn <= 0:
            return
        rng = np.random.default_rng(seed)
        noise = np.rint(rng.standard_normal(self.size + self.OFFSETS, dtype=np.float32) * sigma_dn)
        noise = np.clip(noise, -255, 255)
        self._positive = np.maximum(noise, 0).astype(np.uint8)
        self._negative = np.maximum(-noise, 0).astype(np.uint8)

    def _frame_state(self, frame_time_us: float) -> int:
        """A 32-bit state that is a pure function of (seed, frame time)."""
        time_key = int(np.float64(frame_time_us).view(np.uint64))
        return int(np.random.SeedSequence([self.seed, time_key]).generate_state(1)[0])

    def dither(self, frame_time_us: float) -> np.random.Generator | None:
        """The frame's generator for rounding fractional light (None without noise)."""
        if self.sigma_dn <= 0:
            return None
        return np.random.default_rng(self._frame_state(frame_time_us))

    def add(self, image: np.ndarray, frame_time_us: float) -> np.ndarray:
        """``image`` (uint8, this camera's shape) with the frame's noise, saturated."""
        if self.sigma_dn <= 0:
            return image
        offset = self._frame_state(frame_time_us) % self.OFFSETS
        window = slice(offset, offset + self.size)
        positive = self._positive[window].reshape(self.shape)
        negative = self._negative[window].reshape(self.shape)
        out = cv2.add(image, positive)
        return cv2.subtract(out, negative, dst=out)
