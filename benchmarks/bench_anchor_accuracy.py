"""Anchor accuracy benchmark: the anchor from the pixels against the known one, on the
project's large-motion synthetic set (``capture_sessions.qa.synthetic_pairs``, all 120
pairs; `tests/test_qa.py` measures a subset) and, when ``RIG_RS_GS_PAIRS`` names their
folder, on the public Fastec/Carla-style pairs.

Prints `name: value unit` lines (the share within 3 % of the height, and of the estimates
the QA compares), then the tables of docs/qa-and-export.md: the error against
displacement (the synthesiser's true one; the public pairs' as estimated) and against
confidence (`--tables`).

    python benchmarks/bench_anchor_accuracy.py [--tables]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import cv2
import numpy as np

from capture_sessions.qa.accuracy import (
    TABLE_HEADER,
    PairError,
    by_confidence,
    by_motion,
    compared,
    pair_error,
    within,
)
from capture_sessions.qa.anchor import estimate_anchor
from capture_sessions.qa.images import read_image
from capture_sessions.qa.session import MIN_CONFIDENCE
from capture_sessions.qa.synthetic_pairs import large_motion_specs, synthesise


def measured(rs: np.ndarray, gs: np.ndarray, anchor_row: float,
             motion_px: float | None = None) -> PairError:  # fmt: skip
    """The estimate of one pair against its known anchor row; its displacement is
    ``motion_px`` where known, else the estimate's."""
    estimate = estimate_anchor(rs, gs)
    height, width = rs.shape[:2]
    motion = estimate.motion_px if motion_px is None else motion_px
    return pair_error(estimate.anchor_row, anchor_row, height, width, motion,
                      estimate.confidence)  # fmt: skip


def synthetic_pairs() -> list[PairError]:
    """The whole large-motion set, against its true displacement."""
    out = []
    for spec in large_motion_specs():
        pair = synthesise(spec)
        out.append(measured(pair.rs, pair.gs, pair.anchor_row, pair.motion_px))
    return out


def public_pairs(folder: Path) -> list[PairError]:
    """Every ``seq_*`` folder's RS against its first-row and middle-row GS."""
    out = []
    for seq in sorted(folder.glob("*/seq_*")):
        rs = read_image(seq / "rs_1.png")
        out.append(measured(rs, read_image(seq / "gs_1_f.png"), 0.0))
        out.append(measured(rs, read_image(seq / "gs_1_m.png"), (rs.shape[0] - 1) / 2))
    return out


def report(name: str, pairs: list[PairError], tables: bool) -> None:
    """Print the shares, and the tables if asked."""
    confident = compared(pairs)
    inside = sum(map(within, pairs))
    print(f"anchor_within_3pct_{name}: {100 * inside / len(pairs):.1f} % ({inside}/{len(pairs)})")
    good = sum(map(within, confident))
    print(f"anchor_compared_within_3pct_{name}: {100 * good / max(1, len(confident)):.1f} % "
          f"({good}/{len(confident)} with confidence >= {MIN_CONFIDENCE})")  # fmt: skip
    if tables:
        for title, rows in (("displacement (% of width)", by_motion(pairs)),
                            ("confidence", by_confidence(pairs))):  # fmt: skip
            print(f"\n{name}, by {title}:\n")
            print("| " + " | ".join(TABLE_HEADER) + " |")
            print("|" + "---|" * len(TABLE_HEADER))
            for row in rows:
                print("| " + " | ".join(row.cells()) + " |")
        print()


def main() -> None:
    """Measure both sets and print."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tables", action="store_true", help="print the tables too")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    report("synthetic", synthetic_pairs(), args.tables)
    folder = os.environ.get("RIG_RS_GS_PAIRS")
    if folder and Path(folder).is_dir():
        report("public", public_pairs(Path(folder)), args.tables)
    else:
        print("anchor_within_3pct_public: skipped (set RIG_RS_GS_PAIRS to the public pairs)")


if __name__ == "__main__":
    main()
