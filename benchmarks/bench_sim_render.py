"""Simulated RS/GS render time at the default resolution and at 1080p.

Prints ``name: value unit`` lines: medians over several renders after a warm-up, and a
baseline measured in the same run (one cv2.remap of a 1080p RGB frame: the floor of any
per-pixel work).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable

import cv2
import numpy as np

from rig.backends.sim.led import LedConfig
from rig.backends.sim.optics import Intrinsics
from rig.backends.sim.render import (
    GS_CAMERA_DEFAULT,
    RS_CAMERA_DEFAULT,
    Camera,
    render_gs,
    render_rs,
)
from rig.backends.sim.scene import SceneConfig, build_scene
from rig.backends.sim.trajectory import trajectory_from_config

WARMUP = 3
REPEATS = 21
EXPOSURE_US = 5000.0
FRAME_PERIOD_US = 33_333.0


def median_ms(fn: Callable[[int], object]) -> float:
    """Median wall time of ``fn(i)`` in ms over REPEATS calls, after WARMUP calls."""
    for i in range(WARMUP):
        fn(i)
    times = []
    for i in range(REPEATS):
        start = time.perf_counter()
        fn(i)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def bench_pair(suffix: str, intrinsics_rs: Intrinsics, intrinsics_gs: Intrinsics) -> None:
    """Time RS and GS renders of one resolution along a hand-held trajectory."""
    scene = build_scene(SceneConfig(led=LedConfig(on_intervals_us=((0.0, 1e5),))))
    trajectory = trajectory_from_config({"kind": "handheld"})
    rs = Camera(dataclasses.replace(RS_CAMERA_DEFAULT, intrinsics=intrinsics_rs))
    gs = Camera(dataclasses.replace(GS_CAMERA_DEFAULT, intrinsics=intrinsics_gs))
    line_time_us = 20_000.0 / intrinsics_rs.height_px  # 20 ms readout
    rs_ms = median_ms(
        lambda i: render_rs(
            scene, trajectory, rs, i * FRAME_PERIOD_US, line_time_us, EXPOSURE_US, "top_down"
        )
    )
    gs_ms = median_ms(lambda i: render_gs(scene, trajectory, gs, i * FRAME_PERIOD_US, EXPOSURE_US))
    print(f"sim_render_ms_rs{suffix}: {rs_ms:.2f} ms")
    print(f"sim_render_ms_gs{suffix}: {gs_ms:.2f} ms")


def bench_baseline_remap_1080p() -> None:
    """One bilinear cv2.remap of a 1080p RGB frame."""
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, size=(1080, 1920, 3), dtype=np.uint8)
    map_x, map_y = np.meshgrid(np.arange(1920, dtype=np.float32), np.arange(1080, dtype=np.float32))
    map_x += 0.3
    ms = median_ms(lambda i: cv2.remap(frame, map_x, map_y, cv2.INTER_LINEAR))
    print(f"baseline_remap_ms_1080p: {ms:.2f} ms")


def main() -> None:
    """Run all benchmarks."""
    bench_pair("", RS_CAMERA_DEFAULT.intrinsics, GS_CAMERA_DEFAULT.intrinsics)
    full_hd = Intrinsics(1920, 1080, 1500.0, 1500.0, 959.5, 539.5)
    full_hd_gs = Intrinsics(
        1920, 1080, 1536.0, 1533.0, 966.0, 532.5, GS_CAMERA_DEFAULT.intrinsics.dist
    )
    bench_pair("_1080p", full_hd, full_hd_gs)
    bench_baseline_remap_1080p()


if __name__ == "__main__":
    main()
