"""The anchor row of a pixel-aligned RS/GS pair, estimated from the pixels alone.

Under motion, RS row ``y`` was exposed ``(y - k)`` line times away from the GS frame, so
the displacement from RS to GS content is ``v(x, y) * (k - y)``: zero at the anchor row
``k`` and changing sign across it (docs/timing-model.md, "Checking an anchor from the
pixels"). The image velocity ``v`` varies over the image (depth, forward motion around
the focus of expansion, rotation), so a single per-row curve can cancel or cross zero
elsewhere (at the horizon under forward motion). The estimator therefore:

1. measures dense flow (DIS) on a copy reduced to ``WORK_LONG_SIDE_PX``, first with the
   cheapest preset; a fit of confidence below ``REFINE_BELOW_CONFIDENCE`` is measured again
   with the finer ``DIS_PRESET`` (the more confident fit is kept). Under strong motion
   DIS loses the far rows (fine texture, displacements of a tenth of the width), so the
   flow is measured again, ``STRONG_MOTION_PASSES`` times, each starting from the
   displacement field the previous fit predicts, and the most confident fit is kept;
2. takes texture-masked medians of each flow component in cells of ``STRIPS`` column
   strips by row bins, over every ``SAMPLE_STEP_PX``-th pixel and row (DIS flow is
   interpolated from patches a few pixels apart, so the samples lose little);
3. fits, for every candidate ``k`` on a grid, each strip's and component's curve with
   ``(y - k) * (a + b * y)``: the zero at ``k`` shared by all curves, a velocity that may
   change linearly down the image (the ground plane nears, the horizon flips the vertical
   component) per curve; with Huber weights against cells where the flow failed;
4. the ``k`` of least weighted residual, refined by a parabola, is the anchor row.

Rows are in the pair's own pixels (the dataset image): 0 is the top row, the anchor
fraction is ``anchor_row / (H - 1)`` (the middle scanline of H rows is fraction 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

WORK_LONG_SIDE_PX = 320  # the flow is measured on a copy this long at most
STRIPS = 6  # column strips; each has its own velocity profile
SAMPLE_STEP_PX = 2  # cells take every other pixel of every other row (the flow is smooth)
ROW_BIN_PX = 2  # sampled rows per bin (4 rows of the reduced copy)
MIN_CELL_SAMPLES = 4  # textured samples a cell needs for its median
MIN_TEXTURE_GRADIENT = 30.0  # Sobel magnitude (uint8 grey levels) of a textured pixel
MIN_TEXTURED_SHARE = 0.03  # share of textured pixels below which there is no estimate
MIN_VALID_BIN_SHARE = 0.5  # share of row bins with texture needed (no extrapolation)
MIN_MOTION_PX = 1.0  # modelled displacement spread over the image (pair pixels) needed
CANDIDATE_MARGIN = 0.1  # candidate rows extend this share of the height beyond the image
CANDIDATES = 121
HUBER_SCALE = 1.5  # residuals beyond this many robust sigmas are down-weighted
ROBUST_ITERATIONS = 3
STRONG_MOTION_SHARE = 0.03  # modelled displacement (of the width) refined coarse to fine
STRONG_MOTION_PASSES = 3  # refinements at most, each DIS started from the previous fit
CONVERGED_SHARE = 0.01  # a refinement moving the anchor less (of the height) is the last
DIS_PRESET = cv2.DISOPTICAL_FLOW_PRESET_FAST  # the finer passes (and ``flow_px``'s default)
FIRST_PASS_PRESET = cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST  # the first, cheapest pass
REFINE_BELOW_CONFIDENCE = 0.25  # the QA compares no estimate below it (MIN_CONFIDENCE)

TOO_LITTLE_TEXTURE = "too little texture"
TOO_LITTLE_MOTION = "too little motion"


@dataclass(frozen=True)
class AnchorEstimate:
    """What the pixels say about a pair's anchor row (pair pixels, subpixel)."""

    anchor_row: float | None
    anchor_fraction: float | None
    confidence: float  # 0..1: fit quality times how sharply the fit picks its row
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


def textured(rs_luma: np.ndarray) -> np.ndarray:
    """Pixels whose neighbourhood has texture enough for flow (bool, H x W)."""
    gx = cv2.Sobel(rs_luma, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(rs_luma, cv2.CV_32F, 0, 1)
    return cv2.blur(cv2.magnitude(gx, gy), (5, 5)) > MIN_TEXTURE_GRADIENT


def _cell_shape(mask: np.ndarray) -> tuple[int, int, int]:
    """(row bins, rows per bin, columns per strip) of the cell grid over ``mask``."""
    rows_per_bin = min(ROW_BIN_PX, mask.shape[0])
    return mask.shape[0] // rows_per_bin, rows_per_bin, mask.shape[1] // STRIPS


def cell_counts(mask: np.ndarray) -> np.ndarray:
    """Textured pixels per (row bin, strip)."""
    bins, rows_per_bin, cols = _cell_shape(mask)
    cropped = mask[: bins * rows_per_bin, : STRIPS * cols]
    return cropped.reshape(bins, rows_per_bin, STRIPS, cols).sum(axis=(1, 3))


def textured_bin_share(mask: np.ndarray) -> float:
    """Share of row bins with at least one cell of enough texture."""
    return float((cell_counts(mask) >= MIN_CELL_SAMPLES).any(axis=1).mean())


def cell_medians(flow: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median flow per (row bin, strip, component), sample counts, and bin centre rows.

    Returns ``medians`` (bins, strips, 2) with NaN in cells under ``MIN_CELL_SAMPLES``,
    ``counts`` (bins, strips) and ``centres`` (bins,) in rows of ``flow``.
    """
    bins, rows_per_bin, cols = _cell_shape(mask)
    height, width, samples = bins * rows_per_bin, STRIPS * cols, rows_per_bin * cols
    components = flow[:height, :width].transpose(2, 0, 1)  # (2, rows, columns), a view
    values = components.reshape(2, bins, rows_per_bin, STRIPS, cols).transpose(1, 3, 0, 2, 4)
    valid = mask[:height, :width].reshape(bins, rows_per_bin, STRIPS, cols).transpose(0, 2, 1, 3)
    valid = valid.reshape(bins, STRIPS, 1, samples)
    values = np.where(valid, values.reshape(bins, STRIPS, 2, samples), np.float32(np.inf))
    values.sort(axis=-1)  # the masked-out (inf) samples sort last
    counts = valid[:, :, 0].sum(axis=-1)
    n = np.repeat(counts.ravel(), 2)  # per (bin, strip, component): the row of ``ordered``
    ordered = values.reshape(-1, samples)
    cell = np.arange(len(ordered))
    low = ordered[cell, np.maximum(n - 1, 0) // 2].reshape(bins, STRIPS, 2)
    high = ordered[cell, np.minimum(n // 2, samples - 1)].reshape(bins, STRIPS, 2)
    enough = (counts >= MIN_CELL_SAMPLES)[..., None]
    medians = np.where(enough, 0.5 * (low + high), np.nan).astype(np.float32)
    centres = np.arange(bins) * rows_per_bin + (rows_per_bin - 1) / 2
    return medians, counts, centres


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

    weight_basis: np.ndarray  # (bins, 9): [1, y, y^2] times 1, z, z^2 (for u^2, u^2 z, u^2 z^2)
    data_basis: np.ndarray  # (bins, 4): [1, y] times 1, z (for u, u z)
    square_powers: np.ndarray  # (3, K): k^2, -2k, 1
    linear_powers: np.ndarray  # (2, K): -k, 1


def _candidates(height: float) -> np.ndarray:
    """The candidate anchor rows (reduced rows; a little beyond the image either side)."""
    margin = CANDIDATE_MARGIN * height
    return np.linspace(-margin, height - 1 + margin, CANDIDATES)


@lru_cache(maxsize=16)
def _design(height: float, centres_key: bytes) -> _Design:
    """The bases and candidate powers of ``(y - k)(a + b z)`` at every candidate row ``k``
    (``centres_key``: the float64 bytes of the bin centres ``y``; one per image size)."""
    y = np.frombuffer(centres_key)
    z = y / height - 0.5
    k = _candidates(height)
    powers = np.stack([np.ones_like(y), y, y * y], axis=1)  # (bins, 3)
    weight_basis = np.hstack([powers, powers * z[:, None], powers * (z * z)[:, None]])
    data_basis = np.hstack([powers[:, :2], powers[:, :2] * z[:, None]])
    square_powers = np.stack([k * k, -2 * k, np.ones_like(k)])
    return _Design(weight_basis, data_basis, square_powers, np.stack([-k, np.ones_like(k)]))


def _residuals(
    design: _Design, d: np.ndarray, w: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted residual per candidate row of the fit ``(y - k)(a + b z)`` of every curve.

    ``d`` and ``w`` are (curves, bins). Returns residuals (K,) and the coefficients ``a``
    and ``b`` (curves, K).
    """
    curves = len(w)
    squares = (w @ design.weight_basis).reshape(curves * 3, 3) @ design.square_powers
    s11, s12, s22 = squares.reshape(curves, 3, -1).transpose(1, 0, 2)  # (curves, K) each
    wd = w * d
    sums = (wd @ design.data_basis).reshape(curves * 2, 2) @ design.linear_powers
    r1, r2 = sums.reshape(curves, 2, -1).transpose(1, 0, 2)
    det = s11 * s22 - s12 * s12
    det = np.where(np.abs(det) > 1e-9 * np.maximum(s11 * s22, 1e-300), det, np.inf)
    a = (s22 * r1 - s12 * r2) / det
    b = (s11 * r2 - s12 * r1) / det
    rss = (wd * d).sum(axis=1)[:, None] - a * r1 - b * r2  # (curves, K)
    return rss.sum(axis=0), a, b


def _model(k: float, coefficients: np.ndarray, centres: np.ndarray, height: float) -> np.ndarray:
    """(curves, bins) displacement the fit at row ``k`` predicts."""
    u = centres - k
    return coefficients[:, :1] * u + coefficients[:, 1:] * (u * (centres / height - 0.5))


@dataclass(frozen=True)
class AnchorFit:
    """The fit of the cell medians (rows and pixels of the reduced copy)."""

    row: float
    confidence: float
    spread_px: float  # largest modelled displacement over the textured bins
    predicted_px: np.ndarray  # (bins, strips, 2) modelled displacement per cell


def fit_anchor_row(
    medians: np.ndarray, counts: np.ndarray, centres: np.ndarray, height: float
) -> AnchorFit:
    """Fit every strip's and component's curve with a zero shared at one row.

    See the module docstring; Huber re-weighting over ``ROBUST_ITERATIONS``. The confidence
    is the share of the displacement the model explains times how much worse the fit is a
    tenth of the height away.
    """
    bins, strips, _ = medians.shape
    d = np.nan_to_num(medians.reshape(bins, strips * 2).T.astype(np.float64))
    base = np.sqrt(np.repeat(counts.T, 2, axis=0)) * np.isfinite(medians.reshape(bins, -1).T)
    candidates = _candidates(height)
    design = _design(float(height), np.asarray(centres, np.float64).tobytes())
    weights = base
    for iteration in range(ROBUST_ITERATIONS + 1):
        rss, a, b = _residuals(design, d, weights)
        best = int(np.argmin(rss))
        coefficients = np.stack([a[:, best], b[:, best]], axis=-1)  # (curves, 2)
        if iteration == ROBUST_ITERATIONS:
            break
        residual = d - _model(candidates[best], coefficients, centres, height)
        sigma = 1.4826 * _median(np.abs(residual[base > 0])) + 0.05
        weights = base * np.minimum(1.0, HUBER_SCALE * sigma / np.maximum(np.abs(residual), 1e-9))
    k = float(candidates[best])
    if 0 < best < len(candidates) - 1:
        before, here, after = rss[best - 1 : best + 2]
        curvature = before - 2 * here + after
        if curvature > 0:
            k += 0.5 * (before - after) / curvature * (candidates[1] - candidates[0])
    total = float((weights * d * d).sum())
    fit_quality = 1.0 - rss[best] / total if total > 0 else 0.0
    step = max(1, round(0.1 * height / (candidates[1] - candidates[0])))
    neighbours = [rss[i] for i in (best - step, best + step) if 0 <= i < len(rss)]
    sharpness = 1.0 - rss[best] / min(neighbours) if neighbours else 0.0
    confidence = float(np.clip(fit_quality, 0, 1) * np.clip(sharpness, 0, 1))
    predicted = _model(k, coefficients, centres, height)  # (curves, bins)
    seen = predicted[base.any(axis=1)]
    spread = float(np.abs(seen).max()) if seen.size else 0.0
    return AnchorFit(k, confidence, spread, predicted.T.reshape(bins, strips, 2).astype(np.float32))


def _sampled(image: np.ndarray) -> np.ndarray:
    """Every ``SAMPLE_STEP_PX``-th pixel of every ``SAMPLE_STEP_PX``-th row (of the whole
    steps; contiguous): the grid the cells, the texture share and the motion samples use.

    ``image[::2, ::2]`` less a last odd row or column, copied by OpenCV's nearest-neighbour
    resize (several times faster than NumPy's strided copy).
    """
    step = SAMPLE_STEP_PX
    rows, columns = image.shape[0] // step, image.shape[1] // step
    whole = image[: rows * step, : columns * step]
    if image.dtype == bool:
        whole = whole.view(np.uint8)
    grid = cv2.resize(whole, (columns, rows), interpolation=cv2.INTER_NEAREST)
    return grid.view(bool) if image.dtype == bool else grid


def _measure(flow_grid: np.ndarray, mask_grid: np.ndarray, height: int) -> AnchorFit:
    """The fit of the cell medians of a flow sampled on the grid (``_sampled``)."""
    medians, counts, centres = cell_medians(flow_grid, mask_grid)
    return fit_anchor_row(medians, counts, centres * SAMPLE_STEP_PX, height)


def textured_magnitudes(flow_grid: np.ndarray, mask_grid: np.ndarray) -> np.ndarray:
    """Flow magnitude (reduced px) at the textured pixels of the grid (``_sampled``)."""
    magnitude = cv2.magnitude(flow_grid[..., 0].copy(), flow_grid[..., 1].copy())
    return magnitude[mask_grid]


def _motion_px(magnitudes_px: np.ndarray) -> float:
    """95th percentile of flow magnitudes (linear interpolation, as ``np.percentile``; 0
    without any), by partition."""
    n = magnitudes_px.size
    if n == 0:
        return 0.0
    position = 0.95 * (n - 1)
    low = int(position)
    high = min(low + 1, n - 1)
    part = np.partition(magnitudes_px, (low, high))
    return float(part[low] + (part[high] - part[low]) * (position - low))


@dataclass(frozen=True)
class PairAnalysis:
    """The estimate with what it was measured on: the reduced copy's flow and texture."""

    estimate: AnchorEstimate
    flow_px: np.ndarray | None  # (h, w, 2) in reduced pixels; None when not measured
    textured: np.ndarray  # (h, w) bool
    scale: float  # reduced pixels per pair pixel
    motion_samples_px: np.ndarray  # flow magnitude (pair px) at ``textured_magnitudes``' pixels


def analyse_pair(rs: np.ndarray, gs: np.ndarray, flow: np.ndarray | None = None) -> PairAnalysis:
    """Estimate the anchor row of a pixel-aligned RS/GS pair (mono, RGB or RGBA, same size).

    ``flow`` is the caller's ``flow_px`` of the same luma images, if it has it (images no
    longer than ``WORK_LONG_SIDE_PX``, which are measured unreduced); the preview passes
    its own so that a pair's flow is measured once. Under strong motion (modelled
    displacement beyond ``STRONG_MOTION_SHARE`` of the width) the flow is measured again
    from the fit's displacement field (module docstring, step 1). No estimate
    (``anchor_row`` None, with the reason) when texture covers too little of the image or
    of its rows (no extrapolation over a textureless half), or when the displacement hardly
    changes over the image.
    """
    if rs.shape[:2] != gs.shape[:2]:
        raise ValueError(f"RS is {rs.shape[:2]} but GS is {gs.shape[:2]}: not a registered pair")
    height = rs.shape[0]
    rs_small, scale = reduce_for_flow(to_luma(rs))
    gs_small, _ = reduce_for_flow(to_luma(gs))
    mask = textured(rs_small) & textured(gs_small)
    mask_grid = _sampled(mask)
    if mask.mean() < MIN_TEXTURED_SHARE or textured_bin_share(mask_grid) < MIN_VALID_BIN_SHARE:
        no_texture = AnchorEstimate(None, None, 0.0, 0.0, TOO_LITTLE_TEXTURE)
        return PairAnalysis(no_texture, None, mask, scale, np.zeros(0, np.float32))
    if flow is None:
        flow = flow_px(rs_small, gs_small, FIRST_PASS_PRESET)
    elif scale != 1.0 or flow.shape != (*rs_small.shape, 2):
        raise ValueError(f"a flow of shape {flow.shape} does not belong to a {rs.shape} pair")
    first_flow, flow_grid = flow, _sampled(flow)
    samples_px = textured_magnitudes(flow_grid, mask_grid) / scale
    motion_px = _motion_px(samples_px)
    if motion_px < MIN_MOTION_PX:  # still: nothing to fit
        still = AnchorEstimate(None, None, 0.0, motion_px, TOO_LITTLE_MOTION)
        return PairAnalysis(still, flow, mask, scale, samples_px)
    h, w = rs_small.shape
    fit = _measure(flow_grid, mask_grid, h)
    if fit.confidence < REFINE_BELOW_CONFIDENCE:
        refined_flow = flow_px(rs_small, gs_small, DIS_PRESET)
        refined_grid = _sampled(refined_flow)
        refined = _measure(refined_grid, mask_grid, h)
        if refined.confidence > fit.confidence:
            flow, flow_grid, fit = refined_flow, refined_grid, refined
    if fit.spread_px > STRONG_MOTION_SHARE * w:
        best = flow, flow_grid, fit
        for _ in range(STRONG_MOTION_PASSES):
            initial = cv2.resize(fit.predicted_px, (w, h), interpolation=cv2.INTER_LINEAR)
            flow = flow_px(rs_small, gs_small, DIS_PRESET, initial)
            flow_grid = _sampled(flow)
            previous_row, fit = fit.row, _measure(flow_grid, mask_grid, h)
            if fit.confidence > best[2].confidence:
                best = flow, flow_grid, fit
            if abs(fit.row - previous_row) < CONVERGED_SHARE * h:
                break
        flow, flow_grid, fit = best
    if flow is not first_flow:
        samples_px = textured_magnitudes(flow_grid, mask_grid) / scale
        motion_px = _motion_px(samples_px)
    if fit.spread_px / scale < MIN_MOTION_PX:
        estimate = AnchorEstimate(None, None, 0.0, motion_px, TOO_LITTLE_MOTION)
    else:
        row = float(np.clip((fit.row + 0.5) / scale - 0.5, 0.0, height - 1))
        estimate = AnchorEstimate(row, row / (height - 1), fit.confidence, motion_px, None)
    return PairAnalysis(estimate, flow, mask, scale, samples_px)


def estimate_anchor(
    rs: np.ndarray, gs: np.ndarray, flow: np.ndarray | None = None
) -> AnchorEstimate:
    """The anchor row of a pixel-aligned RS/GS pair (see ``analyse_pair``)."""
    return analyse_pair(rs, gs, flow).estimate
