"""GS->RS homography from ChArUco views seen by both cameras through the beam splitter.

Per pair (same board pose, one RS and one GS image): corners are detected in each image
(the GS view is mirrored: flipped before marker detection, see :mod:`calibration.charuco`),
matched by corner id and undistorted with each camera's intrinsics when given: the homography
maps undistorted GS pixels to undistorted RS pixels (docs/timing-model.md, "Registration
through the mirror").

- Estimation: ``cv2.findHomography`` with RANSAC over the corners of all pairs, refined on
  the inliers. RANSAC (and LMEDS) accept the orientation-reversing mirror mapping; the
  USAC_* and RHO estimators return None for it (docs/hardware.md).
- Moving target: a pair that the model fitted to the *other* pairs does not explain
  (held-out RMS above ``max(max_pair_rms_px, outlier_factor * median)``) saw the board move
  between or during the exposures; it is dropped (the worst first) and the test repeated.
  The model is the homography plus the parallax term below when both intrinsics are
  known, so an offset camera is reported, not mistaken for motion; without intrinsics,
  lens distortion hides all but large motion. With both intrinsics, an overall model RMS above
  ``max_rms_px`` (every pair moved, or the folders show different poses) is an error.
- Parallax: with a baseline ``b`` between the optical centres, a point at depth ``Z`` maps
  to ``x_rs ~ H x_gs + e / Z`` with ``e = s K_rs b`` (``s`` the scale of ``H``). With RS
  intrinsics the board depth of every corner comes from its RS pose, and a linear
  (normalised DLT) fit of ``H`` and ``e`` over views at two or more distances gives ``b``
  and the parallax ``|pi(H x + e / Z) - pi(H x)|`` (about ``f |b| / Z``) at each distance.

Entry point for live capture: :func:`calibrate_homography` takes (name, RS, GS) images.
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
)
from calibration.distortion import undistort_pixels
from calibration.model import CameraIntrinsics

MIN_PAIRS = 3
MIN_DEPTH_RATIO = 1.25  # views this much nearer/farther than others form a new distance group


@dataclass(frozen=True)
class HomographyLimits:
    """Thresholds for the fit and for rejecting pairs."""

    ransac_px: float = 1.0
    min_corners: int = 12
    max_pair_rms_px: float = 0.5
    max_rms_px: float = 1.0
    outlier_factor: float = 3.0
    min_pairs: int = MIN_PAIRS


@dataclass(frozen=True)
class PairReport:
    """One RS/GS pair; ``rejected`` is the reason, "" if it was used."""

    name: str
    n_corners: int  # corners found in both images
    rms_px: float | None = None  # residual of the rig homography on this pair
    distance_mm: float | None = None  # median board depth in the RS camera
    rejected: str = ""


@dataclass(frozen=True)
class DistanceGroup:
    """Pairs with the board at about one distance, and what the homography leaves there."""

    distance_mm: float
    n_views: int
    rms_px: float  # residual of the rig homography at this distance
    parallax_px: float  # RMS of f b / Z over these corners (0 when the centres coincide)
    pairs: tuple[str, ...] = ()


@dataclass(frozen=True)
class HomographyResult:
    """The GS->RS homography, residuals, parallax and the points behind them."""

    homography_gs_to_rs: np.ndarray
    rms_px: float
    max_px: float
    inlier_share: float
    pairs: tuple[PairReport, ...]
    distance_groups: tuple[DistanceGroup, ...]
    baseline_mm: tuple[float, float, float] | None
    undistorted: tuple[bool, bool]  # (RS, GS) corners undistorted with intrinsics
    hints: tuple[str, ...]
    detections: dict[str, tuple[Detection, Detection]] = field(repr=False)
    points: dict[str, tuple[np.ndarray, np.ndarray]] = field(repr=False)  # undistorted GS, RS

    @property
    def n_views(self) -> int:
        """Number of pairs the fit used."""
        return sum(1 for p in self.pairs if not p.rejected)

    def residuals_px(self, name: str) -> np.ndarray:
        """Rig homography residual (N, 2), undistorted RS pixels, of pair ``name``."""
        gs, rs = self.points[name]
        return map_points(self.homography_gs_to_rs, gs) - rs

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures (what ``--json`` prints and the calibration file keeps)."""
        return {
            "homography_gs_to_rs": self.homography_gs_to_rs.tolist(),
            "rms_px": round(self.rms_px, 4),
            "max_px": round(self.max_px, 4),
            "inlier_share": round(self.inlier_share, 4),
            "n_views": self.n_views,
            "n_corners": int(sum(len(p[0]) for p in self.points.values())),
            "undistorted": {"rs": self.undistorted[0], "gs": self.undistorted[1]},
            "pairs": [p.__dict__ for p in self.pairs],
            "distance_groups": [g.__dict__ for g in self.distance_groups],
            "baseline_mm": list(self.baseline_mm) if self.baseline_mm is not None else None,
            "hints": list(self.hints),
        }


def map_points(h: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to points (N, 2)."""
    return cv2.perspectiveTransform(np.asarray(xy, dtype=np.float64).reshape(-1, 1, 2), h).reshape(
        -1, 2
    )


def _rms(residuals: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(np.square(residuals), axis=1))))


def _normaliser(xy: np.ndarray) -> np.ndarray:
    """Hartley normalisation: centroid to the origin, mean distance sqrt(2)."""
    centre = xy.mean(axis=0)
    scale = np.sqrt(2) / np.mean(np.linalg.norm(xy - centre, axis=1))
    return np.array([[scale, 0, -scale * centre[0]], [0, scale, -scale * centre[1]], [0, 0, 1]])


def fit_with_parallax(
    gs_px: np.ndarray, rs_px: np.ndarray, inverse_depth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Linear fit of ``x_rs ~ H x_gs + e * inverse_depth``: (H with H[2, 2] = 1, e (3,))."""
    t_gs, t_rs = _normaliser(gs_px), _normaliser(rs_px)
    g = map_points(t_gs, gs_px)
    r = map_points(t_rs, rs_px)
    w_scale = float(np.mean(inverse_depth))
    w = inverse_depth / w_scale
    u, v, x, y = g[:, 0], g[:, 1], r[:, 0], r[:, 1]
    zero, one = np.zeros_like(u), np.ones_like(u)
    rows_x = np.stack([-u, -v, -one, zero, zero, zero, x * u, x * v, x, -w, zero, x * w], 1)
    rows_y = np.stack([zero, zero, zero, -u, -v, -one, y * u, y * v, y, zero, -w, y * w], 1)
    _, _, vt = np.linalg.svd(np.concatenate([rows_x, rows_y]))
    theta = vt[-1]
    h = np.linalg.inv(t_rs) @ theta[:9].reshape(3, 3) @ t_gs
    e = np.linalg.inv(t_rs) @ theta[9:] / w_scale
    return h / h[2, 2], e / h[2, 2]


def _depth_groups(depths_mm: list[float]) -> list[list[int]]:
    """Indices of ``depths_mm`` grouped where sorted neighbours differ by MIN_DEPTH_RATIO."""
    order = np.argsort(depths_mm)
    groups = [[int(order[0])]]
    for previous, current in zip(order[:-1], order[1:], strict=True):
        if depths_mm[current] / depths_mm[previous] >= MIN_DEPTH_RATIO:
            groups.append([])
        groups[-1].append(int(current))
    return groups


def _check_size(intrinsics: CameraIntrinsics | None, detection: Detection, camera: str) -> None:
    if intrinsics is None:
        return
    size = (detection.width_px, detection.height_px)
    if (intrinsics.width_px, intrinsics.height_px) != size:
        raise CalibrationInputError(
            f"the {camera} intrinsics are for {intrinsics.width_px}x{intrinsics.height_px} "
            f"images but the {camera} images are {size[0]}x{size[1]}: calibrate the "
            f"intrinsics of this sensor mode (rig calibrate intrinsics --camera "
            f"{camera.lower()})"
        )


def calibrate_homography(
    pairs: Sequence[tuple[str, np.ndarray, np.ndarray]],
    board: BoardSpec,
    rs_intrinsics: CameraIntrinsics | None = None,
    gs_intrinsics: CameraIntrinsics | None = None,
    *,
    limits: HomographyLimits = HomographyLimits(),
    gs_mirrored: bool | None = None,
    where: str = "the pairs",
    progress: Callable[[int], None] | None = None,
) -> HomographyResult:
    """Fit the GS->RS homography from (name, RS image, GS image) pairs of a still board.

    ``gs_mirrored`` None detects the GS board as-is or flipped. Raises
    :class:`CalibrationInputError` with what to do when too few pairs are usable.
    """
    if not pairs:
        raise CalibrationInputError(f"no image pairs in {where}: capture views of the board")
    _require_unique([name for name, _, _ in pairs])
    detector = BoardDetector(board)
    reports: dict[str, PairReport] = {}
    detections: dict[str, tuple[Detection, Detection]] = {}
    points: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, rs_image, gs_image in pairs:
        rs_det = detector.detect(rs_image, mirrored=False)
        gs_det = detector.detect(gs_image, mirrored=gs_mirrored)
        _check_size(rs_intrinsics, rs_det, "RS")
        _check_size(gs_intrinsics, gs_det, "GS")
        detections[name] = (rs_det, gs_det)
        common, i_rs, i_gs = np.intersect1d(rs_det.ids, gs_det.ids, return_indices=True)
        if len(common) < limits.min_corners:
            seen = f"RS {rs_det.n_corners}, GS {gs_det.n_corners} corners"
            reports[name] = PairReport(
                name, len(common), rejected=f"board not seen by both cameras ({seen})"
            )
        else:
            rs_px, gs_px = rs_det.corners_px[i_rs], gs_det.corners_px[i_gs]
            if rs_intrinsics is not None:
                rs_px = undistort_pixels(rs_intrinsics.camera_matrix, rs_intrinsics.dist, rs_px)
            if gs_intrinsics is not None:
                gs_px = undistort_pixels(gs_intrinsics.camera_matrix, gs_intrinsics.dist, gs_px)
            points[name] = (gs_px, rs_px, common)
            reports[name] = PairReport(name, len(common))
        if progress is not None:
            progress(1)
    all_detections = [d for pair in detections.values() for d in pair]
    if not any(d.n_corners for d in all_detections):
        raise CalibrationInputError(explain_missing_board(board, all_detections, where))
    _require_pairs(points, reports, limits)
    depths = _pair_depths_mm(points, board, rs_intrinsics)
    both_undistorted = rs_intrinsics is not None and gs_intrinsics is not None
    while True:
        held_out = _held_out_rms(points, depths, both_undistorted)
        median = float(np.median(list(held_out.values())))
        limit_px = max(limits.max_pair_rms_px, limits.outlier_factor * median)
        worst = max(held_out, key=held_out.get)
        if held_out[worst] <= limit_px:
            break
        reports[worst] = _with(
            reports[worst],
            rms_px=held_out[worst],
            rejected=(
                f"residual {held_out[worst]:.2f} px against a median of {median:.2f} px: "
                "the board moved between or during the exposures; hold it still and "
                "capture again"
            ),
        )
        del points[worst]  # one at a time: a moving pair also pulls the fit
        _require_pairs(points, reports, limits)
    h, mask = _ransac(points, limits)
    model = _parallax_model(points, depths) if both_undistorted else None
    overall = _rms(np.concatenate([_model_residuals(h, model, points, depths, n) for n in points]))
    if both_undistorted and overall > limits.max_rms_px:
        raise CalibrationInputError(
            f"the RS and GS corners disagree by {overall:.2f} px RMS after the fit (limit "
            f"{limits.max_rms_px:g} px): the board moved in most pairs, or the two folders "
            "do not show the same poses under the same names. Hold the board still "
            "(tripod or clamp) and capture the pairs again"
        )
    gs_all = np.concatenate([p[0] for p in points.values()])
    rs_all = np.concatenate([p[1] for p in points.values()])
    residual = np.linalg.norm(map_points(h, gs_all) - rs_all, axis=1)
    for name, (gs_px, rs_px, _) in points.items():
        reports[name] = _with(
            reports[name],
            rms_px=_rms(map_points(h, gs_px) - rs_px),
            distance_mm=float(np.median(depths[name])) if depths else None,
        )
    groups, baseline, hints = _parallax(h, model, points, depths, rs_intrinsics, gs_intrinsics)
    return HomographyResult(
        homography_gs_to_rs=h,
        rms_px=float(np.sqrt(np.mean(residual**2))),
        max_px=float(residual.max()),
        inlier_share=float(np.mean(mask)),
        pairs=tuple(reports[name] for name, _, _ in pairs),
        distance_groups=tuple(groups),
        baseline_mm=baseline,
        undistorted=(rs_intrinsics is not None, gs_intrinsics is not None),
        hints=tuple(hints),
        detections=detections,
        points={name: (p[0], p[1]) for name, p in points.items()},
    )


Points = dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]  # name: GS px, RS px, corner ids


def _ransac(points: Points, limits: HomographyLimits) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC homography over all pairs' corners (refined on the inliers) and its mask."""
    gs_all = np.concatenate([p[0] for p in points.values()])
    rs_all = np.concatenate([p[1] for p in points.values()])
    h, mask = cv2.findHomography(gs_all, rs_all, cv2.RANSAC, limits.ransac_px, maxIters=5000)
    if h is None:
        raise CalibrationInputError(
            "no homography fits the matched corners: check that the RS and GS folders show "
            "the same board poses under the same file names"
        )
    return h / h[2, 2], mask.reshape(-1)


def _held_out_rms(
    points: Points, depths: dict[str, np.ndarray], with_parallax: bool
) -> dict[str, float]:
    """Per pair, the RMS residual under the model fitted to all the other pairs."""
    result = {}
    for name in points:
        others = {n: p for n, p in points.items() if n != name}
        model = _parallax_model(others, depths) if with_parallax and others else None
        if model is None and others:
            gs_px = np.concatenate([p[0] for p in others.values()])
            rs_px = np.concatenate([p[1] for p in others.values()])
            h, _ = cv2.findHomography(gs_px, rs_px, 0)
        else:
            h = None
        if model is None and h is None:
            result[name] = 0.0  # nothing to compare with
            continue
        result[name] = _rms(_model_residuals(h, model, points, depths, name))
    return result


def _parallax_model(
    points: Points, depths: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray] | None:
    """(H, e) of the parallax model, None if the board was at one distance only."""
    names = list(points)
    if len(_depth_groups([float(np.median(depths[n])) for n in names])) < 2:
        return None
    return fit_with_parallax(
        np.concatenate([points[n][0] for n in names]),
        np.concatenate([points[n][1] for n in names]),
        np.concatenate([1.0 / depths[n] for n in names]),
    )


def _model_point(h: np.ndarray, e: np.ndarray, gs_px: np.ndarray, inverse_depth: np.ndarray):
    """Where the parallax model puts GS points at ``1 / inverse_depth``."""
    homogeneous = np.column_stack([gs_px, np.ones(len(gs_px))]) @ h.T + inverse_depth[:, None] * e
    return homogeneous[:, :2] / homogeneous[:, 2:]


def _model_residuals(
    h: np.ndarray,
    model: tuple[np.ndarray, np.ndarray] | None,
    points: Points,
    depths: dict[str, np.ndarray],
    name: str,
) -> np.ndarray:
    """Residual (N, 2) of pair ``name`` under the parallax model, else the homography."""
    gs_px, rs_px, _ = points[name]
    if model is None:
        return map_points(h, gs_px) - rs_px
    return _model_point(*model, gs_px, 1.0 / depths[name]) - rs_px


def _require_unique(names: list[str]) -> None:
    """Views are reported by name: refuse duplicates."""
    seen = set()
    for name in names:
        if name in seen:
            raise CalibrationInputError(
                f"two views are named {name!r}: give every view its own name"
            )
        seen.add(name)


def _require_pairs(
    points: dict[str, Any], reports: dict[str, PairReport], limits: HomographyLimits
) -> None:
    if len(points) >= limits.min_pairs:
        return
    rejected = [r for r in reports.values() if r.rejected]
    reasons = "; ".join(f"{r.name}: {r.rejected}" for r in rejected[:6])
    more = f" (and {len(rejected) - 6} more)" if len(rejected) > 6 else ""
    raise CalibrationInputError(
        f"only {len(points)} usable RS/GS pairs, need at least {limits.min_pairs}. Rejected: "
        f"{reasons or 'none'}{more}. Capture more pairs of a still board seen by both cameras"
    )


def _pair_depths_mm(
    points: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    board: BoardSpec,
    rs_intrinsics: CameraIntrinsics | None,
) -> dict[str, np.ndarray]:
    """Depth (mm) of every matched corner in the RS camera, from its board pose."""
    if rs_intrinsics is None:
        return {}
    k = rs_intrinsics.camera_matrix
    depths = {}
    for name, (_, rs_px, ids) in points.items():
        objects = board.corners_mm[ids]
        ok, rvec, tvec = cv2.solvePnP(objects, rs_px, k, None, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            raise CalibrationInputError(f"{name}: the RS board pose could not be solved")
        rotation, _ = cv2.Rodrigues(rvec)
        depths[name] = (objects @ rotation.T + tvec.reshape(1, 3))[:, 2]
    return depths


def _parallax(
    h: np.ndarray,
    model: tuple[np.ndarray, np.ndarray] | None,
    points: Points,
    depths: dict[str, np.ndarray],
    rs_intrinsics: CameraIntrinsics | None,
    gs_intrinsics: CameraIntrinsics | None,
) -> tuple[list[DistanceGroup], tuple[float, float, float] | None, list[str]]:
    """Distance groups, the baseline (mm, RS axes) and hints on what to capture."""
    if rs_intrinsics is None or gs_intrinsics is None:
        return (
            [],
            None,
            [
                "parallax not measured: it needs the intrinsics of both cameras "
                "(rig calibrate intrinsics --camera rs / --camera gs)"
            ],
        )
    names = list(points)
    pair_depth = [float(np.median(depths[n])) for n in names]
    groups = [[names[i] for i in g] for g in _depth_groups(pair_depth)]
    if model is None:
        return (
            [_group(h, points, depths, groups[0], 0.0)],
            None,
            [
                f"the board was at one distance only (about {np.median(pair_depth) / 1000:.2f} m): "
                f"add views {MIN_DEPTH_RATIO:g}x nearer or farther (2x is better) to measure the "
                "parallax left by the camera position"
            ],
        )
    h_model, e = model
    k_rs, k_gs = rs_intrinsics.camera_matrix, gs_intrinsics.camera_matrix
    scale = np.cbrt(abs(np.linalg.det(h_model)) * np.linalg.det(k_gs) / np.linalg.det(k_rs))
    baseline = np.linalg.inv(k_rs) @ e / scale
    result = []
    for group in groups:
        gs_px = np.concatenate([points[n][0] for n in group])
        inverse_depth = np.concatenate([1.0 / depths[n] for n in group])
        parallax = _model_point(h_model, e, gs_px, inverse_depth) - map_points(h_model, gs_px)
        result.append(_group(h, points, depths, group, _rms(parallax)))
    hints = []
    worst = max(g.parallax_px for g in result)
    if worst >= 1.0:
        hints.append(
            f"parallax up to {worst:.1f} px: the optical centres are "
            f"{np.linalg.norm(baseline):.1f} mm apart (RS axes x, y, z: "
            + ", ".join(f"{v:+.1f}" for v in baseline)
            + " mm); move the GS camera to bring it below 1 px"
        )
    return result, tuple(float(v) for v in baseline), hints


def _group(
    h: np.ndarray,
    points: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    depths: dict[str, np.ndarray],
    names: list[str],
    parallax_px: float,
) -> DistanceGroup:
    gs_px = np.concatenate([points[n][0] for n in names])
    rs_px = np.concatenate([points[n][1] for n in names])
    return DistanceGroup(
        distance_mm=float(np.median(np.concatenate([depths[n] for n in names]))),
        n_views=len(names),
        rms_px=_rms(map_points(h, gs_px) - rs_px),
        parallax_px=parallax_px,
        pairs=tuple(names),
    )


def _with(report: PairReport, **changes: Any) -> PairReport:
    return PairReport(**{**report.__dict__, **changes})
