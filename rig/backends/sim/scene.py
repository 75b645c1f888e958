"""A static world of textured planar rectangles (and an LED disc) for the simulator.

World frame as in :mod:`rig.backends.sim.trajectory` (x right, y down, z forward, metres; the rig
at rest sits at the origin looking along +z). The default layout: a back wall at
``wall_depth_m``, a floor ``floor_drop_m`` below the rig, a box and a tilted panel at
2-3 m and a pole at ~1.6 m, plus an optional ChArUco board and an optional LED disc.

Each plane carries a procedural texture (multi-scale band-limited noise plus straight
edges, stripes and checker patches, so displacement is measurable everywhere). All
textures are packed into one float32 atlas, and every pixel is shaded with one bilinear
``cv2.remap`` of that atlas (OpenCV 5 float remap interpolates exactly, no 1/32 texel
table). A plane with half sizes ``(hu, hv)`` spans local coordinates ``[-1, 1]^2``.

Ray-plane intersection in homogeneous form: for a ray ``c + s * (R @ d)`` and a plane with
centre ``p``, unit in-plane axes ``a, b`` and normal ``n``, ``q = G @ d`` with rows
``h3 = R.T n / D``, ``h1 = (R.T a + a.(c - p) h3) / hu``, ``h2`` likewise (``D = n.(p - c)``)
gives the hit at ``s = 1 / q3`` (in front iff ``q3 > 0``) and local coordinates
``(q1 / q3, q2 / q3)``. The nearest hit has the largest ``q3``.

The LED emits ``on_level`` times the fraction of the exposure window it is on
(docs/timing-model.md, "Timing calibration with the LED"):
``overlap(window, on-intervals) / window length``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from strictdata import from_dict as config_from_dict

Vec3 = tuple[float, float, float]
LUMA_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # Rec. 601, RGB order
NO_HIT_Q3 = np.float32(1e-30)  # below any real 1/range; keeps q1/q3 finite for misses
BAND_LIMIT_SIGMA_TEXELS = 0.8
BOARD_BLUR_SIGMA_TEXELS = 1.0  # ~half an image pixel at the default board distance


@dataclass(frozen=True)
class CharucoConfig:
    """A ChArUco board on its own plane; rotation identity = board x right, y down."""

    squares: tuple[int, int] = (11, 8)  # (columns, rows)
    square_m: float = 0.06
    marker_m: float = 0.045
    dictionary: str = "DICT_5X5_100"
    centre_m: Vec3 = (-0.15, 0.0, 1.2)
    rotation_deg: Vec3 = (0.0, 0.0, 0.0)  # rotation vector, board-to-world
    texels_per_square: int = 48  # 24 leaves 5x5 markers undecodable at 640 px
    margin_squares: float = 0.5

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CharucoConfig:
        """Parse a plain dict; unknown keys are an error."""
        return config_from_dict(cls, d, cls.__name__)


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
class Plane:
    """A textured rectangle (or disc) in the world; ``axes`` columns are u, v, normal."""

    name: str
    centre_m: np.ndarray
    axes: np.ndarray
    half_size_m: tuple[float, float]
    texture: np.ndarray  # (h, w, 3) float32 RGB in [0, 1]; u along columns, v along rows
    disc: bool = False

    def corners_m(self) -> np.ndarray:
        """World corners (4, 3) of the rectangle (of the disc's bounding square)."""
        hu, hv = self.half_size_m
        signs = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
        return self.centre_m + (signs * (hu, hv)) @ self.axes[:, :2].T


@dataclass(frozen=True, eq=False)
class RayGrid:
    """Rays through a pixel grid, with bounds that make plane culling exact.

    ``dirs`` (rows, 3, W) float32 are directions in the posed frame (what ``r_wc`` maps
    to world). ``cam_from_frame`` rotates them into the camera frame, where every ray
    has z > 0 and ``(x/z, y/z)`` are its undistorted normalized coordinates; the per-row
    and per-column min/max of those coordinates bound which pixels can see a plane.
    """

    dirs: np.ndarray
    cam_from_frame: np.ndarray
    row_bounds: np.ndarray  # (rows, 4): min x, max x, min y, max y (normalized)
    col_bounds: np.ndarray  # (W, 4)

    @classmethod
    def from_camera_rays(cls, rays_cam: np.ndarray, cam_from_frame: np.ndarray) -> RayGrid:
        """Grid from camera-frame rays (rows, W, 3) with z > 0 and the frame rotation."""
        if not np.all(rays_cam[..., 2] > 0):
            raise ValueError("RayGrid needs every ray in front of the camera (z > 0)")
        xy = rays_cam[..., :2] / rays_cam[..., 2:3]

        def bounds(axis: int) -> np.ndarray:
            lo, hi = xy.min(axis=axis), xy.max(axis=axis)
            return np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=1)

        frame_rays = rays_cam @ cam_from_frame  # cam_from_frame.T @ d, row-vector form
        return cls(
            dirs=np.ascontiguousarray(frame_rays.transpose(0, 2, 1), dtype=np.float32),
            cam_from_frame=np.asarray(cam_from_frame, dtype=np.float64),
            row_bounds=bounds(1),
            col_bounds=bounds(0),
        )

    def blocks_seeing(
        self, corners_w: np.ndarray, r_wc: np.ndarray, c_w: np.ndarray
    ) -> list[tuple[slice, slice] | None]:
        """Per convex polygon (P, 4, 3), the rows and columns of the pixels that can see it.

        In front of the camera a polygon's image is the hull of its corners' images, so a
        pixel whose normalized coordinates fall outside the corners' box at its row's pose
        cannot see it. None: no pixel can; a corner at or behind the camera plane: all.
        """
        n_polygons = corners_w.shape[0]
        to_cam = np.asarray(r_wc).reshape(-1, 3, 3) @ self.cam_from_frame.T  # (N, 3, 3)
        c_cam = np.asarray(c_w).reshape(-1, 1, 3) @ to_cam  # (N, 1, 3)
        cam = (corners_w.reshape(-1, 3) @ to_cam - c_cam).reshape(-1, n_polygons, 4, 3)
        n_rows, width = self.dirs.shape[0], self.dirs.shape[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = cam[..., 0] / cam[..., 2], cam[..., 1] / cam[..., 2]
        box = np.stack([x.min(-1), x.max(-1), y.min(-1), y.max(-1)], axis=-1)  # (N, P, 4)
        box = np.broadcast_to(box, (n_rows,) + box.shape[1:])
        behind = np.any(cam[..., 2] <= 1e-9, axis=(0, 2))  # (P,)
        row_ok = _overlaps(self.row_bounds[:, None], box)  # (rows, P)
        blocks: list[tuple[slice, slice] | None] = []
        for i in range(n_polygons):
            if behind[i]:
                blocks.append((slice(0, n_rows), slice(0, width)))
                continue
            rows = np.flatnonzero(row_ok[:, i])
            if rows.size == 0:
                blocks.append(None)
                continue
            seen = box[rows, i]
            union = np.array(
                [seen[:, 0].min(), seen[:, 1].max(), seen[:, 2].min(), seen[:, 3].max()]
            )
            cols = np.flatnonzero(_overlaps(self.col_bounds, union))
            if cols.size == 0:
                blocks.append(None)
                continue
            blocks.append((slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)))
        return blocks


def _overlaps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Overlap of boxes (..., 4) = (min x, max x, min y, max y), broadcasting."""
    return (
        (a[..., 1] >= b[..., 0])
        & (a[..., 0] <= b[..., 1])
        & (a[..., 3] >= b[..., 2])
        & (a[..., 2] <= b[..., 3])
    )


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
            self._tables.update(_build_tables(self.planes))

    def with_led_on_intervals(self, on_intervals_us: Sequence[tuple[float, float]]) -> Scene:
        """The same scene (sharing its tables) with a new LED on-interval list (non-overlapping)."""
        if self.led is None:
            raise ValueError("scene has no LED (set [scene.led] in the config)")
        led = replace(self.led, on_intervals_us=tuple(map(tuple, on_intervals_us)))
        return Scene(self.planes, self.background_level, led, self.charuco, self._tables)

    def led_on_fraction(self, start_us: np.ndarray, end_us: np.ndarray) -> np.ndarray:
        """Fraction (N,) of each window ``[start_us, end_us]`` during which the LED is on."""
        start_us = np.atleast_1d(np.asarray(start_us, dtype=np.float64))
        end_us = np.atleast_1d(np.asarray(end_us, dtype=np.float64))
        if self.led is None or not self.led.on_intervals_us:
            return np.zeros(np.broadcast(start_us, end_us).shape)
        on = np.asarray(self.led.on_intervals_us, dtype=np.float64).reshape(-1, 2)
        lo = np.maximum(start_us[..., None], on[:, 0])
        hi = np.minimum(end_us[..., None], on[:, 1])
        overlap_us = np.clip(hi - lo, 0.0, None).sum(axis=-1)
        return overlap_us / (end_us - start_us)

    def plane_homographies(self, r_wc: np.ndarray, c_w: np.ndarray) -> np.ndarray:
        """Per pose, stacked ``G`` matrices (N, 3 * planes, 3) float32 (module docstring).

        ``r_wc`` (N, 3, 3) maps ray directions to world (may be improper, e.g. mirrored),
        ``c_w`` (N, 3) is the ray origin in world.
        """
        geo = self._tables
        r_wc = np.asarray(r_wc, dtype=np.float64).reshape(-1, 3, 3)
        c_w = np.asarray(c_w, dtype=np.float64).reshape(-1, 3)
        axes = geo["axes"]  # (P, 3, 3): columns u, v, normal
        rt_axes = np.swapaxes(np.swapaxes(r_wc, 1, 2)[:, None] @ axes, 2, 3)  # (N, P, axis, 3)
        offset = c_w[:, None] - geo["centres"][None]  # (N, P, 3): c - p
        along = (offset[:, :, None] @ axes)[:, :, 0]  # (N, P, 3): axis . (c - p)
        depth = -along[..., 2]  # n . (p - c)
        degenerate = np.abs(depth) < 1e-9  # origin in the plane: never a hit
        h3 = rt_axes[:, :, 2] / np.where(degenerate, 1.0, depth)[..., None]
        h3[degenerate] = 0.0
        half = geo["half_sizes"]  # (P, 2)
        h1 = (rt_axes[:, :, 0] + along[..., 0:1] * h3) / half[:, 0:1]
        h2 = (rt_axes[:, :, 1] + along[..., 1:2] * h3) / half[:, 1:2]
        g = np.stack([h1, h2, h3], axis=2)  # (N, P, 3, 3)
        return g.reshape(r_wc.shape[0], -1, 3).astype(np.float32)

    def shade_rows(
        self,
        r_wc: np.ndarray,
        c_w: np.ndarray,
        grid: RayGrid,
        led_on_fraction: np.ndarray,
        mono: bool,
    ) -> np.ndarray:
        """Shade a pixel grid whose rows share a pose: the fast path of :meth:`shade`.

        ``r_wc`` (N, 3, 3) and ``c_w`` (N, 3) pose the grid's frame, with N = 1 (one pose
        for all rows) or N = rows (one per row); ``led_on_fraction`` broadcasts to (rows,).
        Each plane is only evaluated over the pixel block that can see it (exact bounds,
        see :class:`RayGrid`). Returns intensity (rows, W) or (rows, W, 3).
        """
        g_all = self.plane_homographies(r_wc, c_w)
        visible = grid.blocks_seeing(self._tables["corners"], r_wc, c_w)
        blocks = []
        for i, block in enumerate(visible):
            if block is None:
                continue
            rows, cols = block
            g = g_all[:, 3 * i : 3 * i + 3]
            q = (g if g.shape[0] == 1 else g[rows]) @ grid.dirs[rows, :, cols]
            blocks.append((i, block, q[:, 0], q[:, 1], q[:, 2]))
        shape = grid.dirs[:, 0].shape
        fraction = np.broadcast_to(np.asarray(led_on_fraction)[..., None], shape)
        image, _, _ = self._shade_hits(shape, blocks, fraction, mono)
        return image

    def shade(
        self,
        ray_origins: np.ndarray,
        ray_dirs: np.ndarray,
        led_on_fraction: np.ndarray | float = 0.0,
        mono: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Intensity (N,) or (N, 3) in [0, 1] and depth (N,) m for world rays (N, 3).

        Nearest positive hit over all planes; ``background_level`` and depth inf for a
        miss. Depth is the ray parameter (range in metres for unit ``ray_dirs``).
        """
        dirs = np.asarray(ray_dirs, dtype=np.float64).reshape(-1, 3)
        origins = np.broadcast_to(np.asarray(ray_origins, dtype=np.float64), dirs.shape)
        everything = (slice(None),)
        blocks = []
        with np.errstate(divide="ignore", invalid="ignore"):
            for i, plane in enumerate(self.planes):
                a, b, n = plane.axes.T
                q3 = (dirs @ n) / ((plane.centre_m - origins) @ n)
                offset = origins - plane.centre_m
                q1 = ((offset @ a) * q3 + dirs @ a) / plane.half_size_m[0]
                q2 = ((offset @ b) * q3 + dirs @ b) / plane.half_size_m[1]
                blocks.append((i, everything, *(_finite_f32(x) for x in (q1, q2, q3))))
        fraction = np.broadcast_to(np.asarray(led_on_fraction, dtype=np.float64), dirs.shape[:1])
        image, index, best_q3 = self._shade_hits(dirs.shape[:1], blocks, fraction, mono)
        with np.errstate(divide="ignore"):
            return image, np.where(index == 0, np.inf, 1.0 / best_q3.astype(np.float64))

    def _shade_hits(
        self,
        shape: tuple[int, ...],
        blocks: list[tuple[int, tuple[slice, ...], np.ndarray, np.ndarray, np.ndarray]],
        led_on_fraction: np.ndarray,
        mono: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Z-buffer per-plane ``q`` blocks (plane, region, q1, q2, q3), sample, add the LED.

        Returns the image, the winning plane index + 1 (0 = miss) and its ``q3``.
        Selection uses ``cv2.copyTo`` with a mask (exact copies, ~15x faster than np.where).
        """
        best_q3 = np.full(shape, NO_HIT_Q3, dtype=np.float32)
        best_q1 = np.zeros(shape, dtype=np.float32)
        best_q2 = np.zeros(shape, dtype=np.float32)
        index = np.zeros(shape, dtype=np.uint8)  # 0 = background, i + 1 = plane i
        led_region = None
        for i, region, q1, q2, q3 in blocks:
            if i + 1 == self._tables["led_index"]:
                led_region = region
            if self.planes[i].disc:
                inside = q1 * q1 + q2 * q2 <= q3 * q3
            else:
                inside = np.maximum(np.abs(q1), np.abs(q2)) <= q3
            take = (inside & (q3 > best_q3[region])).view(np.uint8)
            for source, target in ((q3, best_q3), (q1, best_q1), (q2, best_q2)):
                _copy_where(source, take, target[region])
            _copy_where(np.full(take.shape, i + 1, dtype=np.uint8), take, index[region])
        atlas = self._tables
        map_x = _lut(index, atlas["scale_x"]) * (best_q1 / best_q3) + _lut(index, atlas["offset_x"])
        map_y = _lut(index, atlas["scale_y"]) * (best_q2 / best_q3) + _lut(index, atlas["offset_y"])
        image = _remap(atlas["mono" if mono else "rgb"], map_x, map_y, self.background_level)
        if led_region is not None and self.led is not None:
            lit = index[led_region] == atlas["led_index"]
            fraction = led_on_fraction[led_region][lit].astype(np.float32)
            per_pixel = self.led.on_level * fraction
            image[led_region][lit] += per_pixel.reshape((-1,) + (1,) * (image.ndim - lit.ndim))
        return image, index, best_q3

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object (for detection and ``matchImagePoints``)."""
        if self.charuco is None:
            raise ValueError("scene has no ChArUco board (set [scene.charuco] in the config)")
        return _charuco_board(self.charuco)

    def charuco_corners_world(self) -> np.ndarray:
        """World positions (K, 3) m of the board's chessboard corners, in corner-id order."""
        board = self.charuco_board()
        plane = next(p for p in self.planes if p.name == "charuco")
        cols, rows = self.charuco.squares
        local = board.getChessboardCorners()[:, :2].astype(np.float64)
        local -= 0.5 * self.charuco.square_m * np.array([cols, rows])
        return plane.centre_m + local @ plane.axes[:, :2].T


def _copy_where(source: np.ndarray, mask: np.ndarray, target: np.ndarray) -> None:
    """``target[mask] = source[mask]`` in place (target may be a strided view)."""
    if source.ndim == 1:  # cv2 sees 1-D arrays as columns; keep the same view of all three
        source, mask, target = source[:, None], mask[:, None], target[:, None]
    cv2.copyTo(source, mask, target)


def _lut(index: np.ndarray, table: np.ndarray) -> np.ndarray:
    """``table[index]`` for a uint8 index array of any shape (cv2.LUT, 256-entry table)."""
    full = np.zeros(256, dtype=np.float32)
    full[: table.size] = table
    flat = index.reshape(-1, index.shape[-1]) if index.ndim > 1 else index[None]
    return cv2.LUT(flat, full).reshape(index.shape)


def _finite_f32(x: np.ndarray) -> np.ndarray:
    """float32 copy with nan and inf (a ray in or parallel to a plane) set to 0: no hit."""
    return np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)


def _remap(atlas: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, border: float) -> np.ndarray:
    """Bilinear atlas lookup for maps of any shape (cv2 needs 2-D maps < 32767 wide)."""
    shape = map_x.shape
    if map_x.ndim != 2 or shape[1] >= 32767:
        n = map_x.size
        width = 4096
        rows = -(-n // width)
        pad = rows * width - n
        map_x = np.pad(map_x.ravel(), (0, pad), constant_values=-1e6).reshape(rows, width)
        map_y = np.pad(map_y.ravel(), (0, pad), constant_values=-1e6).reshape(rows, width)
    image = cv2.remap(
        atlas,
        map_x.astype(np.float32, copy=False),
        map_y.astype(np.float32, copy=False),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(border,) * 4,
    )
    channels = image.shape[2:]
    return image.reshape(-1, *channels)[: int(np.prod(shape))].reshape(shape + channels)


def _build_tables(planes: Sequence[Plane]) -> dict[str, Any]:
    """Plane geometry arrays and the texture atlas (1-texel replicated border per texture)."""
    padded = [cv2.copyMakeBorder(p.texture, 1, 1, 1, 1, cv2.BORDER_REPLICATE) for p in planes]
    width = max(t.shape[1] for t in padded)
    order = sorted(range(len(planes)), key=lambda i: -padded[i].shape[0])
    origin = {}
    x = y = shelf_h = 0
    for i in order:
        h, w = padded[i].shape[:2]
        if x + w > width:
            x, y, shelf_h = 0, y + shelf_h, 0
        origin[i] = (x, y)
        x, shelf_h = x + w, max(shelf_h, h)
    rgb = np.zeros((y + shelf_h, width, 3), dtype=np.float32)
    for i, (ox, oy) in origin.items():
        h, w = padded[i].shape[:2]
        rgb[oy : oy + h, ox : ox + w] = padded[i]
    # Index 0 is the background: zero scale and an offset far outside the atlas.
    scale_x, offset_x, scale_y, offset_y = ([0.0] for _ in range(4))
    for i, plane in enumerate(planes):
        h, w = plane.texture.shape[:2]
        ox, oy = origin[i]
        scale_x.append(0.5 * w)
        offset_x.append(ox + 1 + 0.5 * w - 0.5)  # local -1 -> left edge of texel 0
        scale_y.append(0.5 * h)
        offset_y.append(oy + 1 + 0.5 * h - 0.5)
    offset_x[0] = offset_y[0] = -1e6
    led = [i + 1 for i, p in enumerate(planes) if p.name == "led"]

    def table(v: list[float]) -> np.ndarray:
        return np.asarray(v, dtype=np.float32)

    return {
        "centres": np.stack([p.centre_m for p in planes]),
        "axes": np.stack([p.axes for p in planes]),
        "half_sizes": np.array([p.half_size_m for p in planes]),
        "corners": np.stack([p.corners_m() for p in planes]),
        "rgb": rgb,
        "mono": np.ascontiguousarray(rgb @ LUMA_WEIGHTS),
        "scale_x": table(scale_x),
        "offset_x": table(offset_x),
        "scale_y": table(scale_y),
        "offset_y": table(offset_y),
        "led_index": led[0] if led else None,
    }


def _charuco_board(cfg: CharucoConfig) -> cv2.aruco.CharucoBoard:
    """OpenCV ChArUco board from its config."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, cfg.dictionary))
    return cv2.aruco.CharucoBoard(tuple(cfg.squares), cfg.square_m, cfg.marker_m, dictionary)


def _axes(rotation_deg: Sequence[float], base: np.ndarray | None = None) -> np.ndarray:
    """Columns u, v, normal of a plane: ``base`` axes (default x, y, z) rotated."""
    rot, _ = cv2.Rodrigues(np.deg2rad(np.asarray(rotation_deg, dtype=np.float64)))
    return rot @ (np.eye(3) if base is None else base)


def _octave_noise(rng: np.random.Generator, h: int, w: int, cell: int) -> np.ndarray:
    """Smooth noise (h, w) with feature size ~``cell`` texels (bicubic-upsampled white)."""
    gh, gw = h // cell + 4, w // cell + 4
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    up = cv2.resize(grid, (gw * cell, gh * cell), interpolation=cv2.INTER_CUBIC)
    return up[cell : cell + h, cell : cell + w]


def _procedural_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Band-limited RGB texture (h, w, 3): multi-scale noise, edges, stripes, checkers."""
    lum = sum(_octave_noise(rng, h, w, c) * c**0.3 for c in (3, 6, 12, 24, 48, 96))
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
    chroma = np.stack([_octave_noise(rng, h, w, 48) for _ in range(3)], axis=-1)
    tint = rng.uniform(0.7, 1.0, size=3).astype(np.float32)
    rgb = lum[..., None] * tint * (1.0 + 0.15 * chroma)
    rgb = cv2.GaussianBlur(rgb.astype(np.float32), (0, 0), BAND_LIMIT_SIGMA_TEXELS)
    return np.clip(rgb, 0.02, 0.98).astype(np.float32)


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
        texture=_procedural_texture(rng, h, w),
    )


def _charuco_plane(cfg: CharucoConfig) -> Plane:
    """The board plane: ``generateImage`` texture with a white margin."""
    cols, rows = cfg.squares
    tps = cfg.texels_per_square
    margin_px = round(cfg.margin_squares * tps)
    size_px = (cols * tps + 2 * margin_px, rows * tps + 2 * margin_px)
    image = _charuco_board(cfg).generateImage(size_px, marginSize=margin_px)
    gray = cv2.GaussianBlur(image.astype(np.float32) / 255.0, (0, 0), BOARD_BLUR_SIGMA_TEXELS)
    texture = np.repeat((0.05 + 0.9 * gray)[..., None], 3, axis=2)
    metres_per_texel = cfg.square_m / tps
    return Plane(
        name="charuco",
        centre_m=np.asarray(cfg.centre_m, dtype=np.float64),
        axes=_axes(cfg.rotation_deg),
        half_size_m=(0.5 * size_px[0] * metres_per_texel, 0.5 * size_px[1] * metres_per_texel),
        texture=texture.astype(np.float32),
    )


def _led_plane(cfg: LedConfig) -> Plane:
    """The LED disc, textured with its off level."""
    return Plane(
        name="led",
        centre_m=np.asarray(cfg.centre_m, dtype=np.float64),
        axes=_axes(cfg.rotation_deg),
        half_size_m=(cfg.radius_m, cfg.radius_m),
        texture=np.full((4, 4, 3), cfg.off_level, dtype=np.float32),
        disc=True,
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
            _axes((0.0, 25.0 + 20.0 * jitter[5], 0.0)),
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
        planes.append(_charuco_plane(cfg.charuco))
    if cfg.led is not None:
        planes.append(_led_plane(cfg.led))
    return Scene(tuple(planes), cfg.background_level, cfg.led, cfg.charuco)


def scene_from_config(cfg: Mapping[str, Any]) -> Scene:
    """Build a scene from a plain dict (keys of :class:`SceneConfig`)."""
    return build_scene(SceneConfig.from_dict(cfg))
