"""Plots as inline SVG, written by hand: axes with ticks, points, lines, bars, marks.

Small on purpose (docs/decisions/0009-report-plots-as-inline-svg.md): the report needs a
few scatter, line, histogram and timeline plots, which are a handful of SVG elements each.
``Plot`` maps data coordinates to a fixed-size canvas; ``svg()`` closes it into one
``<svg>`` element ready to paste into HTML.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from html import escape

import numpy as np

WIDTH_PX = 460
HEIGHT_PX = 280
MARGIN_PX = (28, 16, 44, 58)  # top, right, bottom, left
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


def nice_ticks(low: float, high: float, count: int = 5) -> list[float]:
    """About ``count`` round tick values covering [low, high]."""
    if not math.isfinite(low) or not math.isfinite(high) or high <= low:
        return [low]
    raw = (high - low) / max(1, count)
    magnitude = 10 ** math.floor(math.log10(raw))
    step = next(m * magnitude for m in (1, 2, 2.5, 5, 10) if m * magnitude >= raw)
    first = math.ceil(low / step) * step
    return [first + i * step for i in range(int((high - first) / step + 1e-9) + 1)]


def _label(value: float) -> str:
    """A tick label: no trailing zeros."""
    return f"{value:.6g}" if abs(value) >= 1e-9 else "0"


def padded_range(values: Sequence[float], pad: float = 0.05) -> tuple[float, float]:
    """(low, high) of the finite ``values`` widened by ``pad`` of their span (never empty)."""
    finite = [v for v in values if v is not None and math.isfinite(v)]
    if not finite:
        return 0.0, 1.0
    low, high = min(finite), max(finite)
    span = high - low or max(abs(high), 1.0)
    return low - pad * span, high + pad * span


class Plot:
    """One plot: a title, axis labels, data ranges, and the SVG elements drawn so far."""

    def __init__(
        self,
        title: str,
        x_label: str,
        y_label: str,
        x_range: tuple[float, float],
        y_range: tuple[float, float],
    ) -> None:
        """An empty plot with axes over ``x_range`` and ``y_range``."""
        self.title, self.x_label, self.y_label = title, x_label, y_label
        self.x_range, self.y_range = x_range, y_range
        self.elements: list[str] = []
        self.legend: list[tuple[str, str]] = []

    def x(self, value: float) -> float:
        """Canvas x of a data x."""
        top, right, bottom, left = MARGIN_PX
        low, high = self.x_range
        return left + (value - low) / (high - low or 1.0) * (WIDTH_PX - left - right)

    def y(self, value: float) -> float:
        """Canvas y of a data y (up is larger)."""
        top, right, bottom, left = MARGIN_PX
        low, high = self.y_range
        return HEIGHT_PX - bottom - (value - low) / (high - low or 1.0) * (HEIGHT_PX - top - bottom)

    def points(
        self, xs: Sequence[float], ys: Sequence[float], colour: str, label: str = ""
    ) -> None:
        """Dots at (x, y); pairs with a None or non-finite coordinate are left out."""
        for x, y in zip(xs, ys, strict=True):
            if x is None or y is None or not (math.isfinite(x) and math.isfinite(y)):
                continue
            self.elements.append(
                f'<circle cx="{self.x(x):.1f}" cy="{self.y(y):.1f}" r="2.5" fill="{colour}" '
                'fill-opacity="0.75"/>'
            )
        self._legend(label, colour)

    def line(self, xs: Sequence[float], ys: Sequence[float], colour: str, label: str = "",
             dashed: bool = False) -> None:  # fmt: skip
        """A polyline through (x, y), broken at non-finite values."""
        runs: list[list[str]] = [[]]
        for x, y in zip(xs, ys, strict=True):
            if math.isfinite(x) and math.isfinite(y):
                runs[-1].append(f"{self.x(x):.1f},{self.y(y):.1f}")
            elif runs[-1]:
                runs.append([])
        dash = ' stroke-dasharray="5 4"' if dashed else ""
        for run in runs:
            if len(run) > 1:
                self.elements.append(
                    f'<polyline points="{" ".join(run)}" fill="none" stroke="{colour}" '
                    f'stroke-width="1.6"{dash}/>'
                )
        self._legend(label, colour)

    def bars(self, edges: Sequence[float], counts: Sequence[float], colour: str,
             label: str = "") -> None:  # fmt: skip
        """A histogram: one bar per bin between consecutive ``edges``."""
        for left, right, count in zip(edges[:-1], edges[1:], counts, strict=True):
            if count <= 0:
                continue
            x0, x1, y1 = self.x(left), self.x(right), self.y(count)
            self.elements.append(
                f'<rect x="{x0:.1f}" y="{y1:.1f}" width="{max(0.5, x1 - x0 - 0.5):.1f}" '
                f'height="{self.y(0) - y1:.1f}" fill="{colour}"/>'
            )
        self._legend(label, colour)

    def vline(self, x: float, colour: str, label: str = "") -> None:
        """A vertical line across the plot at data ``x``."""
        top, _, bottom, _ = MARGIN_PX
        self.elements.append(
            f'<line x1="{self.x(x):.1f}" x2="{self.x(x):.1f}" y1="{top}" '
            f'y2="{HEIGHT_PX - bottom}" stroke="{colour}" stroke-width="1.4"/>'
        )
        self._legend(label, colour)

    def span(self, x0: float, x1: float, colour: str, label: str = "") -> None:
        """A shaded vertical band from data ``x0`` to ``x1``."""
        top, _, bottom, _ = MARGIN_PX
        self.elements.append(
            f'<rect x="{self.x(x0):.1f}" y="{top}" width="{max(1.0, self.x(x1) - self.x(x0)):.1f}" '
            f'height="{HEIGHT_PX - top - bottom}" fill="{colour}" fill-opacity="0.25"/>'
        )
        self._legend(label, colour)

    def ticks_at(self, xs: Sequence[float], y0: float, y1: float, colour: str,
                 label: str = "") -> None:  # fmt: skip
        """Short vertical marks at each data x, from data y ``y0`` to ``y1``."""
        for x in xs:
            self.elements.append(
                f'<line x1="{self.x(x):.1f}" x2="{self.x(x):.1f}" y1="{self.y(y0):.1f}" '
                f'y2="{self.y(y1):.1f}" stroke="{colour}" stroke-width="1.2"/>'
            )
        self._legend(label, colour)

    def _legend(self, label: str, colour: str) -> None:
        if label and (label, colour) not in self.legend:
            self.legend.append((label, colour))

    def svg(self) -> str:
        """The plot as one ``<svg>`` element (axes, ticks, labels, legend, data)."""
        top, right, bottom, left = MARGIN_PX
        x0, x1 = left, WIDTH_PX - right
        y0, y1 = HEIGHT_PX - bottom, top
        parts = [
            f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH_PX}" height="{HEIGHT_PX}" '
            f'viewBox="0 0 {WIDTH_PX} {HEIGHT_PX}" role="img" aria-label="{escape(self.title)}">',
            f'<rect width="{WIDTH_PX}" height="{HEIGHT_PX}" fill="white"/>',
            f'<text x="{WIDTH_PX / 2}" y="17" text-anchor="middle" font-size="13" '
            f'font-weight="bold">{escape(self.title)}</text>',
        ]
        for tick in nice_ticks(*self.x_range):
            cx = self.x(tick)
            parts.append(
                f'<line x1="{cx:.1f}" x2="{cx:.1f}" y1="{y0}" y2="{y0 + 4}" stroke="#333"/>'
            )
            parts.append(
                f'<text x="{cx:.1f}" y="{y0 + 15}" text-anchor="middle" font-size="10">'
                f"{_label(tick)}</text>"
            )
        for tick in nice_ticks(*self.y_range):
            cy = self.y(tick)
            parts.append(f'<line x1="{x0}" x2="{x1}" y1="{cy:.1f}" y2="{cy:.1f}" stroke="#eee"/>')
            parts.append(
                f'<text x="{x0 - 5}" y="{cy + 3:.1f}" text-anchor="end" font-size="10">'
                f"{_label(tick)}</text>"
            )
        parts.append(f"<g>{''.join(self.elements)}</g>")
        parts.append(
            f'<path d="M{x0},{y1} V{y0} H{x1}" fill="none" stroke="#333" stroke-width="1"/>'
        )
        parts.append(
            f'<text x="{(x0 + x1) / 2}" y="{HEIGHT_PX - 8}" text-anchor="middle" '
            f'font-size="11">{escape(self.x_label)}</text>'
        )
        parts.append(
            f'<text x="14" y="{(y0 + y1) / 2}" text-anchor="middle" font-size="11" '
            f'transform="rotate(-90 14 {(y0 + y1) / 2})">{escape(self.y_label)}</text>'
        )
        for i, (label, colour) in enumerate(self.legend):
            ly = top + 4 + 14 * i
            parts.append(f'<rect x="{x1 - 130}" y="{ly}" width="10" height="10" fill="{colour}"/>')
            parts.append(f'<text x="{x1 - 116}" y="{ly + 9}" font-size="10">{escape(label)}</text>')
        parts.append("</svg>")
        return "".join(parts)


def histogram(
    values: Sequence[float], bins: int = 30, min_span: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(edges, counts) of the finite ``values`` over their padded range, ``min_span`` wide
    at least (around its middle)."""
    finite = np.asarray([v for v in values if v is not None and math.isfinite(v)], float)
    low, high = padded_range(finite.tolist(), 0.02)
    if high - low < min_span:
        middle = (low + high) / 2
        low, high = middle - min_span / 2, middle + min_span / 2
    counts, edges = np.histogram(finite, bins=bins, range=(low, high))
    return edges, counts
