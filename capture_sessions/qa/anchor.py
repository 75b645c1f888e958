"""The anchor row of a pixel-aligned RS/GS pair, estimated from the pixels alone.

Under motion, RS row ``y`` was exposed ``(y - k)`` line times away from the GS frame, so
the displacement from RS to GS content is ``v(x, y) * (k - y)``: zero at the anchor row
``k`` and changing sign across it (docs/timing-model.md, "Checking an anchor from the
pixels"). The image velocity ``v`` varies over the image (depth layers with their own
parallax, forward motion around the focus of expansion, rotation), so one per-row curve
can cancel or cross zero elsewhere. The estimator therefore:

1. measures dense flow (DIS, cheapest preset, patches ``FIRST_PASS_PATCH_STRIDE_PX``
   apart) on the half-size copy of a copy reduced to ``WORK_LONG_SIDE_PX``, one pyramid
   level less deep (the same finest level as DIS on the reduced copy, at less cost), and
   averages each component in cells (``STRIPS`` column strips by row bins of 4 reduced
   rows) over the pixels textured in both images;
2. fits, for every candidate ``k``, each strip's and component's curve with
   ``(y - k) * (a + b * y)``: one zero shared by all curves, a velocity per curve that may
   change linearly down the image; Tukey weights from that fit drop cells where the flow
   failed;
3. fits the same model again to the cells near that row only (a window of
   ``LOCAL_WINDOW_SHARE`` of the height): a second depth layer, a velocity that is not
   linear down the image, or far rows where DIS lost large displacements bias the
   whole-image fit but hardly the local one. Other minima of the whole-image fit nearly as
   low are fitted locally too (the most confident local fit wins, and a rival's
   confidence is taken off the winner's). The local fit's least residual, refined by a
   parabola, is the anchor row;
4. spends more only where that is not enough. A fit below ``PRECISE_ABOVE_CONFIDENCE``
   under motion beyond ``STRONG_MOTION_SHARE`` of the width is followed: DIS again from
   the displacement field the fit predicts, up to ``STRONG_MOTION_PASSES`` times (coarse
   to fine), the most confident fit kept. One still not confident has every cell
   corrected by Lucas-Kanade on the reduced copy (DIS cells are about a tenth of a pixel
   off: as much as the whole displacement of a slow pair, and enough to make a fit look
   confident when it is not) and is fitted again; that fit is the estimate. A confident
   fit under motion beyond ``FOLLOW_ABOVE_SHARE`` keeps its row, but its flow is
   measured again from the field it predicts: DIS from zero loses the far rows, which
   the motion statistics need.

``confidence`` (0..1) is the share of the local displacement the model explains times
``1 - exp(-s / CONFIDENCE_SEPARATION)``, where ``s`` is how much worse the local fit gets
``CONFIDENCE_TOLERANCE`` (3 %) of the height away from its row, in units of its residual
per cell (the side inside the image that fits better); 0 when the local fit ends at the
edge of its reach. Calibrated against measured errors (docs/qa-and-export.md, "How well
it does"): of the estimates the QA compares (confidence 0.25 or more), all of the
project's synthetic large-motion set and 24 of 25 public pairs are within 3 % of the
height.

Rows are in the pair's own pixels (the dataset image): 0 is the top row, the anchor
fraction is ``anchor_row / (H - 1)`` (the middle scanline of H rows is fraction 0.5).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

WORK_LONG_SIDE_PX = 320  # the flow is measured on a copy this long at most
GRID_STEP_PX = 2  # the cells, texture and motion samples use a half-size grid
STRIPS = 6  # column strips; each has its own velocity profile
BIN_ROWS = 2  # grid rows per row bin (4 rows of the reduced copy)
MIN_CELL_SAMPLES = 4  # textured grid pixels a cell needs
MIN_TEXTURE_GRADIENT = 40.0  # Sobel magnitude (grey levels), half-size copy, 3x3 mean
MIN_TEXTURED_SHARE = 0.03  # share of textured pixels below which there is no estimate
MIN_VALID_BIN_SHARE = 0.5  # share of row bins with texture needed (no extrapolation)
MIN_MOTION_PX = 0.5  # displacement (pair px: 95th percentile, and modelled) needed
CANDIDATE_MARGIN = 0.1  # candidate rows extend this share of the height beyond the image
CANDIDATES = 121
TUKEY_SCALE = 4.685  # residuals beyond this many robust sigmas get no weight
MIN_SIGMA_PX = 0.02  # floor of the robust residual scale (reduced px)
LOCAL_WINDOW_SHARE = 0.35  # the local fit weighs cells within this share of the height
LOCAL_REACH_SHARE = 0.1  # and moves the row by this share of the height at most
LOCAL_RECENTRES = 1  # a local fit ending at the edge of its reach is fitted again there
BASIN_RSS_RATIO = 1.25  # other minima of the whole-image fit this close to its least
BASIN_SEPARATION_SHARE = 0.1  # and this far apart (of the height) are fitted locally too
MAX_BASINS = 3
CONFIDENCE_TOLERANCE = 0.03  # the confidence is that the anchor is this close (of the height)
CONFIDENCE_SEPARATION = 320.0  # residual increase (per-cell residuals) for 1 - 1/e
PRECISE_ABOVE_CONFIDENCE = 0.6  # a fit less confident is followed and corrected (step 4)
LK_ITERATIONS = 2  # Lucas-Kanade corrections of the cell displacements
LK_ROW_STEP_PX = 2  # they measure every other row of the reduced copy
LK_REGULARISATION = 1.0  # added to each cell's normal matrix (grey levels^2)
FOLLOW_ABOVE_SHARE = 0.2  # modelled displacement (of the width) whose flow is re-measured:
# about one patch at DIS's coarsest level, which DIS from zero does not reach beyond
STRONG_MOTION_SHARE = 0.03  # and, when the fit is not confident, followed
STRONG_MOTION_PASSES = 2  # DIS runs at most, each started from the previous fit's field
CONVERGED_ROW_SHARE = 0.01  # a pass moving the anchor less (of the height)
CONVERGED_SPREAD_SHARE = 0.05  # and the modelled displacement less (of itself) is the last
DIS_PRESET = cv2.DISOPTICAL_FLOW_PRESET_FAST  # ``flow_px``'s default (the preview's flow)
FIRST_PASS_PRESET = cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST  # the first, cheapest pass
FIRST_PASS_PATCH_STRIDE_PX = 5  # its patches (the preset's 4; 6 loses confident pairs)
FOLLOW_PRESET = cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST  # the passes from a predicted field

TOO_LITTLE_TEXTURE = "too little texture"
TOO_LITTLE_MOTION = "too little motion"


@dataclass(frozen=True)
class AnchorEstimate:
    """What the pixels say about a pair's anchor row (pair pixels, subpixel)."""

    anchor_row: float | None
    anchor_fraction: float | None
    confidence: float  # 0..1, calibrated: see the module docstring
    motion_px: float  # 95th percentile of the RS-to-GS displacement over textured pixels
    reason: str | None  # why there is no estimate (``TOO_LITTLE_*``), None with one

    def as_json(self) -> dict[str, float | str | None]:
        """JSON-ready dict; ``reason`` only when there is no estimate."""
        out: dict[str, float | str | None] = {
            "anchor_fraction": self.anchor_fraction,
            "anchor_row": self.anchor_row,
            "confidence": self.confidence,
            "motion_px": self.motion_px,
        }
        if self.reason is not None:
            out["reason"] = self.reason
        return out


def to_luma(image: np.ndarray) -> np.ndarray:
    """uint8 (H, W) luma of a mono, RGB or RGBA image (alpha dropped; 16 bit scaled)."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ValueError(f"expected a uint8 or uint16 image, got {image.dtype}")
    if image.ndim == 2:
        return image
    if image.shape[2] == 1:
        return image[..., 0]
    return cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_RGB2GRAY)


def reduce_for_flow(luma: np.ndarray) -> tuple[np.ndarray, float]:
    """The copy the flow is measured on, and its scale (reduced px per pair px)."""
    height, width = luma.shape
    scale = min(1.0, WORK_LONG_SIDE_PX / max(height, width))
    if scale == 1.0:
        return luma, 1.0
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(luma, size, interpolation=cv2.INTER_AREA), size[1] / height


def flow_px(
    rs_luma: np.ndarray,
    gs_luma: np.ndarray,
    preset: int = DIS_PRESET,
    initial: np.ndarray | None = None,
) -> np.ndarray:
    """(H, W, 2) displacement from each RS pixel to the same content in GS (DIS flow).

    ``initial`` (H, W, 2) is the flow DIS starts from (default: zero).
    """
    flow = None if initial is None else np.ascontiguousarray(initial, np.float32)
    return cv2.DISOpticalFlow_create(preset).calc(rs_luma, gs_luma, flow)


def _textured(image: np.ndarray) -> np.ndarray:
    """Pixels of a half-size copy whose neighbourhood has texture enough for flow (bool)."""
    gx, gy = cv2.spatialGradient(image)  # Sobel's 3x3 derivatives, in one pass
    magnitude = cv2.magnitude(gx.astype(np.float32), gy.astype(np.float32))
    return cv2.blur(magnitude, (3, 3)) > MIN_TEXTURE_GRADIENT


def _half(image: np.ndarray) -> np.ndarray:
    """The half-size copy (area average; a last odd row or column dropped)."""
    height, width = image.shape[0] // GRID_STEP_PX, image.shape[1] // GRID_STEP_PX
    whole = image[: height * GRID_STEP_PX, : width * GRID_STEP_PX]
    return cv2.resize(whole, (width, height), interpolation=cv2.INTER_AREA)


def _grid(flow: np.ndarray) -> np.ndarray:
    """Every ``GRID_STEP_PX``-th pixel of every ``GRID_STEP_PX``-th row of a flow (of the
    whole steps; contiguous), copied by OpenCV's nearest-neighbour resize (several times
    faster than NumPy's strided copy)."""
    step = GRID_STEP_PX
    rows, columns = flow.shape[0] // step, flow.shape[1] // step
    whole = flow[: rows * step, : columns * step]
    return cv2.resize(whole, (columns, rows), interpolation=cv2.INTER_NEAREST)


class _Cells:
    """The cell grid: ``bins`` row bins by ``STRIPS`` column strips of ``rows`` by
    ``columns`` pixels of some image, from its top left corner."""

    def __init__(self, bins: int, rows: int, columns: int) -> None:
        self.bins, self.rows, self.columns = bins, rows, columns
        self.shape = (bins * rows, STRIPS * columns)  # the image rows and columns covered

    def sums(self, planes: np.ndarray) -> np.ndarray:
        """(channels, bins, STRIPS) sums over each cell of (channels, *shape) planes
        (block means by OpenCV's area resize: faster than NumPy's sums over axes)."""
        channels = planes.shape[0]
        flat = planes.reshape(channels * self.shape[0], self.shape[1])
        means = cv2.resize(flat, (STRIPS, channels * self.bins), interpolation=cv2.INTER_AREA)
        return means.reshape(channels, self.bins, STRIPS) * np.float32(self.rows * self.columns)


@lru_cache(maxsize=16)
def _cells(bins: int, rows: int, columns: int) -> _Cells:
    """The cell grid of that size (one per image size)."""
    return _Cells(bins, rows, columns)


@lru_cache(maxsize=16)
def _pixel_grid(height: int, width: int, row_step: int) -> np.ndarray:
    """(height, width, 2) float32 (x, y) of every pixel of every ``row_step``-th row."""
    xs, ys = np.meshgrid(
        np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32) * row_step
    )
    grid = np.dstack([xs, ys])
    grid.flags.writeable = False
    return grid


@dataclass(frozen=True)
class _Pair:
    """The reduced pair as every pass reuses it: the copies DIS measures, texture, cells."""

    rs: np.ndarray  # uint8, the reduced copies
    gs: np.ndarray
    rs_half: np.ndarray  # uint8, their half-size copies (the grid's pixels)
    gs_half: np.ndarray
    textured: np.ndarray  # bool, the grid pixels textured in both images
    cells: _Cells  # over the grid
    counts: np.ndarray  # (bins, STRIPS) textured grid pixels per cell
    weights: np.ndarray  # (*cells.shape, 2) float32 ``textured`` cropped to the cells
    per_sample: np.ndarray  # (bins, STRIPS, 1) a cell's pixels over its textured ones (NaN
    # under ``MIN_CELL_SAMPLES``): turns a cell's mean over all its pixels into one over those
    count_weights: np.ndarray  # (bins, STRIPS, 2) how much a cell of DIS flow counts


def _prepare(rs_small: np.ndarray, gs_small: np.ndarray) -> _Pair:
    """Texture on the half-size copies and the cell grid."""
    rs_half, gs_half = _half(rs_small), _half(gs_small)
    textured = _textured(rs_half) & _textured(gs_half)
    grid_rows, grid_columns = textured.shape
    rows = min(BIN_ROWS, grid_rows)
    cells = _cells(grid_rows // rows, rows, grid_columns // STRIPS)
    height, width = cells.shape
    weights = textured[:height, :width].astype(np.float32)
    counts = cells.sums(weights[None])[0]
    cell_pixels = cells.rows * cells.columns
    per_sample = np.where(counts >= MIN_CELL_SAMPLES, cell_pixels / np.maximum(counts, 1), np.nan)
    count_weights = np.repeat(np.sqrt(counts)[..., None], 2, axis=2)
    return _Pair(rs_small, gs_small, rs_half, gs_half, textured, cells, counts,
                 cv2.merge([weights, weights]), per_sample[..., None].astype(np.float32),
                 count_weights)  # fmt: skip


_thread_dis = threading.local()  # each thread's DIS instances (a DIS calc is not thread-safe)


def _grid_dis(preset: int, patch_stride_px: int | None) -> cv2.DISOpticalFlow:
    """This thread's DIS of ``preset`` one pyramid level less deep (and with patches
    ``patch_stride_px`` apart if given), made once: a calc keeps no state from the last
    one, and reusing the instance saves its set-up and buffers per pair."""
    instances = _thread_dis.__dict__.setdefault("instances", {})
    dis = instances.get((preset, patch_stride_px))
    if dis is None:
        dis = cv2.DISOpticalFlow_create(preset)
        dis.setFinestScale(max(0, dis.getFinestScale() - 1))
        if patch_stride_px is not None:
            dis.setPatchStride(patch_stride_px)
        instances[(preset, patch_stride_px)] = dis
    return dis


def _grid_flow(pair: _Pair, preset: int, initial_px: np.ndarray | None = None,
               patch_stride_px: int | None = None) -> np.ndarray:  # fmt: skip
    """(h // 2, w // 2, 2) flow (reduced px) at the grid's pixels: DIS of the half-size
    copies, one pyramid level less deep than ``preset`` (its finest level is the same
    image, so the flow is the same without the cost of a full-size level). It starts from
    ``initial_px`` (the same shape and units) if given, else from zero; patches are
    ``patch_stride_px`` apart if given, else as the preset has them."""
    dis = _grid_dis(preset, patch_stride_px)
    start = None
    if initial_px is not None:
        start = np.ascontiguousarray(initial_px * np.float32(1 / GRID_STEP_PX), np.float32)
    flow = dis.calc(pair.rs_half, pair.gs_half, start)
    flow *= np.float32(GRID_STEP_PX)
    return flow


def cell_means(grid_flow: np.ndarray, pair: _Pair) -> np.ndarray:
    """(bins, STRIPS, 2) mean flow (reduced px) per cell over the textured pixels of a
    flow sampled on the grid (``_grid``); NaN in cells under ``MIN_CELL_SAMPLES``."""
    cells = pair.cells
    height, width = cells.shape
    weighted = cv2.multiply(grid_flow[:height, :width], pair.weights)
    means = cv2.resize(weighted, (STRIPS, cells.bins), interpolation=cv2.INTER_AREA)
    return means * pair.per_sample


class _CellRefiner:
    """Lucas-Kanade on whole cells of the reduced copy, on every ``LK_ROW_STEP_PX``-th row.

    Inverse compositional: the RS derivatives and each cell's normal matrix are computed
    once; each correction warps the GS by the cells' displacements and sums three
    products per cell. The GS is matched to the RS in gain and offset over the image and
    each cell's own brightness offset is left out of its sums, so another camera's
    response does not bias the correction.
    """

    def __init__(self, pair: _Pair) -> None:
        grid, step = pair.cells, LK_ROW_STEP_PX
        self.cells = cells = _cells(grid.bins, grid.rows * GRID_STEP_PX // step,
                                    grid.columns * GRID_STEP_PX)  # fmt: skip
        height, width = cells.shape
        rs, gs = pair.rs.astype(np.float32), pair.gs.astype(np.float32)
        rs_mean, rs_std = (float(v[0, 0]) for v in cv2.meanStdDev(rs))
        gs_mean, gs_std = (float(v[0, 0]) for v in cv2.meanStdDev(gs))
        gain = rs_std / max(gs_std, 1e-3)
        self.gs = cv2.addWeighted(gs, gain, gs, 0.0, rs_mean - gain * gs_mean)
        # The measured rows are 0, 2, 4, ...: grid row r covers reduced rows 2r and 2r + 1.
        size = (pair.textured.shape[1] * GRID_STEP_PX, height)
        textured = pair.textured[: height * step // GRID_STEP_PX].view(np.uint8)
        valid = cv2.resize(textured, size, interpolation=cv2.INTER_NEAREST)[:, :width]
        self.valid = valid.astype(np.float32)
        # Views, not copies: the cells end at or above the last row, so every measured row
        # has one below it.
        rows = rs[: height * step : step, :width]
        below = rs[1 : height * step : step, :width]
        above = rs[np.maximum(np.arange(height) * step - 1, 0), :width]
        planes = np.empty((6, height, width), np.float32)  # 1, gx, gy, gx^2, gy^2, gx gy
        planes[0] = self.valid
        planes[1, :, [0, -1]] = 0.0
        planes[1, :, 1:-1] = 0.5 * (rows[:, 2:] - rows[:, :-2])
        planes[1] *= self.valid
        planes[2] = 0.5 * (below - above) * self.valid
        self.gx, self.gy = planes[1].copy(), planes[2].copy()
        np.multiply(self.gx, self.gx, out=planes[3])
        np.multiply(self.gy, self.gy, out=planes[4])
        np.multiply(self.gx, self.gy, out=planes[5])
        sums = cells.sums(planes)
        self.rs = rows * self.valid
        self.count = np.maximum(sums[0], 1.0)
        self.mean_gx, self.mean_gy = sums[1] / self.count, sums[2] / self.count
        gxx = sums[3] - self.count * self.mean_gx**2 + LK_REGULARISATION
        gyy = sums[4] - self.count * self.mean_gy**2 + LK_REGULARISATION
        gxy = sums[5] - self.count * self.mean_gx * self.mean_gy
        det = gxx * gyy - gxy * gxy
        self.inverse = (gyy / det, -gxy / det, gxx / det)  # of each cell's normal matrix
        # How much each corrected cell counts: the square root of the inverse variance of
        # its correction per component (up to the noise), as DIS cells count by their size.
        self.weights = np.sqrt(np.maximum(np.stack([det / gyy, det / gxx], axis=-1), 0.0))
        self.pixels = _pixel_grid(height, width, step)
        self.products = np.empty((3, height, width), np.float32)

    def refine(self, cells_px: np.ndarray) -> np.ndarray:
        """(bins, STRIPS, 2) cell displacements (reduced px) after ``LK_ITERATIONS``
        corrections; NaN stays NaN."""
        height, width = self.cells.shape
        d = np.nan_to_num(cells_px).astype(np.float32)
        ixx, ixy, iyy = self.inverse
        error, gxe, gye = self.products
        for _ in range(LK_ITERATIONS):
            field = cv2.resize(d, (width, height), interpolation=cv2.INTER_NEAREST)
            warped = cv2.remap(self.gs, self.pixels + field, None, cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
            np.multiply(warped, self.valid, out=error)
            np.subtract(self.rs, error, out=error)
            np.multiply(self.gx, error, out=gxe)
            np.multiply(self.gy, error, out=gye)
            sums = self.cells.sums(self.products)
            mean_error = sums[0] / self.count
            bx = sums[1] - self.count * self.mean_gx * mean_error
            by = sums[2] - self.count * self.mean_gy * mean_error
            d[..., 0] += ixx * bx + ixy * by
            d[..., 1] += ixy * bx + iyy * by
        return np.where(np.isfinite(cells_px), d, np.nan)


def _median(values: np.ndarray) -> float:
    """The median of a 1-D array (``np.median``'s value, by partition: no sort, less overhead)."""
    n = values.size
    low, high = (n - 1) // 2, n // 2
    part = np.partition(values, (low, high))
    return 0.5 * (float(part[low]) + float(part[high]))


@dataclass(frozen=True)
class _Design:
    """What the fit's sums over bins need, computed once per image size.

    With ``u = y - k`` and ``z = y / H - 0.5`` the sums are polynomials in the candidate
    row ``k``: ``sum w u^2 = sum w y^2 - 2 k sum w y + k^2 sum w``, and so on. So the bins
    are summed once per fit into moments, which are then evaluated at every candidate.
    """

    centres: np.ndarray  # (bins,) bin centre rows ``y`` (reduced rows)
    slopes: np.ndarray  # (bins,) ``z``
    candidates: np.ndarray  # (K,) candidate rows ``k``, a little beyond the image either side
    weight_basis: np.ndarray  # (bins, 9): [1, y, y^2] times 1, z, z^2 (for u^2, u^2 z, u^2 z^2)
    data_basis: np.ndarray  # (bins, 4): [1, y] times 1, z (for u, u z)
    windows: np.ndarray  # (K, bins) the local fit's tricube weights around each candidate
    square_powers: np.ndarray  # (3, K): k^2, -2k, 1
    linear_powers: np.ndarray  # (2, K): -k, 1


@lru_cache(maxsize=16)
def _design(height: int, bins: int, bin_rows: int) -> _Design:
    """The design of ``bins`` bins of ``bin_rows`` reduced rows each over ``height`` rows."""
    y = np.arange(bins) * bin_rows + (bin_rows - 1) / 2
    z = y / height - 0.5
    margin = CANDIDATE_MARGIN * height
    k = np.linspace(-margin, height - 1 + margin, CANDIDATES)
    powers = np.stack([np.ones_like(y), y, y * y], axis=1)  # (bins, 3)
    weight_basis = np.hstack([powers, powers * z[:, None], powers * (z * z)[:, None]])
    data_basis = np.hstack([powers[:, :2], powers[:, :2] * z[:, None]])
    square_powers = np.stack([k * k, -2 * k, np.ones_like(k)])
    linear_powers = np.stack([-k, np.ones_like(k)])
    near = np.abs(y[None, :] - k[:, None]) / (LOCAL_WINDOW_SHARE * height)
    windows = np.maximum(1.0 - near**3, 0.0) ** 3
    return _Design(y, z, k, weight_basis, data_basis, windows, square_powers, linear_powers)


@dataclass(frozen=True)
class _Profile:
    """The fit ``(y - k)(a + b z)`` of every curve at every candidate row ``k``: the
    weighted residual (K,) and the sums its coefficients come from (curves, K)."""

    total: float  # the weighted sum of squares of the data (what no fit explains)
    rss: np.ndarray
    s11: np.ndarray
    s12: np.ndarray
    s22: np.ndarray
    r1: np.ndarray
    r2: np.ndarray
    det: np.ndarray

    def model_at(self, design: _Design, index: int) -> np.ndarray:
        """(curves, bins) displacement the fit at candidate ``index`` predicts."""
        i = index
        a = (self.s22[:, i] * self.r1[:, i] - self.s12[:, i] * self.r2[:, i]) / self.det[:, i]
        b = (self.s11[:, i] * self.r2[:, i] - self.s12[:, i] * self.r1[:, i]) / self.det[:, i]
        u = design.centres - design.candidates[i]
        return a[:, None] * u + b[:, None] * (u * design.slopes)


def _profile(design: _Design, d: np.ndarray, w: np.ndarray) -> _Profile:
    """The weighted least-squares fit of ``d`` (curves, bins) at every candidate row, from
    moments of the bins (``_Design``)."""
    curves = len(w)
    wd = w * d
    # Moments grouped by sum, so that each sum's curves are contiguous (NumPy's
    # elementwise work on strided views is several times slower).
    squares = (w @ design.weight_basis).reshape(curves, 3, 3).transpose(1, 0, 2)
    s11, s12, s22 = (squares.reshape(3 * curves, 3) @ design.square_powers).reshape(3, curves, -1)
    linears = (wd @ design.data_basis).reshape(curves, 2, 2).transpose(1, 0, 2)
    r1, r2 = (linears.reshape(2 * curves, 2) @ design.linear_powers).reshape(2, curves, -1)
    product = s11 * s22
    det = product - s12 * s12
    det += 1e-9 * product + 1e-300  # a curve without data explains nothing
    explained = (r1 * (s22 * r1 - 2.0 * s12 * r2) + s11 * r2 * r2) / det
    total = float((wd * d).sum())
    return _Profile(total, total - explained.sum(axis=0), s11, s12, s22, r1, r2, det)


def _tukey_weights(residual: np.ndarray, base: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """``base`` times Tukey's biweight of ``residual`` at its robust scale."""
    sigma = 1.4826 * _median(np.abs(residual[seen])) + MIN_SIGMA_PX
    u = residual * (1.0 / (TUKEY_SCALE * sigma))
    return base * np.square(np.maximum(1.0 - u * u, 0.0))


def _separation(row: float, height: int, rss_at: np.ndarray, noise: float) -> float:
    """How much worse (in units of ``noise``) the fit is ``CONFIDENCE_TOLERANCE`` of the
    height from ``row``, on the side that fits better of the sides inside the image;
    ``rss_at`` is the residual at the row and at either side (``_around``)."""
    delta = CONFIDENCE_TOLERANCE * height
    here, before, after = (float(v) for v in rss_at)
    sides = [v for r, v in ((row - delta, before), (row + delta, after))
             if -0.5 <= r <= height - 0.5]  # fmt: skip
    return max(0.0, min(sides) - here) / noise if sides else 0.0


@dataclass(frozen=True)
class _Local:
    """The local fit around one minimum of the whole-image fit."""

    row: float  # reduced rows, clipped to the image
    confidence: float
    index: int  # the best candidate
    at_edge: bool  # the best candidate is the last within reach (not the range's end)
    profile: _Profile  # of the local fit


def _local_fit(design: _Design, d: np.ndarray, robust: np.ndarray, coefficients: int,
               centre: int, height: int) -> _Local:  # fmt: skip
    """The fit of the cells near candidate ``centre`` with the whole-image fit's ``robust``
    weights (module docstring, step 3), and its confidence (``coefficients``: how many the
    fit has, for the degrees of freedom of its residual)."""
    candidates = design.candidates
    step = candidates[1] - candidates[0]
    weights = robust * design.windows[centre]
    reach = max(1, round(LOCAL_REACH_SHARE * height / step))
    low, high = max(0, centre - reach), min(len(candidates), centre + reach + 1)
    profile = _profile(design, d, weights)
    rss = profile.rss
    best = low + int(np.argmin(rss[low:high]))
    row = float(candidates[best])
    if low < best < high - 1:
        before, here, after = rss[best - 1 : best + 2]
        curvature = before - 2 * here + after
        if curvature > 0:
            row += 0.5 * (before - after) / curvature * step
    row = min(max(row, 0.0), height - 1.0)
    at_edge = best in (low, high - 1) and 0 < best < len(candidates) - 1
    if at_edge:
        return _Local(row, 0.0, best, True, profile)
    dof = max(1.0, float(np.count_nonzero(weights)) - coefficients)
    delta = CONFIDENCE_TOLERANCE * height
    rss_at = np.interp((row, row - delta, row + delta), candidates, rss)
    rss_here = max(float(rss_at[0]), 1e-12)
    separation = _separation(row, height, rss_at, rss_here / dof)
    total = profile.total
    explained = min(max(1.0 - rss_here / total, 0.0), 1.0) if total > 0 else 0.0
    confidence = explained * (1.0 - math.exp(-separation / CONFIDENCE_SEPARATION))
    return _Local(row, confidence, best, False, profile)


def _basins(rss: np.ndarray, height: int, step: float) -> list[int]:
    """The candidate index of the whole-image fit's least residual, then other minima
    nearly as low (``BASIN_RSS_RATIO``) at least ``BASIN_SEPARATION_SHARE`` of the height
    apart, best first, ``MAX_BASINS`` at most. The ends of the candidate range count only
    as the least or opposite it (an anchor at one end of the image fits nearly as well at
    the other when the velocity changes down the image)."""
    apart = max(1, round(BASIN_SEPARATION_SHARE * height / step))
    least, last = int(np.argmin(rss)), len(rss) - 1
    limit = BASIN_RSS_RATIO * float(rss[least])
    inner = rss[1:-1]
    minima = np.flatnonzero((inner <= limit) & (inner <= rss[:-2]) & (inner <= rss[2:])) + 1
    if least in (0, last) and rss[last - least] <= limit:
        minima = np.append(minima, last - least)
    chosen = [least]
    for index in minima[np.argsort(rss[minima], kind="stable")].tolist():
        if all(abs(index - other) >= apart for other in chosen):
            chosen.append(index)
    return chosen[:MAX_BASINS]


@dataclass(frozen=True)
class AnchorFit:
    """The fit of the cell displacements (rows and pixels of the reduced copy)."""

    row: float  # clipped to the image
    confidence: float
    spread_px: float  # largest displacement the local fit models over the textured bins
    predicted_px: np.ndarray  # (bins, strips, 2) the local fit's displacement per cell


def fit_anchor_row(cells_px: np.ndarray, weights: np.ndarray, bin_rows: int,
                   height: int) -> AnchorFit:  # fmt: skip
    """Fit every strip's and component's curve with a zero shared at one row: over the
    whole image, then near each of its deepest minima (module docstring, steps 2 and 3).

    ``cells_px`` (bins, strips, 2) in reduced px, NaN where a cell has no texture;
    ``weights`` (bins, strips, 2) how much each cell's components count; bins of
    ``bin_rows`` reduced rows from the top of the ``height`` rows.
    """
    bins, strips, _ = cells_px.shape
    flat = np.ascontiguousarray(cells_px.reshape(bins, strips * 2).T, np.float64)
    seen = np.isfinite(flat)
    d = np.where(seen, flat, 0.0)
    base = np.where(seen, weights.reshape(bins, strips * 2).T, 0.0)
    design = _design(height, bins, bin_rows)
    profile = _profile(design, d, base)
    whole = int(np.argmin(profile.rss))
    robust = _tukey_weights(d - profile.model_at(design, whole), base, seen)
    step = design.candidates[1] - design.candidates[0]
    curves_seen = seen.any(axis=1)
    coefficients = 2 * int(np.count_nonzero(curves_seen)) + 1
    fits = []
    for centre in _basins(profile.rss, height, step):
        local = _local_fit(design, d, robust, coefficients, centre, height)
        for _ in range(LOCAL_RECENTRES):
            if local.at_edge:
                local = _local_fit(design, d, robust, coefficients, local.index, height)
        fits.append(local)
    best = max(fits, key=lambda f: f.confidence)
    rivals = [f.confidence for f in fits if abs(f.row - best.row) > CONFIDENCE_TOLERANCE * height]
    confidence = max(0.0, best.confidence - max(rivals, default=0.0))
    predicted = best.profile.model_at(design, best.index)  # over the whole image
    modelled = predicted[curves_seen]
    spread = float(np.abs(modelled).max()) if modelled.size else 0.0
    cells_predicted = predicted.T.reshape(bins, strips, 2).astype(np.float32)
    return AnchorFit(best.row, confidence, spread, cells_predicted)


def _fit(pair: _Pair, cells_px: np.ndarray, weights: np.ndarray | None = None) -> AnchorFit:
    """``fit_anchor_row`` of cell displacements of ``pair`` (DIS cells by default, which
    count with the square root of their textured pixels)."""
    if weights is None:
        weights = pair.count_weights
    return fit_anchor_row(cells_px, weights, pair.cells.rows * GRID_STEP_PX, pair.rs.shape[0])


def textured_magnitudes(grid_flow: np.ndarray, textured: np.ndarray, scale: float) -> np.ndarray:
    """Flow magnitude (pair px) at the textured pixels of a flow sampled on the grid
    (reduced px; ``scale`` reduced px per pair px)."""
    gx, gy = cv2.split(grid_flow)
    magnitudes = cv2.magnitude(gx, gy)[textured]
    if scale != 1.0:
        magnitudes /= np.float32(scale)
    return magnitudes


def _motion_px(magnitudes_px: np.ndarray) -> float:
    """95th percentile of flow magnitudes (linear interpolation, as ``np.percentile``; 0
    without any), by partition."""
    n = magnitudes_px.size
    if n == 0:
        return 0.0
    position = 0.95 * (n - 1)
    low = int(position)
    part = np.partition(magnitudes_px, low)
    high = float(part[low + 1 :].min()) if low + 1 < n else float(part[low])
    return float(part[low]) + (high - float(part[low])) * (position - low)


def _predicted_grid_flow(pair: _Pair, fit: AnchorFit) -> np.ndarray:
    """The displacement field ``fit`` predicts, at the grid's pixels (reduced px)."""
    height, width = pair.textured.shape
    return cv2.resize(fit.predicted_px, (width, height), interpolation=cv2.INTER_LINEAR)


def _followed(pair: _Pair, grid_flow: np.ndarray, fit: AnchorFit,
              cells: np.ndarray) -> tuple[np.ndarray, AnchorFit, np.ndarray]:  # fmt: skip
    """Under strong motion DIS loses the far rows (displacements of a tenth of the width
    over fine texture), and the fit follows them: the flow measured again from the
    displacement field the fit predicts, up to ``STRONG_MOTION_PASSES`` times (until the
    fit stops changing: ``_converged``). The grid flow, fit and cells of the most confident
    of the fits."""
    best = grid_flow, fit, cells
    for _ in range(STRONG_MOTION_PASSES):
        grid_flow = _grid_flow(pair, FOLLOW_PRESET, _predicted_grid_flow(pair, fit))
        cells = cell_means(grid_flow, pair)
        previous, fit = fit, _fit(pair, cells)
        if fit.confidence > best[1].confidence:
            best = grid_flow, fit, cells
        if _converged(previous, fit, pair.rs.shape[0]):
            break
    return best


def _converged(previous: AnchorFit, fit: AnchorFit, height: int) -> bool:
    """Whether a pass moved the anchor by less than ``CONVERGED_ROW_SHARE`` of the height
    and the modelled displacement by less than ``CONVERGED_SPREAD_SHARE`` of itself."""
    still = abs(fit.row - previous.row) < CONVERGED_ROW_SHARE * height
    grown = abs(fit.spread_px - previous.spread_px) >= CONVERGED_SPREAD_SHARE * fit.spread_px
    return still and not grown


def _corrected(pair: _Pair, cells: np.ndarray) -> AnchorFit:
    """The fit of ``cells`` after the Lucas-Kanade correction of every cell (module
    docstring, step 4), each counting by the precision of its correction."""
    refiner = _CellRefiner(pair)
    return _fit(pair, refiner.refine(cells), refiner.weights)


@dataclass(frozen=True)
class PairAnalysis:
    """The estimate with what it was measured on: the flow and texture at the grid's pixels
    (the half-size copy of the reduced one: its pixel ``i`` is reduced rows or columns
    ``2i`` and ``2i + 1``)."""

    estimate: AnchorEstimate
    grid_flow_px: np.ndarray | None  # (h // 2, w // 2, 2) reduced px; None when not measured
    textured: np.ndarray  # (h // 2, w // 2) bool: the grid pixels with texture
    scale: float  # reduced pixels per pair pixel
    motion_samples_px: np.ndarray  # flow magnitude (pair px) at ``textured_magnitudes``' pixels


def analyse_pair(rs: np.ndarray, gs: np.ndarray, flow: np.ndarray | None = None) -> PairAnalysis:
    """Estimate the anchor row of a pixel-aligned RS/GS pair (mono, RGB or RGBA, same size).

    ``flow`` is the caller's ``flow_px`` of the same luma images, if it has it (images no
    longer than ``WORK_LONG_SIDE_PX``, which are measured unreduced); the preview passes
    its own so that a pair's flow is measured once. A fit that is not confident is
    measured again (module docstring, step 4). No estimate (``anchor_row`` None, with the
    reason) when texture covers too little of the image or of its rows (no extrapolation
    over a textureless half), or when the displacement hardly changes over the image.
    """
    if rs.shape[:2] != gs.shape[:2]:
        raise ValueError(f"RS is {rs.shape[:2]} but GS is {gs.shape[:2]}: not a registered pair")
    height = rs.shape[0]
    rs_small, scale = reduce_for_flow(to_luma(rs))
    gs_small, _ = reduce_for_flow(to_luma(gs))
    pair = _prepare(rs_small, gs_small)
    binned = np.count_nonzero((pair.counts >= MIN_CELL_SAMPLES).any(axis=1)) / len(pair.counts)
    textured_share = np.count_nonzero(pair.textured) / pair.textured.size
    if textured_share < MIN_TEXTURED_SHARE or binned < MIN_VALID_BIN_SHARE:
        no_texture = AnchorEstimate(None, None, 0.0, 0.0, TOO_LITTLE_TEXTURE)
        return PairAnalysis(no_texture, None, pair.textured, scale, np.zeros(0, np.float32))
    if flow is None:
        grid_flow = _grid_flow(pair, FIRST_PASS_PRESET, None, FIRST_PASS_PATCH_STRIDE_PX)
    elif scale != 1.0 or flow.shape != (*rs_small.shape, 2):
        raise ValueError(f"a flow of shape {flow.shape} does not belong to a {rs.shape} pair")
    else:
        grid_flow = _grid(flow)
    samples_px = textured_magnitudes(grid_flow, pair.textured, scale)
    motion_px = _motion_px(samples_px)
    if motion_px < MIN_MOTION_PX:  # still: nothing to fit
        still = AnchorEstimate(None, None, 0.0, motion_px, TOO_LITTLE_MOTION)
        return PairAnalysis(still, grid_flow, pair.textured, scale, samples_px)
    first_flow, cells = grid_flow, cell_means(grid_flow, pair)
    fit = _fit(pair, cells)
    width = rs_small.shape[1]
    if fit.confidence < PRECISE_ABOVE_CONFIDENCE:
        if fit.spread_px > STRONG_MOTION_SHARE * width:
            grid_flow, fit, cells = _followed(pair, grid_flow, fit, cells)
        if fit.confidence < PRECISE_ABOVE_CONFIDENCE:
            fit = _corrected(pair, cells)
    elif fit.spread_px > FOLLOW_ABOVE_SHARE * width:
        # Confident, but DIS from zero lost the far rows, which the motion statistics need.
        grid_flow = _grid_flow(pair, FOLLOW_PRESET, _predicted_grid_flow(pair, fit))
    if grid_flow is not first_flow:
        samples_px = textured_magnitudes(grid_flow, pair.textured, scale)
        motion_px = _motion_px(samples_px)
    if fit.spread_px / scale < MIN_MOTION_PX:
        estimate = AnchorEstimate(None, None, 0.0, motion_px, TOO_LITTLE_MOTION)
    else:
        row = min(max((fit.row + 0.5) / scale - 0.5, 0.0), height - 1.0)
        estimate = AnchorEstimate(row, row / (height - 1), fit.confidence, motion_px, None)
    return PairAnalysis(estimate, grid_flow, pair.textured, scale, samples_px)


def estimate_anchor(
    rs: np.ndarray, gs: np.ndarray, flow: np.ndarray | None = None
) -> AnchorEstimate:
    """The anchor row of a pixel-aligned RS/GS pair (see ``analyse_pair``)."""
    return analyse_pair(rs, gs, flow).estimate
