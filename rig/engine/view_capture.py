"""Capturing still calibration views on the rig (``rig calibrate ... --live N``).

The daemon triggers both cameras through the schedule-run loop with a plain schedule (one
GS trigger at the middle anchor), pairs the frames by trigger, and keeps a pair as a view
when the board was still (the RS frame matches the previous one within the sensor noise)
and has moved
since the last view kept (a new pose). Views are written as PNG folders that the
offline calibration commands read.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from capture_sessions.timing import plan_timing
from rig.engine.pairing import Drop, Pair, Pairer
from rig.engine.progress import Progress
from rig.engine.schedule_run import ClientBase, RunPorts, SegmentOutcome, run_schedule

STILL_DN = 3.5  # mean |difference| of two still frames: noise only (2 DN sensor noise)
NEW_POSE_DN = 8.0  # mean |difference| from the last view kept: the board moved
PAIR_DEADLINE_US = 500_000.0
SETTLE_S = 0.1


def _gray(image: np.ndarray) -> np.ndarray:
    data = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    return data.astype(np.float32)


class _ViewKeeper(ClientBase):
    """Keeps still, new views from the pairs until it has enough or time is up."""

    def __init__(
        self, n_views: int, rs_dir: Path, gs_dir: Path, timeout_s: float, progress: Progress
    ) -> None:
        self.n_views = n_views
        self.progress = progress
        self.rs_dir, self.gs_dir = rs_dir, gs_dir
        self.deadline_s = time.monotonic() + timeout_s
        self.kept = 0
        self.pairs_seen = 0
        self._previous: np.ndarray | None = None
        self._last_kept: np.ndarray | None = None

    def on_results(self, results: list[Pair | Drop]) -> None:
        """Keep a pair when the board was still and has moved since the last view."""
        for pair in (r for r in results if isinstance(r, Pair)):
            self.pairs_seen += 1
            rs = _gray(pair.rs_frame.image)
            previous, last_kept = self._previous, self._last_kept
            still = previous is not None and float(np.abs(rs - previous).mean()) < STILL_DN
            new = last_kept is None or float(np.abs(rs - last_kept).mean()) > NEW_POSE_DN
            self._previous = rs
            if still and new and self.kept < self.n_views:
                name = f"view{self.kept:03d}.png"
                cv2.imwrite(str(self.rs_dir / name), rs.astype(np.uint8))
                cv2.imwrite(str(self.gs_dir / name), _gray(pair.gs_frame.image).astype(np.uint8))
                self._last_kept = rs
                self.kept += 1
                self.progress.count(f"view {self.kept}/{self.n_views} kept", self.kept)

    def check(self, pairer: Pairer) -> SegmentOutcome | None:
        """Done with enough views or at the deadline."""
        if self.kept >= self.n_views or time.monotonic() >= self.deadline_s:
            return SegmentOutcome.DONE
        return None


def capture_views(
    ports: RunPorts,
    n_views: int,
    out_dir: Path,
    timeout_s: float = 120.0,
    progress: Progress | None = None,
) -> dict:
    """Trigger, pair and keep ``n_views`` still, distinct views; write rs/ and gs/ PNGs.

    ``progress`` counts the views kept.
    """
    progress = progress or Progress("view capture", n_views, "view")
    progress.count("hold the board still in a new pose", 0)
    context = ports.context
    cal = context.calibration
    timing = context.session_timing((0.5,), "auto")
    geometry = context.session_geometry().geometry
    schedule = plan_timing(timing, cal.timing, geometry, ports.sync.info.capabilities).schedule
    rs_dir, gs_dir = out_dir / "rs", out_dir / "gs"
    rs_dir.mkdir(parents=True, exist_ok=True)
    gs_dir.mkdir(parents=True, exist_ok=True)
    keeper = _ViewKeeper(n_views, rs_dir, gs_dir, timeout_s, progress)
    result = run_schedule(ports, schedule, keeper, deadline_us=PAIR_DEADLINE_US, settle_s=SETTLE_S)
    if result.outcome is SegmentOutcome.PAUSED:
        raise RuntimeError(
            f"view capture stopped by a device fault: {ports.faults.current} "
            f"({keeper.kept} of {n_views} views kept)"
        )
    if keeper.kept < n_views:
        raise RuntimeError(
            f"captured {keeper.kept} of {n_views} still views in {timeout_s:.0f} s "
            f"({keeper.pairs_seen} pairs seen): hold the board still for half a second in "
            "each pose, and move it to a clearly different pose between views"
        )
    return {
        "directory": str(out_dir),
        "rs_dir": str(rs_dir),
        "gs_dir": str(gs_dir),
        "views": keeper.kept,
        "pairs_seen": keeper.pairs_seen,
    }
