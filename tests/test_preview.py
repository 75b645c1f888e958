"""The rerun preview: its measurements on synthetic images, and headless on the simulated rig.

The headless tests run `rig daemon` on the simulated rig, record `rig preview --save` for a
few seconds and read the recording back with the `rerun` CLI (`rrd verify`, `rrd print`).
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.preview import metrics as preview_metrics
from rig.preview import paths
from rig.testing.cli import RIG, rig_env
from rig.testing.sim_rig import SimRig

RERUN = str(Path(sys.executable).parent / "rerun")
STILL_WITH_BOARD = ("sim.trajectory.kind=static", "sim.scene.charuco.squares=[11,8]")
CHUNK_LINE = re.compile(r"^Chunk\(\w+\) with (\d+) rows .* - (/\S+) - data columns: \[(.*)\]$")


def _texture(height: int = 300, width: int = 300, seed: int = 0) -> np.ndarray:
    """Band-limited noise with strong gradients everywhere (uint8)."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (height, width)).astype(np.float32), (0, 0), 2.0)
    return cv2.normalize(noise, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def _warp(image: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """``out(x + dx, y + dy) = image(x, y)`` for smooth per-pixel (dx, dy)."""
    ys, xs = np.indices(image.shape, dtype=np.float32)
    return cv2.remap(image, xs - dx.astype(np.float32), ys - dy.astype(np.float32), cv2.INTER_CUBIC)


def test_residual_is_the_shift_between_the_views() -> None:
    rs = _texture()
    gs = _warp(rs, np.full(rs.shape, 1.5), np.full(rs.shape, -2.0))
    metrics = preview_metrics.measure_pair(rs, gs)
    assert metrics.residual_px == pytest.approx(2.5, abs=0.15)
    assert preview_metrics.measure_pair(rs, rs).residual_px < 0.05
    assert metrics.board is None and metrics.parallax_px is None


def test_per_row_displacement_crosses_zero_at_the_anchor_row() -> None:
    """RS under a horizontal pan: displacement grows linearly with the distance to row k."""
    rs = _texture(seed=1)
    rows = np.indices(rs.shape)[0].astype(np.float64)
    for anchor_row in (0.0, 75.0, 149.5):
        gs = _warp(rs, 0.03 * (rows - anchor_row), np.zeros(rs.shape))
        metrics = preview_metrics.measure_pair(gs, rs)  # either direction: the sign is normalised
        curve = metrics.displacement_px
        valid = np.isfinite(curve)
        assert valid.sum() > 250
        assert np.polyfit(np.flatnonzero(valid), curve[valid], 1)[0] > 0  # rises downwards
        assert metrics.estimated_anchor_row == pytest.approx(anchor_row, abs=3.0)
    assert (
        preview_metrics.measure_pair(rs, rs).estimated_anchor_row is None
    )  # no motion: no estimate


def test_board_residual_and_parallax_separate_depths() -> None:
    """The board moves 4 px, the background 1 px: residual 4 px, parallax 3 px."""
    board = cv2.aruco.CharucoBoard(
        (6, 5), 0.04, 0.03, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100)
    )
    board_image = board.generateImage((180, 150), marginSize=6)
    background = _texture(seed=2)

    def view(board_dx: float, background_dx: float) -> np.ndarray:
        image = _warp(background, np.full(background.shape, background_dx), np.zeros((300, 300)))
        shifted = _warp(board_image, np.full(board_image.shape, board_dx), np.zeros((150, 180)))
        image[60:210, 60:240] = shifted
        return image

    rs, gs = view(0.0, 0.0), view(4.0, 1.0)
    metrics = preview_metrics.measure_pair(rs, gs)
    assert metrics.board is not None and metrics.board.markers >= 10
    assert metrics.board.residual_px == pytest.approx(4.0, abs=0.3)
    assert metrics.parallax_px == pytest.approx(3.0, abs=0.5)
    assert preview_metrics.measure_pair(rs, rs).board.residual_px < 0.1


def test_exposure_stats_count_the_clipped_ends_as_the_qa_does() -> None:
    from capture_sessions.qa.session import DARK_LEVEL, SATURATED_LEVEL
    from rig.preview.exposure import HISTOGRAM_BINS, exposure_stats

    image = np.full((100, 200, 3), 128, np.uint8)
    image[:10] = SATURATED_LEVEL  # 10 % at the QA's saturation level
    image[10:15] = DARK_LEVEL  # 5 % at its dark level
    image[15:20] = DARK_LEVEL + 1  # just above it: not dark
    stats = exposure_stats(image)
    assert stats.saturated_share == pytest.approx(0.10)
    assert stats.dark_share == pytest.approx(0.05)
    assert stats.histogram.shape == (HISTOGRAM_BINS,) and stats.histogram.sum() == 100 * 200
    assert stats.histogram[128 * HISTOGRAM_BINS // 256] == 80 * 200


def test_trigger_jitter_is_the_spread_of_the_period() -> None:
    periods = [33_333.0, 33_343.0, 33_323.0, 33_333.0]
    times = np.concatenate([[0.0], np.cumsum(periods)])
    edges = list(enumerate(times))
    assert preview_metrics.trigger_jitter_us(edges) == pytest.approx(np.std(periods))
    # a new schedule run restarts the frame index: that step is not a period
    restarted = edges + [(0, 9e6), (1, 9e6 + 33_333.0)]
    assert preview_metrics.trigger_jitter_us(restarted) == pytest.approx(
        np.std(periods + [33_333.0])
    )
    assert preview_metrics.trigger_jitter_us(edges[:3]) is None


def test_preview_without_a_display_says_what_to_do() -> None:
    env = {k: v for k, v in rig_env().items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run(
        [*RIG, "preview", "--socket", "/nonexistent.sock"],
        capture_output=True,
        text=True,
        env=env,
        timeout=30,
    )
    assert result.returncode != 0
    assert "--web" in result.stderr and "--save" in result.stderr


def _rows_per_entity(rrd: Path) -> dict[tuple[str, str], int]:
    """Rows per (entity path, archetype) in a recording, from `rerun rrd print`."""
    verify = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True)
    assert printed.returncode == 0, printed.stderr
    rows: dict[tuple[str, str], int] = {}
    for line in printed.stdout.splitlines():
        match = CHUNK_LINE.match(line)
        if match:
            archetype = match.group(3).split(":", 1)[0]
            key = (match.group(2).lstrip("/"), archetype)
            rows[key] = rows.get(key, 0) + int(match.group(1))
    return rows


def _last_metrics(stdout: str) -> dict[str, float]:
    """The last `[aligning] residual 0.04 px, board ...` line as {name: value}."""
    lines = [line for line in stdout.splitlines() if line.startswith("[aligning] residual")]
    assert lines, stdout
    return {name: float(value) for name, value in re.findall(r"(\w+) (-?[\d.]+)", lines[-1])}


def _record_alignment(sim_rig: SimRig, rrd: Path, seconds: float = 3.5):
    """Record ``seconds`` of ``rig preview --align`` (long enough for a loaded host to
    measure every metric at least once); its stdout, images and scalars."""
    result = sim_rig.rig("preview", "--save", str(rrd), "--duration", str(seconds), "--align")
    assert result.returncode == 0, result.stderr
    summary = re.search(r"preview: (\d+) images, (\d+) scalars", result.stdout)
    assert summary, result.stdout
    return result.stdout, int(summary.group(1)), int(summary.group(2))


@pytest.mark.sim_rig(*STILL_WITH_BOARD)
def test_headless_alignment_recording_has_every_view_and_metric(
    sim_rig: SimRig, tmp_path: Path
) -> None:
    stdout, images, scalars = _record_alignment(sim_rig, tmp_path / "align.rrd")
    # during a session, without --align: the session's pairs, nothing armed by preview
    session = subprocess.Popen(
        [*RIG, "session", "start", "--socket", str(sim_rig.socket_path),
         "--scene", "preview", "--duration", "2.5", "--wait"],
        env=rig_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    during = sim_rig.rig("preview", "--save", str(tmp_path / "session.rrd"), "--duration", "2")
    session_out, session_err = session.communicate(timeout=30)
    assert session.returncode == 0, session_err
    assert "session: " in session_out
    assert during.returncode == 0, during.stderr

    rows = _rows_per_entity(tmp_path / "align.rrd")
    image_rows = {path: rows.get((path, "EncodedImage"), 0) for path in paths.IMAGE_ENTITIES}
    assert sum(image_rows.values()) == images
    pairs = image_rows[paths.RS_IMAGE]
    # Up to 5 pairs/s for 3.5 s, less the arming; fewer on a loaded machine (a CI run here
    # previewed 4): no throughput threshold, enough pairs to see every view of each.
    assert pairs >= 2
    assert set(image_rows.values()) == {pairs}  # every view of every previewed pair
    assert rows[(paths.DISPLACEMENT_PER_ROW, "BarChart")] == pairs
    for path in (paths.RS_HISTOGRAM, paths.GS_HISTOGRAM):  # each camera's exposure
        assert rows[(path, "BarChart")] == pairs, path
    for path in paths.EXPOSURE_SCALARS:
        assert rows[(path, "Scalars")] == pairs, path
    for path in paths.IMU_SCALARS:  # the simulated board's IMU, with the health samples
        assert rows[(path, "Scalars")] >= 2, path
    assert rows[(paths.RS_ANCHOR_ROW, "LineStrips2D")] == pairs
    for path in (*paths.PAIR_SCALARS, *paths.BOARD_SCALARS):
        assert rows[(path, "Scalars")] == pairs, path
    for path in paths.STATUS_SCALARS:
        assert rows[(path, "Scalars")] >= 2, path  # sampled every 0.5 s (fewer when busy)
    assert sum(n for (_, kind), n in rows.items() if kind == "Scalars") == scalars

    # aligned rig held still: the views agree to a fraction of a pixel (one pair's marker
    # corners scatter by 0.17-0.30 px here; the misaligned rigs below give 2-4 px)
    metrics = _last_metrics(stdout)
    assert metrics["residual"] < 0.3 and metrics["board"] < 0.5 and metrics["parallax"] < 0.5
    assert metrics["anchor"] == pytest.approx(149.5, abs=0.5)
    # measured frame rates: the simulated rig's 30 fps at most (fewer on a loaded machine:
    # no timing threshold here, the machines are shared)
    assert 0 < metrics["rs"] <= 33 and 0 < metrics["gs"] <= 33

    session_rows = _rows_per_entity(tmp_path / "session.rrd")
    assert session_rows[(paths.RS_IMAGE, "EncodedImage")] >= 1
    sessions = [d for d in sim_rig.data_root.iterdir() if d.is_dir()]
    assert len(sessions) == 1  # aligning records nothing


@pytest.mark.sim_rig(*STILL_WITH_BOARD, "sim.gs.beam_splitter.baseline_m=[0.02,0,0]")
def test_alignment_metrics_respond_to_a_baseline(sim_rig: SimRig, tmp_path: Path) -> None:
    """A 2 cm baseline between the optical centres: parallax between board and wall."""
    stdout, _, _ = _record_alignment(sim_rig, tmp_path / "baseline.rrd")
    metrics = _last_metrics(stdout)
    assert metrics["parallax"] > 2.0
    assert metrics["board"] > 4.0 and metrics["residual"] > 1.0


@pytest.mark.sim_rig(
    *STILL_WITH_BOARD, "sim.gs.beam_splitter.rotation_deg=[0.3,-0.4,1.5]", calibration_overrides=()
)
def test_alignment_metrics_respond_to_a_rotation_since_calibration(
    sim_rig: SimRig, tmp_path: Path
) -> None:
    """The GS rolled by 0.9 degrees after calibration (of the nominal rig): hardly any parallax."""
    stdout, _, _ = _record_alignment(sim_rig, tmp_path / "rotation.rrd")
    metrics = _last_metrics(stdout)
    assert metrics["residual"] > 1.0 and metrics["board"] > 0.8
    assert metrics["parallax"] < 0.6


def test_an_idle_preview_and_status_say_why_there_is_nothing(sim_rig: SimRig, tmp_path) -> None:
    """No session and no --align: no images, and the idle GS is named as not triggered."""
    result = sim_rig.rig("preview", "--save", str(tmp_path / "idle.rrd"), "--duration", "1")
    assert result.returncode == 0, result.stderr
    assert "preview: 0 images" in result.stdout
    assert "they come from a recording session's pairs, or with --align" in result.stdout
    status = sim_rig.rig("status")
    gs_line = next(line for line in status.stdout.splitlines() if line.startswith("gs camera"))
    assert "0.0 fps (not triggered: no run" in gs_line
    rs_line = next(line for line in status.stdout.splitlines() if line.startswith("rs camera"))
    assert "not triggered" not in rs_line  # the RS train runs between sessions
