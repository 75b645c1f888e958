"""Image measurements of a registered RS/GS pair: per-row displacement, anchor, alignment.

All in output pixels (the dataset image):

- the per-row displacement between RS and the registered GS: texture-masked dense flow,
  median per row, projected on the direction it varies along. Under motion it crosses zero
  at the anchor row (docs/timing-model.md, "Checking an anchor from the pixels"). The anchor
  row itself comes from the one estimator of the project, ``capture_sessions.qa.anchor``
  (the same as ``rig qa``);
- the alignment residual: median flow magnitude over textured pixels. With the rig still
  it is what the calibration fails to register (stale homography, parallax);
- with ArUco markers in view (a ChArUco board), the marker-corner residual and the parallax:
  what the board moves beyond an affine model of the background's flow. A homography error
  moves every depth alike, a baseline ``b`` moves them by ``f*b/Z`` (docs/timing-model.md,
  "Registration through the mirror").
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import cv2
import numpy as np

from capture_sessions.qa.anchor import WORK_LONG_SIDE_PX, estimate_anchor, flow_px

MIN_ROW_SAMPLES = 8
PARALLAX_SAMPLES = 4000  # background pixels the affine background model is fitted to
DEFAULT_MARKER_DICTIONARY = "DICT_5X5_100"


def luma(image: np.ndarray) -> np.ndarray:
    """uint8 (H, W) luma of a mono or RGB image."""
    if image.ndim == 2:
        return image
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


def texture_mask(rs_luma: np.ndarray, gs_luma: np.ndarray) -> np.ndarray:
    """Pixels where flow is measurable: textured in RS and inside the registered GS image."""
    gx = cv2.Sobel(rs_luma, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(rs_luma, cv2.CV_32F, 0, 1)
    gradient = cv2.magnitude(gx, gy)
    inside = cv2.erode((gs_luma > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    if not inside.any():
        return inside
    return inside & (gradient > np.median(gradient[inside]))


def row_medians(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median of ``values`` (H, W) over ``mask`` per row; NaN for rows with too few samples."""
    masked = np.where(mask, values, np.inf)
    ordered = np.sort(masked, axis=1)
    counts = mask.sum(axis=1)
    rows = np.arange(values.shape[0])
    low = ordered[rows, np.maximum(counts - 1, 0) // 2]
    high = ordered[rows, np.minimum(counts // 2, values.shape[1] - 1)]
    return np.where(counts >= MIN_ROW_SAMPLES, 0.5 * (low + high), np.nan)


def row_displacement_px(flow: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, 2) texture-masked median displacement (x, y) per row; NaN rows without texture."""
    return np.stack([row_medians(flow[..., 0], mask), row_medians(flow[..., 1], mask)], axis=1)


def signed_row_displacement_px(rows_xy_px: np.ndarray) -> np.ndarray:
    """Per-row displacement (H,) in px along the direction it varies, increasing downwards.

    The per-row (x, y) medians are projected on their principal direction of variation
    across rows (the motion; a constant misregistration offsets the curve), with the sign
    chosen so the curve rises from top to bottom: under roughly constant motion it crosses
    zero at the anchor row (docs/timing-model.md, Checking an anchor from the pixels).
    """
    valid = np.isfinite(rows_xy_px).all(axis=1)
    if valid.sum() < 2:
        return np.full(len(rows_xy_px), np.nan)
    centred = rows_xy_px[valid] - rows_xy_px[valid].mean(axis=0)
    direction = np.linalg.svd(centred, full_matrices=False)[2][0]
    projected = rows_xy_px @ direction
    if np.polyfit(np.flatnonzero(valid), projected[valid], 1)[0] < 0:
        projected = -projected
    return projected


@dataclass(frozen=True)
class BoardMeasurement:
    """ArUco markers found in both RS and registered GS, and what they say about alignment."""

    markers: int
    residual_px: float  # RMS distance between matching marker corners
    rs_corners_px: np.ndarray  # (N, 2) marker corners in RS
    displacement_px: np.ndarray  # (N, 2) GS-minus-RS displacement of each corner
    hull_mask: np.ndarray  # (H, W) bool: the markers' convex hull, dilated


def _subpixel_parameters() -> cv2.aruco.DetectorParameters:
    parameters = cv2.aruco.DetectorParameters()
    parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return parameters


def measure_board(
    rs_luma: np.ndarray, gs_luma: np.ndarray, dictionary: str
) -> BoardMeasurement | None:
    """Match ArUco markers between RS and registered GS by id; None if none is in both.

    The registered GS is no longer mirrored, so markers decode in it directly
    (docs/hardware.md: they would not in the raw GS image).
    """
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)),
        _subpixel_parameters(),
    )
    found = []
    for image in (rs_luma, gs_luma):
        corners, ids, _ = detector.detectMarkers(image)
        ids = [] if ids is None else np.asarray(ids).reshape(-1).tolist()
        found.append(
            {
                i: np.asarray(c, dtype=np.float64).reshape(-1, 2)
                for i, c in zip(ids, corners, strict=True)
            }
        )
    common = sorted(set(found[0]) & set(found[1]))
    if not common:
        return None
    rs_corners = np.concatenate([found[0][i] for i in common])
    gs_corners = np.concatenate([found[1][i] for i in common])
    difference = gs_corners - rs_corners
    hull = np.zeros(rs_luma.shape, np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(rs_corners.astype(np.int32)), 1)
    hull = cv2.dilate(hull, np.ones((15, 15), np.uint8)) > 0
    return BoardMeasurement(
        markers=len(common),
        residual_px=float(np.sqrt((difference**2).sum(axis=1).mean())),
        rs_corners_px=rs_corners,
        displacement_px=difference,
        hull_mask=hull,
    )


def parallax_px(flow: np.ndarray, background: np.ndarray, board: BoardMeasurement) -> float | None:
    """RMS of the board corners' displacement minus the background's, at the same pixels.

    An affine model of the background flow (fitted over ``background`` pixels) stands for
    the misregistration every depth shares (e.g. a rotation since calibration); what the
    board moves beyond it is parallax. None without enough background.
    """
    ys, xs = np.nonzero(background)
    if len(xs) < 3 * MIN_ROW_SAMPLES:
        return None
    step = max(1, len(xs) // PARALLAX_SAMPLES)
    design = np.column_stack([xs[::step], ys[::step], np.ones(len(xs[::step]))])
    model = np.linalg.lstsq(design, flow[ys[::step], xs[::step]], rcond=None)[0]
    corners = np.column_stack([board.rs_corners_px, np.ones(len(board.rs_corners_px))])
    excess = board.displacement_px - corners @ model
    return float(np.sqrt((excess**2).sum(axis=1).mean()))


@dataclass(frozen=True)
class PairMetrics:
    """What the worker measures on one registered pair (output pixels)."""

    displacement_px: np.ndarray  # (H,) signed per-row displacement, NaN without texture
    estimated_anchor_row: float | None
    residual_px: float  # median flow magnitude over textured pixels (NaN if none)
    board: BoardMeasurement | None
    parallax_px: float | None  # |board displacement - background displacement|


def measure_pair(
    rs_out: np.ndarray, gs_out: np.ndarray, marker_dictionary: str = DEFAULT_MARKER_DICTIONARY
) -> PairMetrics:
    """Per-row displacement, anchor estimate, residual and (with markers) parallax."""
    rs_luma, gs_luma = luma(rs_out), luma(gs_out)
    flow = flow_px(rs_luma, gs_luma)
    mask = texture_mask(rs_luma, gs_luma)
    rows_xy = row_displacement_px(flow, mask)
    magnitude = np.hypot(flow[..., 0], flow[..., 1])
    residual = float(np.median(magnitude[mask])) if mask.any() else float("nan")
    board = measure_board(rs_luma, gs_luma, marker_dictionary)
    parallax = None
    if board is not None:
        parallax = parallax_px(flow, mask & ~board.hull_mask, board)
    own_flow = flow if max(flow.shape[:2]) <= WORK_LONG_SIDE_PX else None  # else reduced first
    anchor_row = estimate_anchor(rs_luma, gs_luma, own_flow).anchor_row
    return PairMetrics(signed_row_displacement_px(rows_xy), anchor_row, residual, board, parallax)


# -- preview images -----------------------------------------------------------------------------


def trigger_jitter_us(rs_edges: list[tuple[int, float]]) -> float | None:
    """Standard deviation of the RS trigger period (us) over (frame index, edge time) pairs.

    Consecutive edges of one schedule run only: a frame index that does not increase starts
    a new run. None with fewer than three periods.
    """
    periods = [(t1 - t0) / (f1 - f0) for (f0, t0), (f1, t1) in pairwise(rs_edges) if f1 > f0]
    return float(np.std(periods)) if len(periods) >= 3 else None
