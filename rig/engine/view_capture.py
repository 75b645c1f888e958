"""Capturing still calibration views on the rig (``rig calibrate ... --live N``).

The daemon triggers both cameras with a plain schedule (one GS trigger at the middle
anchor), pairs the frames by trigger, and keeps a pair as a view when the board was
still (the RS frame matches the previous one within the sensor noise) and has moved
since the last view kept (a new pose). Views are written as PNG folders that the
offline calibration commands read.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from calibration.geometry import output_crop, output_geometry
from capture_sessions.timing import SessionTiming, plan_timing
from rig.engine.pairing import Pair, Pairer

if TYPE_CHECKING:
    from rig.daemon.daemon import RigDaemon
    from rig.engine.led_sweep import FrameTap

STILL_DN = 3.5  # mean |difference| of two still frames: noise only (2 DN sensor noise)
NEW_POSE_DN = 8.0  # mean |difference| from the last view kept: the board moved


def _gray(image: np.ndarray) -> np.ndarray:
    data = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    return data.astype(np.float32)


def capture_views(
    daemon: RigDaemon, tap: FrameTap, n_views: int, out_dir: Path, timeout_s: float = 120.0
) -> dict:
    """Trigger, pair and keep ``n_views`` still, distinct views; write rs/ and gs/ PNGs."""
    sync = daemon.sync
    config = daemon.config
    cal = daemon.calibration
    timing = SessionTiming(
        anchor_fractions=(0.5,),
        fps=config.capture.fps,
        rs_exposure_us=config.cameras.rs.exposure_us,
        gs_exposure_us=config.cameras.gs.exposure_us,
        gs_min_trigger_interval_us=config.cameras.gs.min_trigger_interval_us,
    )
    crop = output_crop(cal, config.capture.output_size, config.capture.crop)
    geometry = output_geometry(cal, crop, daemon.rs_sensor.readout_direction)
    schedule = plan_timing(timing, cal.timing, geometry, sync.info.capabilities).schedule
    rs_dir, gs_dir = out_dir / "rs", out_dir / "gs"
    rs_dir.mkdir(parents=True, exist_ok=True)
    gs_dir.mkdir(parents=True, exist_ok=True)
    tap.drain()
    start = sync.run_schedule(schedule)
    pairer = Pairer(
        schedule,
        start,
        sync.info.capabilities.tick_hz,
        cal.timing.rs_latency_us,
        cal.timing.gs_latency_us,
        sync.device_us_at,
    )
    kept, previous, last_kept, pairs_seen = 0, None, None, 0
    deadline = time.monotonic() + timeout_s
    try:
        while kept < n_views and time.monotonic() < deadline:
            for camera, frame in tap.drain():
                pairer.add_frame(camera, frame)
            now_us = sync.device_us_at(time.monotonic_ns())
            results = pairer.poll(now_us) if now_us is not None else []
            for pair in (r for r in results if isinstance(r, Pair)):
                pairs_seen += 1
                rs = _gray(pair.rs_frame.image)
                still = previous is not None and float(np.abs(rs - previous).mean()) < STILL_DN
                new = last_kept is None or float(np.abs(rs - last_kept).mean()) > NEW_POSE_DN
                previous = rs
                if still and new and kept < n_views:
                    name = f"view{kept:03d}.png"
                    cv2.imwrite(str(rs_dir / name), rs.astype(np.uint8))
                    cv2.imwrite(str(gs_dir / name), _gray(pair.gs_frame.image).astype(np.uint8))
                    last_kept = rs
                    kept += 1
            time.sleep(0.02)
    finally:
        sync.stop()
    if kept < n_views:
        raise RuntimeError(
            f"captured {kept} of {n_views} still views in {timeout_s:.0f} s ({pairs_seen} "
            "pairs seen): hold the board still for half a second in each pose, and move it "
            "to a clearly different pose between views"
        )
    return {
        "directory": str(out_dir),
        "rs_dir": str(rs_dir),
        "gs_dir": str(gs_dir),
        "views": kept,
        "pairs_seen": pairs_seen,
    }
