"""Rasterise a posed pixel grid into atlas coordinates: exact planes, few evaluations.

Every row of a frame has its own pose (an RS row's mid-exposure; one pose for a GS frame),
so each row is computed on its own, which keeps an RS row equal to a GS frame rendered at
that row's time (within 1 DN: the two may pick different spans to evaluate exactly).
Within a row, the homogeneous texture coordinates of a plane, ``Q = A_i @ G_i @ d`` (the
scene module's ``G``, the atlas scale and offset ``A_i``), are linear in the ray direction
``d``; ``d`` varies smoothly along the row (the lens), so:

1. every plane is evaluated and z-buffered only at the coarse columns ``0, s, 2s, ...``,
   inside the block of rows and columns that can see it (:meth:`RayGrid.blocks_seeing`);
2. a span between two coarse samples that see the same plane, with no narrow polygon
   chord in it, takes ``Q`` interpolated linearly between them and its coordinates as
   ``Q1 / Q3, Q2 / Q3`` (exact in an undistorted camera, within ~0.03 texel through the
   default lenses);
3. every other span (an occlusion edge, a thin plane or corner) is evaluated exactly at
   every pixel, every plane at once, as the reference ray caster :meth:`Scene.shade` does.

A plane can only hide between two samples where its chord in a row is shorter than ``s``
(a thin plane, or next to its top or bottom corner): such spans are exact too. The chords
and the blocks come from the planes' outlines projected at every ``OUTLINE_ROW_STRIDE``-th
row's pose (docs/decisions/0017-sim-render-outline-poses.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rig.backends.sim.atlas import lookup
from rig.backends.sim.rays import RayGrid

NO_HIT_Q3 = np.float32(1e-30)  # below any real 1/range; keeps q1/q3 finite for misses
OUTLINE_ROW_STRIDE = 4  # rows between the poses at which an RS frame's outlines are projected


@dataclass(frozen=True)
class FrameMaps:
    """Atlas coordinates of every pixel and the pixels that see the LED.

    ``map_x``, ``map_y`` (rows, W) float32 index the scene's atlas (a miss points far
    outside it, at the background); ``led_pixels`` are the rows and columns (n,) of the
    pixels whose nearest hit is the LED disc (None: the scene has no LED).
    """

    map_x: np.ndarray
    map_y: np.ndarray
    led_pixels: tuple[np.ndarray, np.ndarray] | None


def rasterise(
    tables: dict,
    disc: tuple[bool, ...],
    g_all: np.ndarray,
    grid: RayGrid,
    outline_cam: np.ndarray,
) -> FrameMaps:
    """Atlas coordinates for a grid posed by ``g_all`` (N, 3 * planes, 3), N = 1 or rows.

    ``tables`` are the atlas tables (:func:`rig.backends.sim.atlas.build_tables`), ``disc``
    which planes are discs, ``outline_cam`` (M, P, K, 3) the planes' outlines in the
    camera frame (:meth:`RayGrid.corners_in_camera`) at the poses of the rows
    :func:`outline_rows` (one pose for N = 1).
    """
    n_rows, width = grid.shape
    step = grid.coarse_step_px
    n_coarse = grid.coarse_dirs.shape[2]
    pose_rows = outline_rows(n_rows if g_all.shape[0] > 1 else 1)
    visible = grid.blocks_seeing(outline_cam, pose_rows)
    # 1. Every plane at the coarse columns (a pixel block's samples: the spans holding it).
    coarse = _Hits((n_rows, n_coarse))
    for i, block in enumerate(visible):
        if block is None:
            continue
        rows, cols = block
        c0 = span_of(cols.start, step)
        c1 = min(n_coarse, span_of(cols.stop - 1, step) + 2)
        g = g_all[:, 3 * i : 3 * i + 3]
        q = (g if g.shape[0] == 1 else g[rows]) @ grid.coarse_dirs[rows, :, c0:c1]
        coarse.add(i, disc[i], (rows, slice(c0, c1)), q[:, 0], q[:, 1], q[:, 2])
    # 2. Spans to evaluate at every pixel, against every plane: the two ends see different
    #    planes, or a plane could hide between them (a narrow chord).
    exact = coarse.index[:, 1:] != coarse.index[:, :-1]
    exact |= _spans_a_plane_could_hide_in(n_coarse - 1, visible, grid, outline_cam, pose_rows)
    # 3. The homogeneous coordinates interpolated along each row (module docstring).
    q_coarse = coarse.atlas_q(tables)
    full = [
        cv2.resize(q_coarse[k], (n_coarse * step, n_rows), interpolation=cv2.INTER_LINEAR)[
            :, step : step + width
        ]
        for k in range(3)
    ]
    map_x = cv2.divide(full[0], full[2])
    map_y = cv2.divide(full[1], full[2])
    # 4. The exact spans, pixel by pixel.
    span_rows, span_index = np.nonzero(exact)
    cols = span_index[:, None] * step - step // 2 + np.arange(step)  # (spans, step)
    led = tables["led_index"]
    led_rows: list[np.ndarray] = []
    led_cols: list[np.ndarray] = []
    if led is not None:  # the LED's pixels: its uniform spans, then its exact pixels
        uniform_rows, uniform_spans = np.nonzero(
            (coarse.index[:, :-1] == led) & (coarse.index[:, 1:] == led) & ~exact
        )
        uniform_cols = uniform_spans[:, None] * step - step // 2 + np.arange(step)
        in_image = (uniform_cols >= 0) & (uniform_cols < width)
        led_rows.append(np.broadcast_to(uniform_rows[:, None], uniform_cols.shape)[in_image])
        led_cols.append(uniform_cols[in_image])
    if span_rows.size:
        fine_x, fine_y, fine_led = _exact_spans(
            tables, disc, g_all, grid, span_rows, np.clip(cols, 0, width - 1)
        )
        inside_image = (cols >= 0) & (cols < width)
        rows_px = np.broadcast_to(span_rows[:, None], cols.shape)[inside_image]
        cols = cols[inside_image]
        map_x[rows_px, cols] = fine_x[inside_image]
        map_y[rows_px, cols] = fine_y[inside_image]
        fine_led = fine_led[inside_image]
        led_rows.append(rows_px[fine_led])
        led_cols.append(cols[fine_led])
    led_pixels = (np.concatenate(led_rows), np.concatenate(led_cols)) if led is not None else None
    return FrameMaps(map_x, map_y, led_pixels)


def outline_rows(n_poses: int) -> np.ndarray:
    """Rows at whose poses a frame of ``n_poses`` row poses projects the planes' outlines.

    Every ``OUTLINE_ROW_STRIDE``-th row and the last (at the trajectory presets' peak
    rates the outlines move by a pixel at most between them: the legged gait's 0.25 px
    per row at 640x400 with a 20 ms readout); ``[0]`` for one pose.
    """
    return np.unique(np.append(np.arange(0, n_poses, OUTLINE_ROW_STRIDE), n_poses - 1))


def span_of(column: float | np.ndarray, step: int) -> np.ndarray:
    """The span (between coarse samples ``j`` and ``j + 1``) that holds pixel ``column``."""
    return np.floor((np.asarray(column) + step // 2) / step).astype(np.int64)


def _exact_spans(
    tables: dict,
    disc: tuple[bool, ...],
    g_all: np.ndarray,
    grid: RayGrid,
    span_rows: np.ndarray,
    cols: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Atlas x, y and LED flag (spans, step) of the pixels ``cols`` (spans, step) of rows
    ``span_rows``, every plane at every pixel (the reference's way).

    All planes at once: ``q`` (spans, step, 3 * planes) is one batched matmul of each
    span's rays with its row's ``G``; then the nearest plane whose outline holds the hit
    (the first on a tie, as in the z-buffer).
    """
    n_spans = span_rows.size
    d = grid.dirs_by_pixel[span_rows[:, None] * grid.shape[1] + cols]  # (spans, step, 3)
    g = g_all.transpose(0, 2, 1)  # (N, 3, 3P)
    g = np.broadcast_to(g, (n_spans,) + g.shape[1:]) if g.shape[0] == 1 else g[span_rows]
    q = (d @ g).reshape(cols.size, -1, 3)  # (pixels, planes, 3)
    q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2]
    inside = np.maximum(np.abs(q1), np.abs(q2)) <= q3
    discs = np.flatnonzero(disc)
    if discs.size:
        c1, c2, c3 = q1[:, discs], q2[:, discs], q3[:, discs]
        inside[:, discs] = c1 * c1 + c2 * c2 <= c3 * c3
    key = np.where(inside, q3, NO_HIT_Q3)
    nearest = key.argmax(axis=1)[:, None]
    hit = np.take_along_axis(key, nearest, axis=1)[:, 0] > NO_HIT_Q3
    index = np.where(hit, nearest[:, 0] + 1, 0).astype(np.uint8)
    q1, q2 = (np.take_along_axis(c, nearest, axis=1)[:, 0] for c in (q1, q2))
    q3 = np.where(hit, np.take_along_axis(q3, nearest, axis=1)[:, 0], np.float32(1.0))
    map_x = (tables["scale_x"][index] * q1 + tables["offset_x"][index] * q3) / q3
    map_y = (tables["scale_y"][index] * q2 + tables["offset_y"][index] * q3) / q3
    led = tables["led_index"]
    is_led = index == (led if led is not None else -1)
    return map_x.reshape(cols.shape), map_y.reshape(cols.shape), is_led.reshape(cols.shape)


class _Hits:
    """A z-buffer of per-plane hits: the nearest plane's ``q`` and index per sample."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.q3 = np.full(shape, NO_HIT_Q3, dtype=np.float32)
        self.q1 = np.zeros(shape, dtype=np.float32)
        self.q2 = np.zeros(shape, dtype=np.float32)
        self.index = np.zeros(shape, dtype=np.uint8)  # 0 = background, i + 1 = plane i

    def add(
        self,
        plane: int,
        disc: bool,
        region: tuple,
        q1: np.ndarray,
        q2: np.ndarray,
        q3: np.ndarray,
    ) -> None:
        """Take plane ``plane``'s hits over ``region`` where they are inside and nearest."""
        inside = q1 * q1 + q2 * q2 <= q3 * q3 if disc else np.maximum(np.abs(q1), np.abs(q2)) <= q3
        take = inside & (q3 > self.q3[region])
        for source, target in ((q3, self.q3), (q1, self.q1), (q2, self.q2)):
            _copy_where(source, take, target, region)
        _copy_where(np.full(take.shape, plane + 1, dtype=np.uint8), take, self.index, region)

    def atlas_q(self, tables: dict) -> np.ndarray:
        """Homogeneous atlas coordinates (3, ...) float32: ``sx q1 + ox q3, sy q2 + oy q3, q3``.

        A miss gets ``q3 = 1`` and the background's offset, far outside the atlas.
        """
        q3 = np.where(self.index == 0, np.float32(1.0), self.q3)
        out = np.empty((3,) + self.index.shape, dtype=np.float32)
        for axis, q in ((0, self.q1), (1, self.q2)):
            name = "xy"[axis]
            scale = lookup(self.index, tables[f"scale_{name}"])
            out[axis] = scale * q + lookup(self.index, tables[f"offset_{name}"]) * q3
        out[2] = q3
        return out


def _copy_where(source: np.ndarray, mask: np.ndarray, target: np.ndarray, region: tuple) -> None:
    """``target[region][mask] = source[mask]`` in place."""
    cv2.copyTo(source, mask.view(np.uint8), target[region])


def _spans_a_plane_could_hide_in(
    n_spans: int,
    visible: list[tuple[slice, slice] | None],
    grid: RayGrid,
    outline_cam: np.ndarray,
    pose_rows: np.ndarray,
) -> np.ndarray:
    """(rows, spans) True where a plane could fall between a span's two samples.

    That needs its chord in that row to be narrower than two spans (a thin plane, or next
    to its top or bottom). Each plane's chord in each row comes from its projected outline
    (a rectangle's edges in 8 straight pieces each, a polygon around a disc): the spans a
    narrow chord covers, one more on each side, and the rows next to them are marked.
    A plane reaching behind the camera is large and is left out.
    """
    n_rows = grid.shape[0]
    step = grid.coarse_step_px
    marked = np.zeros((n_rows, n_spans), dtype=bool)
    px = grid.corner_pixels(outline_cam)  # (N', P, K, 2); nan behind the camera
    planes = [
        i for i, block in enumerate(visible) if block is not None and np.all(np.isfinite(px[:, i]))
    ]
    if not planes:
        return marked
    lo, hi = _chords(px[:, planes], pose_rows, n_rows)
    seen = np.isfinite(lo) & np.isfinite(hi) & (hi > -step) & (lo < (n_spans + 1) * step)
    # Narrow chords: the spans from lo to hi, one more either side.
    narrow = seen & (hi - lo < 2 * step)
    narrow[1:] |= narrow[:-1]
    narrow[:-1] |= narrow[1:]
    r_idx, p_idx = np.nonzero(narrow & np.isfinite(lo) & np.isfinite(hi))
    first = span_of(lo[r_idx, p_idx], step) - 1
    last = span_of(hi[r_idx, p_idx], step) + 1
    for offset in range(5):  # a chord under two spans covers at most three, plus the margins
        span = first + offset
        ok = (span <= last) & (span >= 0) & (span < n_spans)
        marked[r_idx[ok], span[ok]] = True
    return marked


def _chords(
    outlines_px: np.ndarray, pose_rows: np.ndarray, n_rows: int
) -> tuple[np.ndarray, np.ndarray]:
    """Leftmost and rightmost x (rows, P) where each row crosses each closed outline.

    ``outlines_px`` (M, P, K, 2) at the poses of rows ``pose_rows`` (M,); each pose
    stands for the rows from its own to the next one's (the last pose, if it is not the
    only one, stands for the last row alone). Only the pieces a row crosses are
    evaluated, at ``x0 + t (x1 - x0)``, ``t = (row - y0) / (y1 - y0)`` in [0, 1]; a row
    crossing none gets inf and -inf.
    """
    n_poses, n_planes, n_points = outlines_px.shape[:3]
    x0, y0 = outlines_px[..., 0], outlines_px[..., 1]
    x1, y1 = np.roll(x0, -1, -1), np.roll(y0, -1, -1)  # each point's piece to the next one
    own_first = pose_rows.reshape(-1, 1, 1)
    own_last = np.append(pose_rows[1:] - 1, n_rows - 1)
    first = np.maximum(np.ceil(np.minimum(y0, y1)), own_first)
    last = np.minimum(np.floor(np.maximum(y0, y1)), own_last.reshape(-1, 1, 1))
    count = np.where(y1 != y0, np.clip(last - first + 1, 0, None), 0).astype(np.int64).ravel()
    piece = np.repeat(np.arange(count.size), count)
    starts = np.cumsum(count) - count
    row = first.ravel()[piece] + (np.arange(piece.size) - starts[piece])
    x0, y0, x1, y1 = (v.ravel()[piece] for v in (x0, y0, x1, y1))
    x = x0 + (row - y0) / (y1 - y0) * (x1 - x0)
    at = (row.astype(np.int64), piece // n_points % n_planes)
    lo = np.full((n_rows, n_planes), np.inf)
    hi = np.full((n_rows, n_planes), -np.inf)
    np.minimum.at(lo, at, x)
    np.maximum.at(hi, at, x)
    return lo, hi
