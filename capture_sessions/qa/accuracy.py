"""How far the anchor from the pixels is from the known one, against displacement and
against confidence: the tables of docs/qa-and-export.md ("How well it does") and of the
session report, measured the same way.

A pair is *within* when its estimate is within the QA's tolerance (``ANCHOR_TOLERANCE``
of the height) of the known anchor row; a pair without an estimate is not within. The
*compared* pairs are the estimates the QA compares (confidence ``MIN_CONFIDENCE`` or more).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from capture_sessions.qa.session import ANCHOR_TOLERANCE, MIN_CONFIDENCE

MOTION_EDGES = (0.0, 0.01, 0.03, 0.06, 0.10, math.inf)  # displacement, share of the width
CONFIDENCE_EDGES = (0.0, 0.25, 0.5, 0.75, math.inf)


@dataclass(frozen=True)
class PairError:
    """One pair: its error (share of the height; None without an estimate), displacement
    (95th percentile, share of the width) and confidence."""

    error_share: float | None
    motion_share: float
    confidence: float


@dataclass(frozen=True)
class AccuracyRow:
    """The pairs of one bin."""

    label: str
    pairs: int
    within: int
    median_error_share: float | None  # of the estimates

    def cells(self) -> list[str]:
        """The row as table cells: label, pairs, within (share), median absolute error (%)."""
        share = f"{self.within} ({100 * self.within / self.pairs:.1f} %)" if self.pairs else "-"
        median = "-" if self.median_error_share is None else f"{100 * self.median_error_share:.2f}"
        return [self.label, str(self.pairs), share, median]


TABLE_HEADER = [
    "",
    "pairs",
    f"within {100 * ANCHOR_TOLERANCE:.0f} %",
    "median error, absolute (% of height)",
]


def pair_error(anchor_row: float | None, true_row: float, height: int, width: int,
               motion_px: float, confidence: float) -> PairError:  # fmt: skip
    """A pair's ``PairError`` from its estimate (pair px; None without) and known row."""
    error = None if anchor_row is None else (anchor_row - true_row) / height
    return PairError(error, motion_px / width, confidence)


def within(pair: PairError) -> bool:
    """Whether the pair's estimate is within ``ANCHOR_TOLERANCE`` of the height."""
    return pair.error_share is not None and abs(pair.error_share) <= ANCHOR_TOLERANCE


def compared(pairs: Sequence[PairError]) -> list[PairError]:
    """The pairs whose estimate the QA compares (confidence ``MIN_CONFIDENCE`` or more)."""
    return [p for p in pairs if p.error_share is not None and p.confidence >= MIN_CONFIDENCE]


def _row(label: str, pairs: Sequence[PairError]) -> AccuracyRow:
    errors = [abs(p.error_share) for p in pairs if p.error_share is not None]
    median = float(np.median(errors)) if errors else None
    return AccuracyRow(label, len(pairs), sum(map(within, pairs)), median)


def _label(low: float, high: float, percent: bool) -> str:
    scale, unit = (100, " %") if percent else (1, "")
    if math.isinf(high):
        return f">= {scale * low:g}{unit}"
    return f"{scale * low:g} to {scale * high:g}{unit}"


def by_motion(pairs: Sequence[PairError]) -> list[AccuracyRow]:
    """One row per displacement bin (``MOTION_EDGES``, share of the width), then all."""
    rows = [
        _row(_label(low, high, True), [p for p in pairs if low <= p.motion_share < high])
        for low, high in zip(MOTION_EDGES[:-1], MOTION_EDGES[1:], strict=True)
    ]
    return [*rows, _row("all", pairs)]


def by_confidence(pairs: Sequence[PairError]) -> list[AccuracyRow]:
    """One row per confidence bin (``CONFIDENCE_EDGES``), then the pairs the QA compares."""
    rows = [
        _row(_label(low, high, False), [p for p in pairs if low <= p.confidence < high])
        for low, high in zip(CONFIDENCE_EDGES[:-1], CONFIDENCE_EDGES[1:], strict=True)
    ]
    return [*rows, _row(f"compared (>= {MIN_CONFIDENCE:g})", compared(pairs))]
