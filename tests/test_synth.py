"""`rig synth stitch`: RS frames stitched from a simulated high-rate GS video match the
simulator's own RS render of the same motion, and their anchor rows are the requested ones."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture_sessions.format import PAIR_RECORD_KEYS
from capture_sessions.qa.anchor import estimate_anchor
from rig.backends.sim.render import RS_CAMERA_DEFAULT, Camera, render_gs, render_rs
from rig.backends.sim.scene import scene_from_config
from rig.backends.sim.trajectory import trajectory_from_config
from rig.testing.cli import run_rig

VIDEO_FPS = 2000.0
RS_FPS = 25.0
GAMMA = 0.5  # readout 20 ms of the 40 ms RS frame interval
EXPOSURE_US = 50.0  # short: a row and a video frame are close to instants
T0_US = 1_000_000.0
ANCHORS = (0.0, 0.5, 1.0)


@pytest.fixture(scope="module")
def world():
    scene = scene_from_config({"seed": 3})
    trajectory = trajectory_from_config(
        {"kind": "constant", "angular_velocity_deg_s": [0.0, 40.0, 0.0], "t0_us": T0_US}
    )
    camera = Camera(dataclasses.replace(RS_CAMERA_DEFAULT, noise_sigma_dn=0.0))
    return scene, trajectory, camera


@pytest.fixture(scope="module")
def stitched(world, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2 kHz GS video of 1.5 RS frame intervals, stitched by the CLI."""
    scene, trajectory, camera = world
    root = tmp_path_factory.mktemp("synth")
    frames = root / "frames"
    frames.mkdir()
    for i in range(round(1.5 / RS_FPS * VIDEO_FPS) + 1):
        image = render_gs(scene, trajectory, camera, T0_US + i * 1e6 / VIDEO_FPS, EXPOSURE_US)
        assert cv2.imwrite(str(frames / f"{i:05d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    result = run_rig(
        "synth", "stitch", "--frames", str(frames), "--fps", str(VIDEO_FPS),
        "--readout-ratio", str(GAMMA), "--rs-fps", str(RS_FPS),
        "--anchors", ",".join(map(str, ANCHORS)), "--out", str(root / "out"), timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    return root / "out"


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]


def _rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def test_stitched_rs_matches_the_simulators_rs_render(world, stitched: Path) -> None:
    scene, trajectory, camera = world
    records = _records(stitched)
    assert [r["pair_index"] for r in records] == list(range(len(records)))
    assert all(list(r) == list(PAIR_RECORD_KEYS) for r in records)
    assert {r["rs_frame_seq"] for r in records} == {0, 1}  # 1.5 intervals: two readouts fit
    height = camera.height_px
    readout_us = GAMMA / RS_FPS * 1e6
    for record in records:
        assert record["line_time_us"] == pytest.approx(readout_us / (height - 1))
        assert record["anchor_row_output"] == pytest.approx(
            record["anchor_fraction"] * (height - 1)
        )
    for k in (0, 1):
        (record,) = [r for r in records if r["rs_frame_seq"] == k and r["anchor_slot"] == 0]
        start_us = T0_US + record["rs_trigger_time_us"]
        truth = render_rs(
            scene, trajectory, camera, start_us, record["line_time_us"], EXPOSURE_US
        ).astype(np.float32)
        rs = _rgb(stitched / record["rs_path"]).astype(np.float32)
        other = render_rs(  # the same RS render a readout later: what a wrong row time gives
            scene, trajectory, camera, start_us + 2000.0, record["line_time_us"], EXPOSURE_US
        ).astype(np.float32)
        error = np.abs(rs - truth).mean()
        assert error < 1.5, error  # DN; interpolating between frames 0.5 ms apart
        assert error < 0.25 * np.abs(other - truth).mean()


def test_stitched_pairs_have_the_requested_anchor_rows(world, stitched: Path) -> None:
    scene, trajectory, camera = world
    height = camera.height_px
    for record in _records(stitched):
        rs = _rgb(stitched / record["rs_path"])
        gs = _rgb(stitched / record["gs_path"])
        truth = render_gs(
            scene, trajectory, camera, T0_US + record["gs_trigger_time_us"], EXPOSURE_US
        ).astype(np.float32)
        assert np.abs(gs.astype(np.float32) - truth).mean() < 1.5
        estimate = estimate_anchor(rs, gs)
        assert estimate.anchor_row is not None, estimate
        assert abs(estimate.anchor_row - record["anchor_row_output"]) < 0.03 * height, (
            record["anchor_fraction"],
            estimate,
        )
