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

A :class:`Camera` holds the per-pixel ray table (distortion inverted to convergence),
rotated into the rig frame once, so a frame costs one small matmul per pose, the plane
z-buffer and one ``cv2.remap``. Output is uint8, RGB for colour cameras; intensity 1.0
is 255 DN; noise is additive Gaussian, seeded by the camera seed and the frame time, so
the same call always gives the same image.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from calibration.timing_model import ReadoutDirection
from rig.backends.sim.optics import BeamSplitter, Intrinsics, pixel_rays
from rig.backends.sim.rays import RayGrid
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
        self.grid = RayGrid.from_camera_rays(rays_cam, self.cam_from_rig)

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
) -> np.ndarray:
    """Global-shutter frame exposed over ``[t_start_us, t_start_us + exposure_us]``, uint8."""
    if exposure_us <= 0 or n_subframes < 1:
        raise ValueError("render_gs needs exposure_us > 0 and n_subframes >= 1")
    edges_us = t_start_us + exposure_us * np.arange(n_subframes + 1) / n_subframes
    mid_us = 0.5 * (edges_us[:-1] + edges_us[1:])
    r_wc, origin_w = cam.poses_at(trajectory, mid_us)
    led_fraction = scene.led_on_fraction(edges_us[:-1], edges_us[1:])
    mono = not cam.config.colour
    total = None
    for i in range(n_subframes):
        image = scene.shade_rows(
            r_wc[i : i + 1], origin_w[i : i + 1], cam.grid, led_fraction[i : i + 1], mono
        )
        total = image if total is None else total + image
    return _to_dn(cam, total / np.float32(n_subframes), t_start_us)


def render_rs(
    scene: Scene,
    trajectory: Trajectory,
    cam: Camera,
    t_first_row_start_us: float,
    line_time_us: float,
    exposure_us: float,
    readout_direction: ReadoutDirection | str = ReadoutDirection.TOP_DOWN,
) -> np.ndarray:
    """Rolling-shutter frame, each row at its own mid-exposure pose, uint8."""
    if exposure_us <= 0:
        raise ValueError("render_rs needs exposure_us > 0")
    start_us = rs_row_exposure_start_us(
        cam.height_px, t_first_row_start_us, line_time_us, readout_direction
    )
    r_wc, origin_w = cam.poses_at(trajectory, start_us + 0.5 * exposure_us)
    led_fraction = scene.led_on_fraction(start_us, start_us + exposure_us)
    image = scene.shade_rows(r_wc, origin_w, cam.grid, led_fraction, not cam.config.colour)
    return _to_dn(cam, image, t_first_row_start_us)


def _to_dn(cam: Camera, intensity: np.ndarray, frame_time_us: float) -> np.ndarray:
    """Scale to DN, add seeded Gaussian noise, round and saturate to uint8."""
    dn = np.multiply(intensity, np.float32(FULL_SCALE_DN), dtype=np.float32)
    sigma = cam.config.noise_sigma_dn
    if sigma > 0:
        # cv2's generator is per thread; seeding it per frame makes the noise a pure
        # function of (camera seed, frame time). It is ~3x faster than numpy's normal.
        time_key = int(np.float64(frame_time_us).view(np.uint64))
        state = np.random.SeedSequence([cam.config.seed, time_key]).generate_state(1)[0]
        cv2.setRNGSeed(int(state) & 0x7FFFFFFF)
        noise = np.empty_like(dn)
        cv2.randn(noise, 0.0, (sigma,) * 4)
        dn += noise
    np.maximum(dn, 0.0, out=dn)
    return cv2.convertScaleAbs(dn)
