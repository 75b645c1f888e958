"""`rig qa`: the anchor row from the pixels, and session QA on a session the daemon recorded.

The public RS/GS pairs with known anchors (Fastec-RS, Carla-RS samples) live outside the
repository; the tests that use them skip when the folder is absent (``RIG_RS_GS_PAIRS``
overrides where it is looked for).
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from capture_sessions.qa.accuracy import compared, pair_error, within
from capture_sessions.qa.anchor import estimate_anchor
from capture_sessions.qa.results import read_qa
from capture_sessions.qa.session import MIN_CONFIDENCE, measure_pair
from capture_sessions.qa.synthetic_pairs import large_motion_specs, synthesise
from capture_sessions.store import open_session, verify
from rig.cli import main
from rig.testing.cli import rig_env, run_rig

PUBLIC_PAIRS = Path(os.environ["RIG_RS_GS_PAIRS"]) if "RIG_RS_GS_PAIRS" in os.environ else None
TOLERANCE = 0.03  # of the height


def _texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """Band-limited noise with strong gradients everywhere (uint8)."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (height, width)).astype(np.float32), (0, 0), 2.0)
    return cv2.normalize(noise, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def _rs_of(gs: np.ndarray, anchor_row: float, px_per_row: tuple[float, float]) -> np.ndarray:
    """The RS view of ``gs`` under constant motion: row y sees ``gs`` at ``v * (y - k)``.

    The GS content at RS pixel (x, y) sits at (x, y) + v * (k - y) in GS, which is the
    displacement the estimator measures (zero at the anchor row ``k``).
    """
    ys, xs = np.indices(gs.shape[:2], dtype=np.float32)
    shift = (anchor_row - ys)[..., None] * np.asarray(px_per_row, np.float32)
    return cv2.remap(
        gs, xs + shift[..., 0], ys + shift[..., 1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
    )


def _qa_anchor(rs: Path, gs: Path) -> dict:
    result = CliRunner().invoke(main, ["qa", "anchor", str(rs), str(gs), "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.output)


@pytest.mark.parametrize(
    ("height", "width", "channels", "ext", "motion_share"),
    [
        (300, 300, 1, "png", 0.02),  # small motion: 6 px over the image
        (480, 640, 3, "png", 0.10),  # strong motion: a tenth of the width
        (1080, 1920, 4, "tif", 0.05),
    ],
)
def test_qa_anchor_finds_the_anchor_row_of_a_synthetic_pan(
    tmp_path: Path, height: int, width: int, channels: int, ext: str, motion_share: float
) -> None:
    gs = _texture(height, width, seed=height)
    if channels > 1:
        gs = np.dstack([gs] * channels)
    for anchor_row in (0.0, 0.3 * (height - 1), (height - 1) / 2, height - 1.0):
        px_per_row = (motion_share * width / height, 0.2 * motion_share * width / height)
        rs = _rs_of(gs, anchor_row, px_per_row)
        rs_path, gs_path = tmp_path / f"rs.{ext}", tmp_path / f"gs.{ext}"
        assert cv2.imwrite(str(rs_path), rs) and cv2.imwrite(str(gs_path), gs)
        out = _qa_anchor(rs_path, gs_path)
        assert out["anchor_row"] == pytest.approx(anchor_row, abs=TOLERANCE * height), out
        assert out["anchor_fraction"] == pytest.approx(out["anchor_row"] / (height - 1))
        assert out["confidence"] > 0.5 and "reason" not in out
        speed = np.hypot(*px_per_row)
        expected_motion = np.percentile(speed * np.abs(np.arange(height) - anchor_row), 95)
        assert out["motion_px"] == pytest.approx(expected_motion, rel=0.25)


def test_qa_anchor_gives_no_estimate_without_motion_or_texture(tmp_path: Path) -> None:
    still = tmp_path / "still.png"
    flat = tmp_path / "flat.png"
    cv2.imwrite(str(still), _texture(300, 300))
    cv2.imwrite(str(flat), np.full((300, 300), 128, np.uint8))
    assert _qa_anchor(still, still) == {
        "anchor_fraction": None,
        "anchor_row": None,
        "confidence": 0.0,
        "motion_px": pytest.approx(0.0, abs=0.5),
        "reason": "too little motion",
    }
    assert _qa_anchor(flat, flat)["reason"] == "too little texture"


def _public_pairs() -> list[tuple[str, Path, Path, float]]:
    """(name, rs, gs, true anchor row) for every public pair; ``_m`` is the middle scanline."""
    if PUBLIC_PAIRS is None or not PUBLIC_PAIRS.is_dir():
        pytest.skip(
            f"public RS/GS pairs not found ({PUBLIC_PAIRS or 'RIG_RS_GS_PAIRS is not set'}): "
            "set RIG_RS_GS_PAIRS to a folder of Fastec/Carla-style seq_* folders"
        )
    pairs = []
    for seq in sorted(PUBLIC_PAIRS.glob("*/seq_*")):
        height = cv2.imread(str(seq / "rs_1.png"), cv2.IMREAD_UNCHANGED).shape[0]
        pairs.append((f"{seq.parent.name}/{seq.name}_f", seq / "rs_1.png", seq / "gs_1_f.png", 0.0))
        middle = (height - 1) / 2
        pairs.append(
            (f"{seq.parent.name}/{seq.name}_m", seq / "rs_1.png", seq / "gs_1_m.png", middle)
        )
    return pairs


def test_qa_anchor_on_the_public_pairs_with_known_anchors() -> None:
    """At least 95 % of the real pairs within 3 % of the height of their anchor, and of the
    estimates the QA compares (not 97 %: of 30 pairs, Carla ``seq_00``'s middle GS sits
    16 rows below its nominal row by its own flow against the first-row GS)."""
    pairs = _public_pairs()
    misses, compared, compared_misses = [], 0, 0
    for name, rs, gs, true_row in pairs:
        out = _qa_anchor(rs, gs)
        height = cv2.imread(str(rs), cv2.IMREAD_UNCHANGED).shape[0]
        miss = out["anchor_row"] is None or abs(out["anchor_row"] - true_row) > TOLERANCE * height
        if miss:
            misses.append((name, out["anchor_row"], true_row, out["confidence"]))
        if out["anchor_row"] is not None and out["confidence"] >= MIN_CONFIDENCE:
            compared += 1
            compared_misses += miss
    assert len(pairs) >= 20
    assert 1 - len(misses) / len(pairs) >= 0.95, misses
    assert compared >= 0.6 * len(pairs)
    assert 1 - compared_misses / compared >= 0.95, misses


def test_anchor_on_the_large_motion_synthetic_set() -> None:
    """A third of the project's large-motion set (every kind, 1-60 px at 300 px width,
    anchors 0..1; all 120 pairs: benchmarks/bench_anchor_accuracy.py): at least 97 % within
    3 % of the height, and at least 97 % of the estimates the QA compares."""
    pairs = []
    for spec in large_motion_specs()[1::3]:
        pair = synthesise(spec)
        estimate = estimate_anchor(pair.rs, pair.gs)
        pairs.append(
            pair_error(
                estimate.anchor_row,
                pair.anchor_row,
                spec.height_px,
                spec.width_px,
                estimate.motion_px,
                estimate.confidence,
            )  # fmt: skip
        )
    misses = [(i, p) for i, p in enumerate(pairs) if not within(p)]
    assert len(pairs) == 40
    assert sum(map(within, pairs)) >= 0.97 * len(pairs), misses
    confident = compared(pairs)
    assert len(confident) >= 0.6 * len(pairs)  # most are confident enough to compare
    assert sum(map(within, confident)) >= 0.97 * len(confident), misses


def test_qa_anchor_on_simulated_renders_at_anchors_0_to_1(tmp_path: Path) -> None:
    rendered = run_rig(
        "sim", "render", "--out", str(tmp_path / "render"),
        "--anchors", "0,0.25,0.5,0.75,1", "--pairs", "10", timeout=120,
    )  # fmt: skip
    assert rendered.returncode == 0, rendered.stderr
    estimated = 0
    for line in (tmp_path / "render" / "pairs.jsonl").read_text().splitlines():
        record = json.loads(line)
        out = _qa_anchor(
            tmp_path / "render" / record["rs_path"], tmp_path / "render" / record["gs_path"]
        )
        if out["anchor_row"] is not None:
            estimated += 1
            assert (
                abs(out["anchor_row"] - record["anchor_row_output"]) < TOLERANCE * record["height"]
            )
    assert estimated >= 8


def test_pair_flags_for_exposure_and_blur() -> None:
    texture = np.dstack([_texture(300, 300)] * 3)
    assert measure_pair(texture, texture, 150.0)["flags"] == ["still"]
    saturated = np.where(texture > 100, 255, texture).astype(np.uint8)
    assert "saturated" in measure_pair(saturated, saturated, 150.0)["flags"]
    dark = (texture // 40).astype(np.uint8)
    assert "underexposed" in measure_pair(dark, dark, 150.0)["flags"]
    blurred = cv2.GaussianBlur(texture, (0, 0), 8.0)
    assert "blurred" in measure_pair(blurred, blurred, 150.0)["flags"]


def _pairs_table(session_dir: Path) -> list[tuple]:
    db = sqlite3.connect(f"{(session_dir / 'manifest.sqlite').as_uri()}?mode=ro", uri=True)
    try:
        return db.execute("SELECT * FROM pairs ORDER BY pair_index").fetchall()
    finally:
        db.close()


def _qa_table(session_dir: Path) -> list[tuple]:
    db = sqlite3.connect(f"{(session_dir / 'manifest.sqlite').as_uri()}?mode=ro", uri=True)
    try:
        return db.execute(
            "SELECT pair_index, qa_version, measured_utc, flags_json FROM qa"
        ).fetchall()
    finally:
        db.close()


def test_session_qa_on_a_recorded_session(tmp_path: Path, sim_rig) -> None:
    """Record a demo-like session with the daemon, QA it twice, then a tampered copy."""
    session_dir = sim_rig.record(
        "--scene", "qa-demo", "--anchors", "0,0.25,0.5", "--pairs", "6", timeout=300
    )  # fmt: skip
    records_before = list(open_session(session_dir).pairs())
    table_before = _pairs_table(session_dir)

    result = run_rig("qa", "session", str(session_dir), "--workers", "2", "--json", timeout=120)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    (summary,) = report["sessions"]
    n = len(records_before)
    assert summary["pairs"] == n == report["total"]["pairs"]
    assert summary["anchor_mismatches"] == 0
    assert summary["anchor_compared"] >= n // 2  # hand-held motion: most pairs show the anchor
    assert summary["anchor_error_rows_median"] < TOLERANCE * records_before[0]["height"]
    assert 0.0 <= summary["motion_share_2pct_mean"] <= 1.0
    first = _qa_table(session_dir)
    assert [row[0] for row in first] == [r["pair_index"] for r in records_before]
    assert {row[1] for row in first} == {summary["qa_version"]}

    again = run_rig("qa", str(session_dir), "--workers", "1", timeout=120)  # qa = qa session
    assert again.returncode == 0, again.stderr
    assert "mismatches 0" in again.stdout and "all sessions" in again.stdout
    assert len(_qa_table(session_dir)) == n  # replaced, not appended
    assert _pairs_table(session_dir) == table_before  # recorded records untouched
    assert list(open_session(session_dir).pairs()) == records_before
    assert verify(session_dir).ok

    tampered = tmp_path / "tampered" / session_dir.name
    shutil.copytree(session_dir, tampered)
    db = sqlite3.connect(tampered / "manifest.sqlite")
    db.execute("UPDATE pairs SET anchor_row_output = height - 1 - anchor_row_output")
    db.commit()
    db.close()
    flagged = run_rig("qa", "session", str(tampered), "--json", timeout=120)
    assert flagged.returncode == 1
    tampered_report = json.loads(flagged.stdout)
    total = tampered_report["total"]
    assert total["anchor_mismatches"] >= summary["anchor_compared"] // 2
    # the mismatched pairs by name: recorded (the tampered, mirrored row) against the pixels
    mismatched = [
        p for p in tampered_report["sessions"][0]["flagged"] if "anchor_mismatch" in p["flags"]
    ]
    assert len(mismatched) == total["anchor_mismatches"]
    height = records_before[0]["height"]
    by_index = {r["pair_index"]: r for r in records_before}
    for pair in mismatched:
        assert pair["anchor_row_recorded"] == pytest.approx(
            height - 1 - by_index[pair["pair_index"]]["anchor_row_output"], abs=1e-6
        )
    text = run_rig("qa", "session", str(tampered), timeout=120)
    first = mismatched[0]
    assert f"  pair {first['pair_index']}: anchor_mismatch; anchor row recorded" in text.stdout


def test_session_qa_on_a_local_dask_cluster(tmp_path: Path, recorded_session: Path) -> None:
    """--dask gives the pool's results, from worker processes of a real cluster."""
    distributed = pytest.importorskip("distributed")
    local = tmp_path / "local" / recorded_session.name
    clustered = tmp_path / "clustered" / recorded_session.name
    shutil.copytree(recorded_session, local)
    shutil.copytree(recorded_session, clustered)
    pooled = run_rig("qa", "session", str(local), "--workers", "1", "--json", timeout=120)
    assert pooled.returncode == 0, pooled.stderr
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        result = run_rig(
            "qa", "session", str(clustered), "--dask", cluster.scheduler_address, "--json",
            timeout=180,
        )  # fmt: skip
        with distributed.Client(cluster) as client:
            worker_pids = set(client.run(os.getpid).values())
    assert result.returncode == 0, result.stderr
    assert len(worker_pids) == 2 and os.getpid() not in worker_pids
    assert json.loads(result.stdout)["total"] == json.loads(pooled.stdout)["total"]

    # Row for row the same measurements (the QA time stamps aside).
    def measurements(session: Path) -> dict[int, dict]:
        rows = read_qa(session)
        return {i: {k: v for k, v in row.items() if k != "measured_utc"} for i, row in rows.items()}

    assert measurements(clustered) == measurements(local)
    assert len(measurements(local)) == len(list(open_session(local).pairs()))


def test_session_qa_refuses_an_unreachable_cluster_and_writes_nothing(
    tmp_path: Path, recorded_session: Path
) -> None:
    pytest.importorskip("distributed")
    session = tmp_path / recorded_session.name
    shutil.copytree(recorded_session, session)
    before = (session / "manifest.sqlite").read_bytes()
    result = run_rig(
        "qa", "session", str(session), "--dask", "tcp://127.0.0.1:9", "--json", timeout=120
    )
    assert result.returncode == 1
    assert "cannot reach the dask scheduler at tcp://127.0.0.1:9" in result.stderr
    assert (session / "manifest.sqlite").read_bytes() == before
    both = run_rig("qa", "session", str(session), "--dask", "tcp://x:1", "--workers", "2")
    assert both.returncode == 2 and "choose one" in both.stderr


FAULTS_PER_PAIR = """
import resource, sys
from capture_sessions import open_session
from capture_sessions.qa import session as qa
reader = open_session(sys.argv[1])
jobs = qa.session_jobs(reader, reader.pairs())
if sys.argv[2] == "prepared":
    qa._prepare_qa_process()
for job in jobs[:3]:  # warm up: imports, caches, the heap's first growth
    qa.measure_files(job)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(3):
    for job in jobs:
        qa.measure_files(job)
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / (3 * len(jobs)))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc settings")
def test_a_qa_process_reuses_freed_memory_instead_of_faulting_pages_in(
    recorded_session: Path,
) -> None:
    """Set up for QA, a process measures pairs in the memory earlier pairs freed: each
    fresh mapping would cost a page fault per 4 KiB (a fifth of a pair's time)."""

    def faults_per_pair(mode: str) -> float:
        result = subprocess.run(
            [sys.executable, "-c", FAULTS_PER_PAIR, str(recorded_session), mode],
            capture_output=True, text=True, timeout=120, env=rig_env(),
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
        return float(result.stdout)

    prepared, default = faults_per_pair("prepared"), faults_per_pair("default")
    assert prepared < 50, prepared
    assert default > 5 * prepared, (default, prepared)  # the default does fault: a real check
