"""Pictures of a timing calibration: the RS line fit and the GS brightness trapezoid.

- ``rs_fit.png``: LED delay (+ w/2 - E_rs/2) against the band's centre row, with the
  fitted line ``L_rs + r * tau``; residuals magnified below it.
- ``gs_trapezoid.png``: GS brightness against the delay after the GS trigger, with the
  fitted 50 % crossings (``L_gs - w/2`` and ``L_gs - w/2 + E_gs``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

WIDTH_PX, HEIGHT_PX, MARGIN_PX = 640, 360, 50
BLUE, RED, WHITE, GREY = (255, 140, 0), (0, 0, 230), (255, 255, 255), (110, 110, 110)


def _plot(
    xs: np.ndarray,
    ys: np.ndarray,
    lines: Sequence[tuple[np.ndarray, np.ndarray]],
    marks_x: Sequence[float],
    title: str,
    x_label: str,
    y_label: str,
) -> np.ndarray:
    """A scatter plot with fitted lines and vertical marks, drawn with OpenCV."""
    canvas = np.full((HEIGHT_PX, WIDTH_PX, 3), 20, np.uint8)
    x_lo, x_hi = float(xs.min()), float(xs.max())
    y_lo, y_hi = float(ys.min()), float(ys.max())
    x_span, y_span = max(x_hi - x_lo, 1e-9), max(y_hi - y_lo, 1e-9)

    def to_px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u = MARGIN_PX + (np.asarray(x) - x_lo) / x_span * (WIDTH_PX - 2 * MARGIN_PX)
        v = HEIGHT_PX - MARGIN_PX - (np.asarray(y) - y_lo) / y_span * (HEIGHT_PX - 2 * MARGIN_PX)
        return np.stack([u, v], axis=-1).round().astype(np.int32)

    cv2.rectangle(
        canvas, (MARGIN_PX, MARGIN_PX), (WIDTH_PX - MARGIN_PX, HEIGHT_PX - MARGIN_PX), GREY, 1
    )
    for x in marks_x:
        u = int(to_px(np.array([x]), np.array([y_lo]))[0, 0])
        cv2.line(canvas, (u, MARGIN_PX), (u, HEIGHT_PX - MARGIN_PX), RED, 1)
    for line_x, line_y in lines:
        cv2.polylines(canvas, [to_px(line_x, line_y)], False, RED, 1, cv2.LINE_AA)
    for u, v in to_px(xs, ys):
        cv2.circle(canvas, (int(u), int(v)), 3, BLUE, -1, cv2.LINE_AA)
    cv2.putText(canvas, title, (MARGIN_PX, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.5, WHITE, 1)
    cv2.putText(
        canvas,
        f"{x_label}: {x_lo:.1f} .. {x_hi:.1f}",
        (MARGIN_PX, HEIGHT_PX - 18),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.4,
        WHITE,
        1,
    )
    cv2.putText(
        canvas,
        f"{y_label}: {y_lo:.1f} .. {y_hi:.1f}",
        (WIDTH_PX - 300, HEIGHT_PX - 18),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.4,
        WHITE,
        1,
    )
    return canvas


def write_timing_report(directory: Path, fit: Mapping[str, Any], calibration_id: str) -> Path:
    """Write rs_fit.png, gs_trapezoid.png and report.md into ``directory``; return the .md."""
    directory.mkdir(parents=True, exist_ok=True)
    pulse_us = fit["pulse_us"]
    rs = np.asarray(fit["rs_samples"], dtype=np.float64)
    gs = np.asarray(fit["gs_samples"], dtype=np.float64)
    tau, latency = fit["line_time_us"], fit["rs_latency_us"]
    rows, y = rs[:, 1], rs[:, 0]
    line_rows = np.array([rows.min(), rows.max()])
    rs_picture = _plot(
        rows,
        y,
        [(line_rows, latency + fit.get("rs_exposure_us", 0) / 2 - pulse_us / 2 + line_rows * tau)],
        [],
        f"RS: tau {tau:.4f} us/row, L_rs {latency:.2f} us",
        "band centre row",
        "LED delay us",
    )
    cv2.imwrite(str(directory / "rs_fit.png"), rs_picture)
    rise = fit["gs_latency_us"] - pulse_us / 2
    gs_picture = _plot(
        gs[:, 0],
        gs[:, 1],
        [],
        [rise, rise + fit["gs_exposure_us"]],
        f"GS: L_gs {fit['gs_latency_us']:.2f} us, E_gs {fit['gs_exposure_us']:.1f} us",
        "delay after GS trigger us",
        "brightness DN",
    )
    cv2.imwrite(str(directory / "gs_trapezoid.png"), gs_picture)
    quantities = [
        ("line time tau", tau, fit["line_time_uncertainty_us"], 5),
        ("RS latency L_rs", latency, fit["rs_latency_uncertainty_us"], 2),
        ("GS latency L_gs", fit["gs_latency_us"], fit["gs_latency_uncertainty_us"], 2),
        ("GS exposure E_gs", fit["gs_exposure_us"], fit["gs_exposure_uncertainty_us"], 2),
    ]
    lines = [
        f"# Timing calibration {calibration_id}",
        "",
        "| quantity | value | 1 sigma |",
        "|---|---|---|",
    ]
    lines += [
        f"| {name} | {value:.{digits}f} us | {sigma:.{digits}f} us |"
        for name, value, sigma, digits in quantities
    ]
    error_rows = fit["verify_measured_row"] - fit["verify_anchor_row"]
    lines += [
        "",
        f"{len(rs)} RS band centres (fit residual {fit['rs_residual_rms_rows']:.3f} rows RMS), "
        f"{len(gs)} GS brightness samples, LED pulse {pulse_us:g} us.",
        "",
        f"Verification: anchor commanded on sensor row {fit['verify_anchor_row']:.2f}; an LED "
        f"pulse at the GS mid-exposure lit row {fit['verify_measured_row']:.2f} "
        f"(error {error_rows:+.3f} rows).",
        "",
        "![RS line fit](rs_fit.png) ![GS trapezoid](gs_trapezoid.png)",
    ]
    report = directory / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return report
