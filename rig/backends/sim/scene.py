"""The simulated world: a static scene of textured planes (and an LED disc), and its shading.

World frame as in :mod:`rig.backends.sim.trajectory` (x right, y down, z forward, metres; the rig
at rest sits at the origin looking along +z). The default layout (:func:`build_scene`): a
back wall at ``wall_depth_m``, a floor ``floor_drop_m`` below the rig, a box and a tilted
panel at 2-3 m and a pole at ~1.6 m, plus an optional ChArUco board
(:mod:`~rig.backends.sim.charuco_board`) and an optional LED disc
(:mod:`~rig.backends.sim.led`). Planes are :mod:`~rig.backends.sim.planes`, their textures
:mod:`~rig.backends.sim.textures`, packed into the atlas of :mod:`~rig.backends.sim.atlas`.

Ray-plane intersection in homogeneous form: for a ray ``c + s * (R @ d)`` and a plane with
centre ``p``, unit in-plane axes ``a, b`` and normal ``n``, ``q = G @ d`` with rows
``h3 = R.T n / D``, ``h1 = (R.T a + a.(c - p) h3) / hu``, ``h2`` likewise (``D = n.(p - c)``)
gives the hit at ``s = 1 / q3`` (in front iff ``q3 > 0``) and local coordinates
``(q1 / q3, q2 / q3)``. The nearest hit has the largest ``q3``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from rig.backends.sim.atlas import build_tables, sample_atlas
from rig.backends.sim.charuco_board import (
    CharucoConfig,
    charuco_board,
    charuco_corners_world,
    charuco_plane,
)
from rig.backends.sim.led import LedConfig, led_on_fraction, led_plane
from rig.backends.sim.planes import Plane, plane_axes
from rig.backends.sim.raster import NO_HIT_Q3, FrameMaps, outline_rows, rasterise
from rig.backends.sim.rays import RayGrid
from rig.backends.sim.textures import procedural_texture
from strictdata import from_dict as config_from_dict


@dataclass(frozen=True)
class SceneConfig:
    """Scene layout and texture parameters; ``seed`` fixes textures and object jitter."""

    seed: int = 0
    background_level: float = 0.5
    wall_depth_m: float = 5.0
    floor_drop_m: float = 1.4
    wall_texels_per_m: float = 100.0
    floor_texels_per_m: float = 60.0
    object_texels_per_m: float = 200.0
    charuco: CharucoConfig | None = None
    led: LedConfig | None = None

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SceneConfig:
        """Parse a plain dict; unknown keys are an error."""
        return config_from_dict(cls, d, cls.__name__)


@dataclass(frozen=True, eq=False)
class Scene:
    """Planes, their geometry tables and texture atlas, and the LED; see the module docstring."""

    planes: tuple[Plane, ...]
    background_level: float
    led: LedConfig | None = None
    charuco: CharucoConfig | None = None
    _tables: dict[str, Any] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not self._tables:
            self._tables.update(build_tables(self.planes))

    def with_led_on_intervals(self, on_intervals_us: Sequence[tuple[float, float]]) -> Scene:
        """The same scene (sharing its tables) with a new LED on-interval list (non-overlapping)."""
        if self.led is None:
            raise ValueError("scene has no LED (set [scene.led] in the config)")
        led = replace(self.led, on_intervals_us=tuple(map(tuple, on_intervals_us)))
        return Scene(self.planes, self.background_level, led, self.charuco, self._tables)

    def led_on_fraction(self, start_us: np.ndarray, end_us: np.ndarray) -> np.ndarray:
        """Fraction (N,) of each window ``[start_us, end_us]`` during which the LED is on."""
        return led_on_fraction(self.led, start_us, end_us)

    def plane_homographies(self, r_wc: np.ndarray, c_w: np.ndarray) -> np.ndarray:
        """Per pose, stacked ``G`` matrices (N, 3 * planes, 3) float32 (module docstring).

        ``r_wc`` (N, 3, 3) maps ray directions to world (may be improper, e.g. mirrored),
        ``c_w`` (N, 3) is the ray origin in world.
        """
        geo = self._tables
        r_wc = np.asarray(r_wc, dtype=np.float64).reshape(-1, 3, 3)
        c_w = np.asarray(c_w, dtype=np.float64).reshape(-1, 3)
        n_poses, n_planes = r_wc.shape[0], len(self.planes)
        axes = geo["axes"].transpose(1, 0, 2).reshape(3, -1)  # (3, 3P): each plane's u, v, n
        rt_axes = (np.swapaxes(r_wc, 1, 2) @ axes).reshape(n_poses, 3, n_planes, 3)
        rt_axes = rt_axes.transpose(0, 2, 3, 1)  # (N, P, axis, 3): R.T @ axis
        centres_along = np.einsum("pi,pik->pk", geo["centres"], geo["axes"])  # axis . p
        along = (c_w @ axes).reshape(n_poses, n_planes, 3) - centres_along  # axis . (c - p)
        depth = -along[..., 2]  # n . (p - c)
        degenerate = np.abs(depth) < 1e-9  # origin in the plane: never a hit
        h3 = rt_axes[:, :, 2] / np.where(degenerate, 1.0, depth)[..., None]
        h3[degenerate] = 0.0
        half = geo["half_sizes"]  # (P, 2)
        h1 = (rt_axes[:, :, 0] + along[..., 0:1] * h3) / half[:, 0:1]
        h2 = (rt_axes[:, :, 1] + along[..., 1:2] * h3) / half[:, 1:2]
        g = np.stack([h1, h2, h3], axis=2)  # (N, P, 3, 3)
        return g.reshape(r_wc.shape[0], -1, 3).astype(np.float32)

    def render_rows(
        self,
        r_wc: np.ndarray,
        c_w: np.ndarray,
        grid: RayGrid,
        led_on_fraction: np.ndarray,
        mono: bool,
        dither: np.random.Generator | None = None,
    ) -> np.ndarray:
        """uint8 DN image (rows, W) or (rows, W, 3) of a posed pixel grid, LED lit, no noise.

        ``r_wc`` (N, 3, 3) and ``c_w`` (N, 3) pose the grid's frame, with N = 1 (one pose
        for all rows) or N = rows (one per row); ``led_on_fraction`` broadcasts to (rows,).
        The geometry is :func:`rig.backends.sim.raster.rasterise`; the texture is one
        ``cv2.remap`` of the uint8 atlas. The LED's light is added in fractions of a DN and
        rounded with ``dither`` (uniform, as sensor noise would) if given, else to nearest.
        """
        maps = self.frame_maps(r_wc, c_w, grid)
        atlas = self._tables["mono_u8" if mono else "rgb_u8"]
        image = cv2.remap(
            atlas,
            maps.map_x,
            maps.map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(float(np.rint(self.background_level * 255.0)),) * 4,
        )
        fraction = np.broadcast_to(np.asarray(led_on_fraction), (grid.shape[0],))
        if self.led is None or maps.led_pixels is None:
            return image
        rows, cols = maps.led_pixels
        on = fraction[rows] > 0
        rows, cols = rows[on], cols[on]
        add_dn = self.led.on_level * 255.0 * fraction[rows]
        lit = image[rows, cols] + (add_dn if image.ndim == 2 else add_dn[:, None])
        # Rounding with dither: floor(x + u), u uniform in [0, 1) (0.5 without noise).
        lit = np.floor(lit + (0.5 if dither is None else dither.random(lit.shape)))
        image[rows, cols] = np.clip(lit, 0, 255).astype(np.uint8)
        return image

    def frame_maps(self, r_wc: np.ndarray, c_w: np.ndarray, grid: RayGrid) -> FrameMaps:
        """Atlas coordinates of every pixel of a posed grid (see :meth:`render_rows`)."""
        g_all = self.plane_homographies(r_wc, c_w)
        rows = outline_rows(r_wc.shape[0])
        outline_cam = grid.corners_in_camera(self._tables["outline"], r_wc[rows], c_w[rows])
        discs = tuple(p.disc for p in self.planes)
        return rasterise(self._tables, discs, g_all, grid, outline_cam)

    def shade(
        self,
        ray_origins: np.ndarray,
        ray_dirs: np.ndarray,
        led_on_fraction: np.ndarray | float = 0.0,
        mono: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Intensity (N,) or (N, 3) in [0, 1] and depth (N,) m for world rays (N, 3).

        The reference ray caster: every plane at every ray, float32 atlas. Nearest
        positive hit over all planes; ``background_level`` and depth inf for a miss. Depth
        is the ray parameter (range in metres for unit ``ray_dirs``).
        """
        dirs = np.asarray(ray_dirs, dtype=np.float64).reshape(-1, 3)
        index, map_x, map_y, best_q3 = self._reference_hits(ray_origins, dirs)
        image = sample_atlas(
            self._tables["mono" if mono else "rgb"], map_x, map_y, self.background_level
        )
        led = self._tables["led_index"]
        if led is not None and self.led is not None:
            fraction = np.broadcast_to(np.asarray(led_on_fraction), dirs.shape[:1])
            lit = index == led
            per_pixel = (self.led.on_level * fraction[lit]).astype(np.float32)
            image[lit] += per_pixel.reshape((-1,) + (1,) * (image.ndim - 1))
        with np.errstate(divide="ignore"):
            return image, np.where(index == 0, np.inf, 1.0 / best_q3.astype(np.float64))

    def atlas_coordinates(
        self, ray_origins: np.ndarray, ray_dirs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference plane index + 1 (0 = miss), atlas x and y (N,) of world rays (N, 3)."""
        dirs = np.asarray(ray_dirs, dtype=np.float64).reshape(-1, 3)
        index, map_x, map_y, _ = self._reference_hits(ray_origins, dirs)
        return index, map_x, map_y

    def _reference_hits(
        self, ray_origins: np.ndarray, dirs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every plane at every ray: nearest index, atlas coordinates and ``q3``."""
        origins = np.broadcast_to(np.asarray(ray_origins, dtype=np.float64), dirs.shape)
        best_q3 = np.full(dirs.shape[:1], NO_HIT_Q3, dtype=np.float64)
        best_q1 = np.zeros(dirs.shape[:1])
        best_q2 = np.zeros(dirs.shape[:1])
        index = np.zeros(dirs.shape[:1], dtype=np.uint8)
        with np.errstate(divide="ignore", invalid="ignore"):
            for i, plane in enumerate(self.planes):
                a, b, n = plane.axes.T
                q3 = (dirs @ n) / ((plane.centre_m - origins) @ n)
                offset = origins - plane.centre_m
                q1 = ((offset @ a) * q3 + dirs @ a) / plane.half_size_m[0]
                q2 = ((offset @ b) * q3 + dirs @ b) / plane.half_size_m[1]
                q1, q2, q3 = (
                    np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0) for x in (q1, q2, q3)
                )
                if plane.disc:
                    inside = q1 * q1 + q2 * q2 <= q3 * q3
                else:
                    inside = np.maximum(np.abs(q1), np.abs(q2)) <= q3
                take = inside & (q3 > best_q3)
                best_q3[take], best_q1[take], best_q2[take] = q3[take], q1[take], q2[take]
                index[take] = i + 1
        t = self._tables
        with np.errstate(divide="ignore", invalid="ignore"):
            map_x = t["scale_x"][index] * (best_q1 / best_q3) + t["offset_x"][index]
            map_y = t["scale_y"][index] * (best_q2 / best_q3) + t["offset_y"][index]
        return index, map_x, map_y, best_q3

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object (for detection and ``matchImagePoints``)."""
        if self.charuco is None:
            raise ValueError("scene has no ChArUco board (set [scene.charuco] in the config)")
        return charuco_board(self.charuco)

    def charuco_corners_world(self) -> np.ndarray:
        """World positions (K, 3) m of the board's chessboard corners, in corner-id order."""
        if self.charuco is None:
            raise ValueError("scene has no ChArUco board (set [scene.charuco] in the config)")
        plane = next(p for p in self.planes if p.name == "charuco")
        return charuco_corners_world(self.charuco, plane)


def _textured_plane(
    rng: np.random.Generator,
    name: str,
    centre_m: Sequence[float],
    axes: np.ndarray,
    size_m: tuple[float, float],
    texels_per_m: float,
) -> Plane:
    """A rectangle of ``size_m`` (u, v) with a fresh procedural texture."""
    w, h = (max(4, round(s * texels_per_m)) for s in size_m)
    return Plane(
        name=name,
        centre_m=np.asarray(centre_m, dtype=np.float64),
        axes=axes,
        half_size_m=(0.5 * size_m[0], 0.5 * size_m[1]),
        texture=procedural_texture(rng, h, w),
    )


def build_scene(cfg: SceneConfig) -> Scene:
    """The default layout (module docstring), textured and jittered from ``cfg.seed``."""
    rng = np.random.default_rng(cfg.seed)
    jitter = rng.uniform(-0.15, 0.15, size=6)
    floor_y = cfg.floor_drop_m
    z_wall = cfg.wall_depth_m
    flat = np.eye(3)
    floor_axes = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]).T
    side_axes = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]).T
    box_x, box_z, box_m = -0.9 + jitter[0], 2.2 + jitter[1], 0.9
    wall_h = 8.0
    planes = [
        _textured_plane(
            rng,
            "wall",
            (0.0, floor_y - wall_h / 2, z_wall),
            flat,
            (16.0, wall_h),
            cfg.wall_texels_per_m,
        ),
        _textured_plane(
            rng,
            "floor",
            (0.0, floor_y, (z_wall - 2.0) / 2),
            floor_axes,
            (16.0, z_wall + 2.0),
            cfg.floor_texels_per_m,
        ),
        _textured_plane(
            rng,
            "box_front",
            (box_x, floor_y - box_m / 2, box_z),
            flat,
            (box_m, box_m),
            cfg.object_texels_per_m,
        ),
        _textured_plane(
            rng,
            "box_side",
            (box_x + box_m / 2, floor_y - box_m / 2, box_z + box_m / 2),
            side_axes,
            (box_m, box_m),
            cfg.object_texels_per_m,
        ),
        _textured_plane(
            rng,
            "box_top",
            (box_x, floor_y - box_m, box_z + box_m / 2),
            floor_axes,
            (box_m, box_m),
            cfg.object_texels_per_m,
        ),
        _textured_plane(
            rng,
            "panel",
            (1.1 + jitter[2], -0.3 + jitter[3], 2.8 + jitter[4]),
            plane_axes((0.0, 25.0 + 20.0 * jitter[5], 0.0)),
            (1.0, 1.4),
            cfg.object_texels_per_m,
        ),
        _textured_plane(
            rng,
            "pole",
            (0.75 + jitter[5], 0.2, 1.6),
            flat,
            (0.25, 2.4),
            cfg.object_texels_per_m,
        ),
    ]
    if cfg.charuco is not None:
        planes.append(charuco_plane(cfg.charuco))
    if cfg.led is not None:
        planes.append(led_plane(cfg.led))
    return Scene(tuple(planes), cfg.background_level, cfg.led, cfg.charuco)


def scene_from_config(cfg: Mapping[str, Any]) -> Scene:
    """Build a scene from a plain dict (keys of :class:`SceneConfig`)."""
    return build_scene(SceneConfig.from_dict(cfg))
