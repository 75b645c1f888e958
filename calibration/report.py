"""Calibration reports a person can look at: PNG pictures and a short report.md.

- ``corners.png``: every view as a thumbnail with its detected corners (green: used,
  red: rejected, with the reason's first words).
- ``residuals.png``: residual vectors of all used corners drawn at their image position,
  magnified (the scale is written on the picture), over a 3x3 coverage grid.
- ``overlay.png`` (homography): the GS view registered onto the RS view, red/cyan, so
  misalignment shows as coloured fringes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from calibration.homography import HomographyResult
from calibration.intrinsics import IntrinsicsResult
from calibration.model import CameraIntrinsics

THUMB_WIDTH_PX = 320
MOSAIC_COLUMNS = 4
ARROW_TARGET_PX = 25.0  # the 95th-percentile residual is drawn this long
GREEN, RED, WHITE, GREY = (0, 200, 0), (0, 0, 230), (255, 255, 255), (90, 90, 90)
GROUP_COLOURS = ((0, 200, 255), (255, 120, 0), (200, 0, 200), (0, 200, 0))


def _bgr(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()


def _thumbnail(
    image: np.ndarray, corners_px: np.ndarray, label: str, used: bool, note: str = ""
) -> np.ndarray:
    """A view scaled to THUMB_WIDTH_PX with its corners and a label."""
    scale = THUMB_WIDTH_PX / image.shape[1]
    thumb = cv2.resize(_bgr(image), None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    colour = GREEN if used else RED
    for x, y in corners_px * scale:
        cv2.circle(thumb, (int(round(x)), int(round(y))), 2, colour, -1, cv2.LINE_AA)
    cv2.rectangle(thumb, (0, 0), (thumb.shape[1] - 1, thumb.shape[0] - 1), colour, 2)
    for i, text in enumerate((label, note[:48])):
        if text:
            position = (6, 16 + 16 * i)
            cv2.putText(thumb, text, position, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3)
            cv2.putText(thumb, text, position, cv2.FONT_HERSHEY_SIMPLEX, 0.45, WHITE, 1)
    return thumb


def _mosaic(tiles: Sequence[np.ndarray]) -> np.ndarray:
    """Tiles (same width) in rows of MOSAIC_COLUMNS."""
    height = max(t.shape[0] for t in tiles)
    width = max(t.shape[1] for t in tiles)
    rows = -(-len(tiles) // MOSAIC_COLUMNS)
    columns = min(len(tiles), MOSAIC_COLUMNS)
    canvas = np.full((rows * height, columns * width, 3), 40, dtype=np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, MOSAIC_COLUMNS)
        canvas[r * height : r * height + tile.shape[0], c * width : c * width + tile.shape[1]] = (
            tile
        )
    return canvas


def residual_picture(
    width_px: int,
    height_px: int,
    groups: Sequence[tuple[np.ndarray, np.ndarray]],
    title: str,
) -> np.ndarray:
    """Residual vectors (N, 2) at points (N, 2), one colour per group, magnified."""
    canvas = np.full((height_px, width_px, 3), 255, dtype=np.uint8)
    for i in range(1, 3):
        x, y = i * width_px // 3, i * height_px // 3
        cv2.line(canvas, (x, 0), (x, height_px - 1), (220, 220, 220), 1)
        cv2.line(canvas, (0, y), (width_px - 1, y), (220, 220, 220), 1)
    lengths = np.concatenate([np.linalg.norm(r, axis=1) for _, r in groups])
    scale = ARROW_TARGET_PX / max(float(np.percentile(lengths, 95)), 1e-3)
    for g, (points, residuals) in enumerate(groups):
        colour = GROUP_COLOURS[g % len(GROUP_COLOURS)] if len(groups) > 1 else RED
        for (x, y), (dx, dy) in zip(points, residuals, strict=True):
            start = (int(round(x)), int(round(y)))
            end = (int(round(x + scale * dx)), int(round(y + scale * dy)))
            cv2.arrowedLine(canvas, start, end, colour, 1, cv2.LINE_AA, tipLength=0.25)
    text = f"{title}; arrows x{scale:.0f}"
    cv2.putText(canvas, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, GREY, 1, cv2.LINE_AA)
    return canvas


def _write_png(path: Path, image: np.ndarray) -> str:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")
    return path.name


def _table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> list[str]:
    def cell(value: object) -> str:
        if value is None:
            return "-"
        return f"{value:.3f}" if isinstance(value, float) else str(value)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return lines


def write_intrinsics_report(
    directory: str | Path,
    result: IntrinsicsResult,
    images: Mapping[str, np.ndarray],
    calibration_id: str,
    board_text: str,
) -> Path:
    """Write corners.png, residuals.png and report.md for an intrinsic calibration."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tiles = [
        _thumbnail(
            images[v.name], result.detections[v.name].corners_px, v.name, not v.rejected, v.rejected
        )
        for v in result.views
    ]
    corners_png = _write_png(directory / "corners.png", _mosaic(tiles))
    intr = result.intrinsics
    groups = [(result.detections[n].corners_px, r) for n, r in result.residuals_px.items()]
    residuals_png = _write_png(
        directory / "residuals.png",
        residual_picture(
            intr.width_px,
            intr.height_px,
            groups,
            f"reprojection residuals, {result.rms_px:.3f} px RMS",
        ),
    )
    lines = [
        f"# {result.camera.upper()} intrinsics {calibration_id}",
        "",
        f"Board: {board_text}. {result.n_views} of {len(result.views)} views used, "
        f"reprojection RMS {result.rms_px:.3f} px.",
        "",
        f"fx {intr.fx_px:.2f} px, fy {intr.fy_px:.2f} px, cx {intr.cx_px:.2f} px, "
        f"cy {intr.cy_px:.2f} px; distortion (k1, k2, p1, p2, k3) "
        + ", ".join(f"{v:.5f}" for v in intr.dist),
        "",
        *_hint_lines(result.missing_poses, "Missing poses", "All board poses needed are covered."),
        "## Views",
        "",
        *_table(
            ("view", "corners", "blur px", "RMS px", "tilt x deg", "tilt y deg", "rejected"),
            [
                (v.name, v.n_corners, v.blur_px, v.rms_px, v.tilt_x_deg, v.tilt_y_deg, v.rejected)
                for v in result.views
            ],
        ),
        "",
        f"![detected corners]({corners_png})",
        "",
        f"![residuals]({residuals_png})",
        "",
    ]
    report = directory / "report.md"
    report.write_text("\n".join(lines))
    return report


def _hint_lines(hints: Sequence[str], title: str, nothing: str) -> list[str]:
    if not hints:
        return [nothing, ""]
    return [f"## {title}", "", *[f"- {h}" for h in hints], ""]


def _undistorted(image: np.ndarray, intrinsics: CameraIntrinsics | None) -> np.ndarray:
    if intrinsics is None:
        return image
    k = intrinsics.camera_matrix
    return cv2.undistort(image, k, np.asarray(intrinsics.dist), None, k)


def overlay_picture(
    rs_image: np.ndarray,
    gs_image: np.ndarray,
    h_gs_to_rs: np.ndarray,
    rs_intrinsics: CameraIntrinsics | None,
    gs_intrinsics: CameraIntrinsics | None,
) -> np.ndarray:
    """Undistorted RS in red, the GS registered onto it in cyan."""
    rs = _undistorted(rs_image, rs_intrinsics)
    gs = _undistorted(gs_image, gs_intrinsics)
    rs_grey = cv2.cvtColor(rs, cv2.COLOR_BGR2GRAY) if rs.ndim == 3 else rs
    gs_grey = cv2.cvtColor(gs, cv2.COLOR_BGR2GRAY) if gs.ndim == 3 else gs
    size = (rs_grey.shape[1], rs_grey.shape[0])
    warped = cv2.warpPerspective(gs_grey, h_gs_to_rs, size, flags=cv2.INTER_LINEAR)
    return np.dstack([warped, warped, rs_grey])


def write_homography_report(
    directory: str | Path,
    result: HomographyResult,
    pairs: Mapping[str, tuple[np.ndarray, np.ndarray]],
    calibration_id: str,
    board_text: str,
    intrinsics: tuple[CameraIntrinsics | None, CameraIntrinsics | None],
) -> Path:
    """Write corners.png, residuals.png, overlay.png and report.md for a homography."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tiles = []
    for p in result.pairs:
        rs_det, gs_det = result.detections[p.name]
        rs_image, gs_image = pairs[p.name]
        used = not p.rejected
        tiles.append(_thumbnail(rs_image, rs_det.corners_px, f"{p.name} RS", used, p.rejected))
        tiles.append(_thumbnail(gs_image, gs_det.corners_px, f"{p.name} GS", used))
    corners_png = _write_png(directory / "corners.png", _mosaic(tiles))
    first_rs = next(iter(pairs.values()))[0]
    height, width = first_rs.shape[:2]
    by_distance = _points_by_distance(result)
    residuals_png = _write_png(
        directory / "residuals.png",
        residual_picture(
            width, height, by_distance, f"GS->RS residuals, {result.rms_px:.3f} px RMS"
        ),
    )
    used = [p.name for p in result.pairs if not p.rejected]
    rs_image, gs_image = pairs[used[0]]
    overlay_png = _write_png(
        directory / "overlay.png",
        overlay_picture(rs_image, gs_image, result.homography_gs_to_rs, *intrinsics),
    )
    h = result.homography_gs_to_rs
    lines = [
        f"# GS->RS homography {calibration_id}",
        "",
        f"Board: {board_text}. {result.n_views} of {len(result.pairs)} pairs used; RANSAC "
        f"inliers {100 * result.inlier_share:.1f} %; residual RMS {result.rms_px:.3f} px, "
        f"max {result.max_px:.3f} px (undistorted RS pixels; undistorted with intrinsics: "
        f"RS {'yes' if result.undistorted[0] else 'no'}, "
        f"GS {'yes' if result.undistorted[1] else 'no'}).",
        "",
        "```",
        *("  ".join(f"{v: .6g}" for v in row) for row in h),
        "```",
        "",
        *_hint_lines(result.hints, "Notes", "Nothing to improve."),
        "## Distances",
        "",
        *_table(
            ("distance m", "pairs", "residual RMS px", "parallax px"),
            [
                (g.distance_mm / 1000, g.n_views, g.rms_px, g.parallax_px)
                for g in result.distance_groups
            ],
        ),
        "",
        "## Pairs",
        "",
        *_table(
            ("pair", "corners", "RMS px", "distance mm", "rejected"),
            [(p.name, p.n_corners, p.rms_px, p.distance_mm, p.rejected) for p in result.pairs],
        ),
        "",
        f"![detected corners]({corners_png})",
        "",
        f"![residuals, one colour per distance]({residuals_png})",
        "",
        f"![RS red, registered GS cyan]({overlay_png})",
        "",
    ]
    report = directory / "report.md"
    report.write_text("\n".join(lines))
    return report


def _points_by_distance(result: HomographyResult) -> list[tuple[np.ndarray, np.ndarray]]:
    """(RS points, residuals) per distance group (one group without distances)."""
    if result.distance_groups:
        return [_stack(result, g.pairs) for g in result.distance_groups]
    return [_stack(result, [p.name for p in result.pairs if not p.rejected])]


def _stack(result: HomographyResult, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    points = np.concatenate([result.points[n][1] for n in names])
    residuals = np.concatenate([result.residuals_px(n) for n in names])
    return points, residuals
