"""Intrinsic calibration of one camera from ChArUco views: pinhole + radial-tangential.

Views are screened before and after the fit:

1. no board / too few corners: the view is skipped;
2. blurred: the edge spread (Gaussian sigma, pixels) measured at the chessboard corners
   exceeds ``max_blur_px``;
3. near-duplicate: the same board pose as an earlier view (shared corners moved less than
   ``duplicate_px`` in the median);
4. moved: after the fit, a view whose reprojection RMS exceeds ``max(max_view_rms_px,
   outlier_factor * median)`` is dropped and the camera refitted. A board moving during an
   RS exposure is sheared row by row (docs/timing-model.md, "Registration through the
   mirror"), which no pinhole pose can explain, so such views stand out here; the GS
   camera shows motion as blur (2.).

The result names the board poses that are missing: image regions without corners
(distortion is strongest in the corners) and tilts about either image axis.
Entry point for live capture: :func:`calibrate_intrinsics` takes (name, image) pairs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from calibration.charuco import (
    BoardDetector,
    BoardSpec,
    CalibrationInputError,
    Detection,
    explain_missing_board,
    to_gray,
)
from calibration.model import CameraIntrinsics

MIN_VIEWS = 8
COVERAGE_GRID = 3  # cells per image axis
COVERAGE_MIN_CORNERS = 4
MIN_TILT_DEG = 20.0
CELL_ROWS = ("top", "middle", "bottom")
CELL_COLS = ("left", "centre", "right")


@dataclass(frozen=True)
class ScreeningLimits:
    """Thresholds that reject views; defaults suit a focused camera and a steady board."""

    min_corners: int = 12
    max_blur_px: float = 1.6
    duplicate_px: float = 2.0
    max_view_rms_px: float = 0.5
    outlier_factor: float = 3.0
    min_views: int = MIN_VIEWS


@dataclass(frozen=True)
class ViewReport:
    """What happened to one view; ``rejected`` is the reason, "" if it was used."""

    name: str
    n_corners: int
    blur_px: float | None = None
    rms_px: float | None = None
    tilt_x_deg: float | None = None  # board turned about the image's horizontal axis
    tilt_y_deg: float | None = None  # ... about the vertical axis
    distance_mm: float | None = None
    rejected: str = ""


@dataclass(frozen=True)
class IntrinsicsResult:
    """A fitted camera, per-view figures, coverage and the detections behind them."""

    camera: str  # "rs" or "gs"
    intrinsics: CameraIntrinsics
    rms_px: float
    views: tuple[ViewReport, ...]
    coverage_cells: tuple[tuple[int, ...], ...]  # corners per cell, rows top to bottom
    missing_poses: tuple[str, ...]
    detections: dict[str, Detection] = field(repr=False)
    residuals_px: dict[str, np.ndarray] = field(repr=False)  # projected - detected, used views

    @property
    def n_views(self) -> int:
        """Number of views the fit used."""
        return sum(1 for v in self.views if not v.rejected)

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures (what ``--json`` prints and the calibration file keeps)."""
        all_residuals = np.concatenate(list(self.residuals_px.values()))
        return {
            "camera": self.camera,
            "rms_px": round(self.rms_px, 4),
            "max_px": round(float(np.linalg.norm(all_residuals, axis=1).max()), 4),
            "n_views": self.n_views,
            "n_corners": len(all_residuals),
            "views": [v.__dict__ for v in self.views],
            "coverage_cells": [list(row) for row in self.coverage_cells],
            "missing_poses": list(self.missing_poses),
        }


def edge_blur_px(gray: np.ndarray, corners_px: np.ndarray, half_window_px: int) -> float:
    """Median edge spread (Gaussian sigma, px) around chessboard corners.

    A step of contrast ``c`` blurred by a Gaussian of ``sigma`` has a peak gradient
    ``c / (sigma sqrt(2 pi))``; pixel integration and sensor noise put a sharp edge
    at about 0.7 px.
    """
    image = gray.astype(np.float32)
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    magnitude = np.hypot(gx, gy)
    height, width = gray.shape
    sigmas = []
    for x, y in np.rint(corners_px).astype(int):
        x0, x1 = max(0, x - half_window_px), min(width, x + half_window_px + 1)
        y0, y1 = max(0, y - half_window_px), min(height, y + half_window_px + 1)
        patch, grad = image[y0:y1, x0:x1], magnitude[y0:y1, x0:x1]
        if patch.size < 9:
            continue
        contrast = np.percentile(patch, 95) - np.percentile(patch, 5)
        peak = np.percentile(grad, 98)
        if peak > 0:
            sigmas.append(contrast / (peak * np.sqrt(2 * np.pi)))
    return float(np.median(sigmas)) if sigmas else float("inf")


def _square_px(detection: Detection, board: BoardSpec) -> float:
    """Median image size of one board square, from neighbouring corners."""
    by_id = dict(zip(detection.ids, detection.corners_px, strict=True))
    per_row = board.squares_x - 1
    steps = [
        np.linalg.norm(by_id[i + 1] - by_id[i])
        for i in by_id
        if (i + 1) in by_id and (i + 1) % per_row != 0
    ]
    return float(np.median(steps)) if steps else 10.0


def _is_duplicate(a: Detection, b: Detection, limits: ScreeningLimits) -> bool:
    """Same board pose: most corners shared and barely moved."""
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) < 0.8 * min(a.n_corners, b.n_corners):
        return False
    moved = np.linalg.norm(a.corners_px[ia] - b.corners_px[ib], axis=1)
    return bool(np.median(moved) < limits.duplicate_px)


def _tilts_deg(rvec: np.ndarray) -> tuple[float, float]:
    """Board tilt about the image's horizontal and vertical axes, degrees."""
    rotation, _ = cv2.Rodrigues(rvec)
    normal = rotation[:, 2] * (1.0 if rotation[2, 2] > 0 else -1.0)
    return (
        float(np.degrees(np.arctan2(normal[1], normal[2]))),
        float(np.degrees(np.arctan2(normal[0], normal[2]))),
    )


def coverage_cells(
    corners_px: Sequence[np.ndarray], width_px: int, height_px: int
) -> tuple[tuple[int, ...], ...]:
    """Corner counts in a 3x3 grid over the image, rows top to bottom."""
    counts = np.zeros((COVERAGE_GRID, COVERAGE_GRID), dtype=int)
    for corners in corners_px:
        col = np.clip((corners[:, 0] / width_px * COVERAGE_GRID).astype(int), 0, COVERAGE_GRID - 1)
        row = np.clip((corners[:, 1] / height_px * COVERAGE_GRID).astype(int), 0, COVERAGE_GRID - 1)
        np.add.at(counts, (row, col), 1)
    return tuple(tuple(int(c) for c in row) for row in counts)


def missing_poses(cells: tuple[tuple[int, ...], ...], views: Sequence[ViewReport]) -> list[str]:
    """Hints naming the image regions and tilts no used view covers."""
    hints = []
    empty = [
        f"{CELL_ROWS[r]}-{CELL_COLS[c]}" if (r, c) != (1, 1) else "centre"
        for r in range(COVERAGE_GRID)
        for c in range(COVERAGE_GRID)
        if cells[r][c] < COVERAGE_MIN_CORNERS
    ]
    if empty:
        hints.append(
            f"no board corners in the {', '.join(empty)} of the image: add views with the "
            "board reaching there (distortion is strongest near the image corners)"
        )
    used = [v for v in views if not v.rejected and v.tilt_x_deg is not None]
    for axis, label, motion in (
        ("tilt_x_deg", "horizontal", "top or bottom edge away from the camera"),
        ("tilt_y_deg", "vertical", "left or right edge away from the camera"),
    ):
        largest = max((abs(getattr(v, axis)) for v in used), default=0.0)
        if largest < MIN_TILT_DEG:
            hints.append(
                f"no view tilts the board by {MIN_TILT_DEG:.0f} deg or more about the {label} "
                f"axis (largest {largest:.0f} deg): add views with its {motion}"
            )
    return hints


def _fit(
    detections: Sequence[Detection], board: BoardSpec, size: tuple[int, int], fix_k3: bool
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """cv2.calibrateCamera over the views: K, dist (5,), rvecs, tvecs, residuals (N, 2) each."""
    objects = [board.corners_mm[d.ids].astype(np.float32) for d in detections]
    images = [d.corners_px.astype(np.float32) for d in detections]
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    _, k, dist, rvecs, tvecs = cv2.calibrateCamera(
        objects, images, size, None, None, flags=flags, criteria=criteria
    )
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)[:5]
    residuals = []
    for obj, d, rvec, tvec in zip(objects, detections, rvecs, tvecs, strict=True):
        projected, _ = cv2.projectPoints(obj.astype(np.float64), rvec, tvec, k, dist)
        residuals.append(projected.reshape(-1, 2) - d.corners_px)
    return k, dist, list(rvecs), list(tvecs), residuals


def calibrate_intrinsics(
    views: Sequence[tuple[str, np.ndarray]],
    board: BoardSpec,
    camera: str,
    *,
    limits: ScreeningLimits = ScreeningLimits(),
    fix_k3: bool = True,
    mirrored: bool | None = None,
    serial: str = "",
    sensor_mode: str = "",
    where: str = "the views",
    progress: Callable[[int], None] | None = None,
) -> IntrinsicsResult:
    """Screen ``views`` (name, 8-bit image), fit the camera and report per view.

    ``mirrored`` None detects the board as-is or flipped (GS through the beam splitter).
    Raises :class:`CalibrationInputError` when too few usable views remain; the message
    says why views were rejected and what to capture.
    """
    if not views:
        raise CalibrationInputError(f"no images in {where}: capture views of the board first")
    names = [name for name, _ in views]
    if len(set(names)) != len(names):
        raise CalibrationInputError("two views have the same name: give every view its own name")
    detector = BoardDetector(board)
    reports: dict[str, ViewReport] = {}
    detections: dict[str, Detection] = {}
    size: tuple[int, int] | None = None
    kept: list[str] = []
    for name, image in views:
        gray = to_gray(image)
        shape = (gray.shape[1], gray.shape[0])
        if size is None:
            size = shape
        elif shape != size:
            raise CalibrationInputError(
                f"{name} is {shape[0]}x{shape[1]} but the first image is {size[0]}x{size[1]}: "
                "calibrate one sensor mode at a time (one folder per resolution)"
            )
        detection = detector.detect(gray, mirrored)
        detections[name] = detection
        reason, blur = _screen(gray, detection, board, limits, kept, detections)
        reports[name] = ViewReport(name, detection.n_corners, blur_px=blur, rejected=reason)
        if not reason:
            kept.append(name)
        if progress is not None:
            progress(1)
    if not any(d.n_corners for d in detections.values()):
        raise CalibrationInputError(explain_missing_board(board, list(detections.values()), where))
    _require_views(kept, reports, limits, camera)
    rejected_for_motion = True
    while rejected_for_motion:
        k, dist, rvecs, tvecs, residuals = _fit([detections[n] for n in kept], board, size, fix_k3)
        rms = [float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) for r in residuals]
        limit_px = max(limits.max_view_rms_px, limits.outlier_factor * float(np.median(rms)))
        rejected_for_motion = False
        for name, view_rms in zip(list(kept), rms, strict=True):
            if view_rms > limit_px:
                reports[name] = _with(
                    reports[name], rms_px=view_rms, rejected=_moved(camera, view_rms, rms)
                )
                kept.remove(name)
                rejected_for_motion = True
        _require_views(kept, reports, limits, camera)
    for name, rvec, tvec, view_rms in zip(kept, rvecs, tvecs, rms, strict=True):
        tilt_x, tilt_y = _tilts_deg(rvec)
        reports[name] = _with(
            reports[name],
            rms_px=view_rms,
            tilt_x_deg=tilt_x,
            tilt_y_deg=tilt_y,
            distance_mm=float(tvec.reshape(-1)[2]),
        )
    all_residuals = np.concatenate(residuals)
    intrinsics = CameraIntrinsics(
        width_px=size[0],
        height_px=size[1],
        fx_px=float(k[0, 0]),
        fy_px=float(k[1, 1]),
        cx_px=float(k[0, 2]),
        cy_px=float(k[1, 2]),
        dist=tuple(float(v) for v in dist),
        serial=serial,
        sensor_mode=sensor_mode,
    )
    ordered = tuple(reports[name] for name, _ in views)
    cells = coverage_cells([detections[n].corners_px for n in kept], *size)
    return IntrinsicsResult(
        camera=camera,
        intrinsics=intrinsics,
        rms_px=float(np.sqrt(np.mean(np.sum(all_residuals**2, axis=1)))),
        views=ordered,
        coverage_cells=cells,
        missing_poses=tuple(missing_poses(cells, ordered)),
        detections=detections,
        residuals_px=dict(zip(kept, residuals, strict=True)),
    )


def _screen(
    gray: np.ndarray,
    detection: Detection,
    board: BoardSpec,
    limits: ScreeningLimits,
    kept: list[str],
    detections: dict[str, Detection],
) -> tuple[str, float | None]:
    """Rejection reason ("" = keep) and blur of one view, before the fit."""
    if detection.n_corners == 0:
        return "no board found", None
    if detection.n_corners < limits.min_corners:
        return f"only {detection.n_corners} corners (need {limits.min_corners})", None
    half_window = int(np.clip(0.35 * _square_px(detection, board), 3, 15))
    blur = edge_blur_px(gray, detection.corners_px, half_window)
    if blur > limits.max_blur_px:
        return (
            f"blurred: edges spread {blur:.1f} px (limit {limits.max_blur_px:g}); "
            "refocus, shorten the exposure or hold the board still"
        ), blur
    for other in kept:
        if _is_duplicate(detection, detections[other], limits):
            return f"same board pose as {other}", blur
    return "", blur


def _moved(camera: str, view_rms_px: float, all_rms_px: list[float]) -> str:
    """Rejection reason for a view that the camera model does not explain."""
    cause = (
        "the board moved during the rolling-shutter readout"
        if camera == "rs"
        else "the board moved or is not flat"
    )
    return (
        f"reprojection {view_rms_px:.2f} px against a median of {np.median(all_rms_px):.2f} px: "
        f"{cause}; hold it still (tripod or clamp) and capture again"
    )


def _with(report: ViewReport, **changes: Any) -> ViewReport:
    return ViewReport(**{**report.__dict__, **changes})


def _require_views(
    kept: list[str], reports: dict[str, ViewReport], limits: ScreeningLimits, camera: str
) -> None:
    """Raise CalibrationInputError, summarising the rejections, if too few views are left."""
    if len(kept) >= limits.min_views:
        return
    rejected = [r for r in reports.values() if r.rejected]
    reasons = "; ".join(f"{r.name}: {r.rejected}" for r in rejected[:6])
    more = f" (and {len(rejected) - 6} more)" if len(rejected) > 6 else ""
    raise CalibrationInputError(
        f"only {len(kept)} usable {camera.upper()} views, need at least {limits.min_views}. "
        f"Rejected: {reasons or 'none'}{more}. Capture more views of a still board at "
        "different positions and tilts"
    )
