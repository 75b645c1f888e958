"""`rig export`: a session the daemon recorded, exported to the training layouts.

The fastec and bsrsc exports are read back with torch-free copies of the path logic of
the public loaders (``dataset_fastec_rs.py``, ``dataset_bs_rsc.py`` of the DeepUnrollNet
family): which folder is a sequence, which frames make a sample, and that every image
reads as three channels.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import sqlite3
from pathlib import Path

import cv2
import pytest

from capture_sessions.store import open_session
from rig.testing.cli import run_rig
from rig.testing.sim_rig import start_sim_rig

SEQ_LEN = 2  # the loaders' default: consecutive RS frames per sample


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One recorded session (anchors 0, 0.25, 0.5) with its QA run."""
    tmp_path = tmp_path_factory.mktemp("export")
    with start_sim_rig(tmp_path) as rig:
        return rig.record(
            "--scene", "export-demo", "--anchors", "0,0.25,0.5", "--pairs", "12", timeout=300
        )  # fmt: skip


def _snapshot(session_dir: Path) -> dict[str, str]:
    """sha256 of every pair file and session.json, and the manifest's recorded tables."""
    out = {
        str(p.relative_to(session_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(session_dir.rglob("*"))
        if p.is_file() and not p.name.startswith("manifest.sqlite")
    }
    db = sqlite3.connect(f"{(session_dir / 'manifest.sqlite').as_uri()}?mode=ro", uri=True)
    for table in ("pairs", "drops", "events"):
        out[table] = hashlib.sha256(
            repr(db.execute(f"SELECT * FROM {table}").fetchall()).encode()
        ).hexdigest()
    db.close()
    return out


def _export(session_dir: Path, out: Path, *args: str):
    return run_rig("export", str(session_dir), "--out", str(out), *args, timeout=120)


def fastec_samples(root_dir: Path, load_middle_gs: bool) -> list[tuple[list[str], list[str]]]:
    """Torch-free copy of Dataset_fastec_rs's path logic: (RS paths, GS paths) per sample."""
    samples = []
    for seq_path, _, fnames in sorted(os.walk(root_dir)):
        for fname in fnames:
            if fname != "meta.log":
                continue
            for i in range(34):
                if not os.path.exists(os.path.join(seq_path, str(i).zfill(3) + "_rolling.png")):
                    continue
                kind = "_global_middle.png" if load_middle_gs else "_global_first.png"
                rs = [
                    os.path.join(seq_path, str(i + j).zfill(3) + "_rolling.png")
                    for j in range(SEQ_LEN)
                ]
                gs = [os.path.join(seq_path, str(i + j).zfill(3) + kind) for j in range(SEQ_LEN)]
                if not os.path.exists(rs[-1]):
                    break
                samples.append((rs, gs))
    return samples


def bsrsc_samples(root_dir: Path) -> list[tuple[list[str], list[str]]]:
    """Torch-free copy of Dataset_bs_rsc's path logic: (RS paths, GS paths) per sample."""
    samples = []
    for seq_path, _, fnames in sorted(os.walk(root_dir)):
        for fname in fnames:
            if fname != "00000.png":
                continue
            base = seq_path.replace("/RS", "/")
            for i in range(50 - SEQ_LEN + 1):
                if not os.path.exists(os.path.join(base, "RS/" + str(i).zfill(5) + ".png")):
                    continue
                rs = [
                    os.path.join(base, "RS/" + str(i + j).zfill(5) + ".png") for j in range(SEQ_LEN)
                ]
                gs = [
                    os.path.join(base, "GS/" + str(i + j).zfill(5) + ".png") for j in range(SEQ_LEN)
                ]
                if not os.path.exists(rs[-1]):
                    break
                samples.append((rs, gs))
    return samples


def _assert_three_channel(paths: list[str], shape: tuple[int, int]) -> None:
    for path in paths:
        image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        assert image is not None, path
        assert image.shape == (*shape, 3), path


def _index(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "index.jsonl").read_text().splitlines()]


def _manifest_checks(out: Path) -> dict:
    manifest = json.loads((out / "export-manifest.json").read_text())
    for name, entry in manifest["files"].items():
        data = (out / name).read_bytes()
        assert len(data) == entry["bytes"] and hashlib.sha256(data).hexdigest() == entry["sha256"]
    return manifest


def test_export_fastec_reads_back_with_the_loader_logic(session_dir: Path, tmp_path: Path) -> None:
    before = _snapshot(session_dir)
    out = tmp_path / "fastec"
    result = _export(session_dir, out, "--layout", "fastec", "--by", "session")
    assert result.returncode == 0, result.stderr
    assert "replicated to three channels" not in result.stderr  # the simulated GS is colour
    record = next(open_session(session_dir).pairs())
    assert cv2.imread(str(session_dir / record["gs_path"]), -1).shape[2:] == (3,)
    rows = _index(out)
    assert {r["anchor_fraction"] for r in rows} == {0.0, 0.5}
    assert not any(r["gs_mono_replicated"] or r["rs_mono_replicated"] for r in rows)
    shape = (rows[0]["height"], rows[0]["width"])
    for fraction, middle in ((0.0, False), (0.5, True)):
        split = rows[0]["split"]
        samples = fastec_samples(out / f"anchor_{fraction:.2f}" / split, load_middle_gs=middle)
        sequences = {r["sequence"] for r in rows if r["anchor_fraction"] == fraction}
        frames = sum(1 for r in rows if r["anchor_fraction"] == fraction)
        assert len(samples) == frames - len(sequences) > 0  # every consecutive pair of frames
        for rs, gs in samples:
            _assert_three_channel(rs + gs, shape)
        # the other GS name is absent: a loader set to it finds no frames it could read
        other = fastec_samples(out / f"anchor_{fraction:.2f}" / split, load_middle_gs=not middle)
        assert not any(os.path.exists(p) for _, gs in other for p in gs)
    manifest = _manifest_checks(out)
    assert manifest["pairs"] == len(rows) and manifest["layout"] == "fastec"
    assert _snapshot(session_dir) == before  # the session is only read

    refused = _export(session_dir, out, "--layout", "fastec")
    assert refused.returncode == 1 and "--force" in refused.stderr
    replaced = _export(session_dir, out, "--layout", "fastec", "--by", "session", "--force")
    assert replaced.returncode == 0, replaced.stderr
    assert _index(out) == rows  # deterministic


def test_export_says_when_a_sessions_gs_is_mono(tmp_path: Path) -> None:
    """The OV9282-like mono GS: replicated to three channels, with a warning and a flag."""
    with start_sim_rig(tmp_path, "sim.gs.colour=false", "sim.gs.sensor_name=SIM-OV9282") as rig:
        session = rig.record("--scene", "mono-gs", "--anchors", "0", "--pairs", "3", timeout=300)
    gs = cv2.imread(str(session / next(open_session(session).pairs())["gs_path"]), -1)
    assert gs.ndim == 2  # recorded mono
    out = tmp_path / "fastec"
    result = _export(session, out, "--layout", "fastec", "--by", "session")
    assert result.returncode == 0, result.stderr
    warnings = [line for line in result.stderr.splitlines() if "replicated" in line]
    assert len(warnings) == 1 and "GS images are mono" in warnings[0], result.stderr
    rows = _index(out)
    assert rows and all(r["gs_mono_replicated"] and not r["rs_mono_replicated"] for r in rows)
    for row in rows:
        _assert_three_channel([str(out / row["export_gs_path"])], (row["height"], row["width"]))


def test_export_bsrsc_reads_back_with_the_loader_logic(session_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "bsrsc"
    result = _export(session_dir, out, "--layout", "bsrsc", "--anchors", "0.25")
    assert result.returncode == 0, result.stderr
    rows = _index(out)
    assert rows and {r["anchor_fraction"] for r in rows} == {0.25}
    samples = bsrsc_samples(out)
    assert len(samples) == len(rows) - len({r["sequence"] for r in rows}) > 0
    for rs, gs in samples:
        _assert_three_channel(rs + gs, (rows[0]["height"], rows[0]["width"]))
    _manifest_checks(out)


def test_export_index_has_records_gamma_and_qa(session_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "index"
    needs_qa = _export(session_dir, out, "--layout", "index", "--require-qa")
    assert needs_qa.returncode == 1 and "rig qa session" in needs_qa.stderr
    qa = run_rig("qa", "session", str(session_dir), "--workers", "2", timeout=300)
    assert qa.returncode in (0, 1), qa.stderr
    result = _export(session_dir, out, "--layout", "index", "--require-qa", "--split", "50/25/25")
    assert result.returncode == 0, result.stderr
    rows = _index(out)
    pairs = json.loads(
        "["
        + ",".join(run_rig("session", "pairs", str(session_dir), "--json").stdout.splitlines())
        + "]"
    )
    flagged = {r["pair_index"] for r in rows}
    assert flagged <= {p["pair_index"] for p in pairs} and rows
    record = pairs[rows[0]["pair_index"]]
    assert {k: rows[0][k] for k in record} == record  # every field of the pair record
    session = json.loads((session_dir / "session.json").read_text())
    timing = session["calibration"]["timing"]
    gamma = (
        record["line_time_us"] * timing["rows_read_out"] * session["plan"]["timing"]["fps"] / 1e6
    )
    assert rows[0]["readout_ratio_gamma"] == pytest.approx(gamma)
    assert 0 < gamma < 1
    assert "qa_anchor_confidence" in rows[0] and isinstance(rows[0]["qa_flags"], list)
    assert not any(set(r["qa_flags"]) & {"anchor_mismatch", "textureless"} for r in rows)
    with (out / "index.csv").open() as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(rows) and float(table[0]["readout_ratio_gamma"]) == pytest.approx(
        gamma
    )
    assert not any(out.rglob("*.png"))  # the index layout copies no images


def test_export_progress_follows_every_pair_at_the_exported_anchors(
    session_dir: Path, tmp_path: Path
) -> None:
    from capture_sessions.export.layouts import export_sessions

    calls: list[tuple[int, int]] = []
    report = export_sessions(
        [session_dir], "index", tmp_path / "out", anchors=(0.0, 0.5),
        progress=lambda done, total: calls.append((done, total)),
    )  # fmt: skip
    at_anchors = [
        p for p in open_session(session_dir).pairs() if p["anchor_fraction"] in (0.0, 0.5)
    ]
    assert calls[0] == (0, len(at_anchors)) and calls[-1] == (len(at_anchors),) * 2
    assert [done for done, _ in calls] == list(range(len(at_anchors) + 1))
    assert report.pairs == len(at_anchors) - len(report.skipped)


def check_anchor_rates(session_dir: Path, rows: list[dict]) -> None:
    """Each index row's angular velocity at its anchor time against the simulator's truth
    of the session's trajectory (MCU times: the truth's clock restarts with the MCU's)."""
    import numpy as np

    from rig.backends.sim.imu import imu_truth
    from rig.backends.sim.rig import SimRigConfig
    from rig.backends.sim.trajectory import trajectory_from_config

    session = json.loads((session_dir / "session.json").read_text())
    sim = SimRigConfig.from_dict(session["rig_config"]["sim"])
    trajectory = trajectory_from_config(sim.trajectory)
    timing = session["calibration"]["timing"]
    anchor_us = np.array(
        [r["gs_trigger_time_us"] + timing["gs_latency_us"] + r["gs_exposure_us"] / 2 for r in rows]
    )
    truth, _ = imu_truth(trajectory, anchor_us, sim.imu)
    measured = np.array([r["imu_gyro_anchor_rad_s"] for r in rows])
    assert np.abs(truth).max() > 0.3  # hand-held: the rig turns
    # bias 2 mrad/s, white noise 5 mrad/s per sample (4 sigmas: 0.02), scale-factor and
    # misalignment errors of a few 1e-3 of the rate itself
    bound = 0.025 + 0.01 * np.abs(truth).max(axis=1, keepdims=True)
    assert np.all(np.abs(measured - truth) < bound), np.abs(measured - truth).max()


def test_export_carries_the_imu_per_pair_and_per_sequence(
    session_dir: Path, tmp_path: Path
) -> None:
    """The angular velocity at each pair's anchor time, as the index gives it, against the
    simulator's truth of the session's trajectory; a EuRoC imu0/data.csv per sequence."""
    import numpy as np

    out = tmp_path / "imu"
    result = _export(session_dir, out, "--layout", "bsrsc", "--anchors", "0.5")
    assert result.returncode == 0, result.stderr
    rows = _index(out)
    covered = [r for r in rows if "imu_gyro_anchor_rad_s" in r]
    assert len(covered) >= 0.9 * len(rows) > 0
    check_anchor_rates(session_dir, covered)
    assert all(0 < r["imu_time_uncertainty_us"] < 50 for r in covered)
    for sequence in {r["sequence"] for r in rows}:
        (folder,) = {
            Path(r["export_rs_path"]).parent.parent for r in rows if r["sequence"] == sequence
        }
        data = out / folder / "imu0" / "data.csv"
        header = data.read_text().splitlines()[0]
        assert header.startswith("#timestamp [ns],w_RS_S_x [rad s^-1]")
        table = np.loadtxt(data, delimiter=",", skiprows=1)
        assert table.shape[1] == 7 and np.all(np.diff(table[:, 0]) > 0)
        accel = np.linalg.norm(table[:, 4:], axis=1)
        assert 7.0 < np.median(accel) < 12.0  # gravity, plus the hand's acceleration
        assert "rate_hz: 400" in (out / folder / "imu0" / "sensor.yaml").read_text()
