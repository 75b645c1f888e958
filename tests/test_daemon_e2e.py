"""The daemon end to end on the simulated rig, through the real CLI and real files.

Raw frames carry the simulator's truth stamp (the trigger edge that exposed them, see
rig.backends.sim.cameras.stamp_truth), so every recorded pair can be checked against the trigger
it claims, and its anchor row against the one the true physics gives.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from calibration.model import CameraIntrinsics
from calibration.registration import RsLensRows, centred_square_crop
from rig.backends.sim.cameras import read_truth_stamp
from tests.support import REPO, rig_daemon, run_rig, session_dir_of

STAMPS = ["sim.rs.stamp_truth=true", "sim.gs.stamp_truth=true", "capture.raw=true"]


def _pairs(session_dir: str) -> list[dict]:
    result = run_rig("session", "pairs", session_dir, "--json")
    assert result.returncode == 0, result.stderr
    return [json.loads(line) for line in result.stdout.splitlines()]


def _truth(*overrides: str) -> dict:
    sets = [item for o in overrides for item in ("--set", o)]
    result = run_rig("sim", "truth", "--config", str(REPO / "configs/sim.toml"), *sets, "--json")
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def _true_output_row(truth: dict, record: dict) -> float:
    """The output row whose RS mid-exposure equals the GS mid-exposure, from the truth."""
    rs, gs = truth["rs"], truth["gs"]
    m_gs = record["gs_trigger_time_us"] + gs["trigger_latency_us"] + record["gs_exposure_us"] / 2
    m_rs0 = record["rs_trigger_time_us"] + rs["trigger_latency_us"] + record["rs_exposure_us"] / 2
    k = (m_gs - m_rs0) / rs["line_time_us"]  # sensor row (top-down readout: raw image row)
    intr = CameraIntrinsics(
        **{
            key: rs["intrinsics"][key]
            for key in ("width_px", "height_px", "fx_px", "fy_px", "cx_px", "cy_px")
        },
        dist=tuple(rs["intrinsics"]["dist"]),
    )
    undistorted = RsLensRows(intr).to_undistorted_row(k)
    crop = centred_square_crop(intr.width_px, intr.height_px, record["height"])
    return float(crop.rs_to_output(np.array([[intr.cx_px, undistorted]]))[0, 1])


def _check_against_stamps(session_dir: Path, records: list[dict]) -> None:
    """Every pair's raw frames were exposed by exactly the triggers its record names."""
    for record in records:
        rs = oiio.ImageBuf(str(session_dir / record["raw_rs_path"])).get_pixels(oiio.UINT8)
        gs = oiio.ImageBuf(str(session_dir / record["raw_gs_path"])).get_pixels(oiio.UINT8)
        rs_time, rs_frame, _ = read_truth_stamp(rs)
        gs_time, gs_frame, gs_slot = read_truth_stamp(gs[..., 0])
        assert rs_time == pytest.approx(record["rs_trigger_time_us"], abs=1e-3), record
        assert gs_time == pytest.approx(record["gs_trigger_time_us"], abs=1e-3), record
        assert gs_frame == rs_frame and gs_slot == record["anchor_slot"], record


def _events(session_dir: Path) -> list[dict]:
    import sqlite3

    with sqlite3.connect(f"file:{session_dir / 'manifest.sqlite'}?mode=ro", uri=True) as db:
        rows = db.execute("SELECT kind, detail_json FROM events ORDER BY rowid").fetchall()
    return [{"kind": kind, **json.loads(detail)} for kind, detail in rows]


def test_session_records_pairs_that_match_the_truth(tmp_path) -> None:
    with rig_daemon(tmp_path, *STAMPS) as (socket, _, _):
        status = json.loads(run_rig("status", "--socket", str(socket), "--json").stdout)
        assert status["backend"] == "sim" and status["session"] is None
        result = run_rig(
            "session",
            "start",
            "--scene",
            "kitchen",
            "--tag",
            "motion=handheld",
            "--anchors",
            "0,0.25,0.5",
            "--pairs",
            "45",
            "--wait",
            "--socket",
            str(socket),
            timeout=120,
        )
    assert result.returncode == 0, result.stdout + result.stderr
    session_dir = session_dir_of(result)
    records = _pairs(str(session_dir))
    assert len(records) >= 45
    assert {r["anchor_fraction"] for r in records} == {0.0, 0.25, 0.5}
    truth = _truth(*STAMPS)
    for record in records:
        assert abs(record["anchor_row_output"] - _true_output_row(truth, record)) < 0.5
        expected_row = record["anchor_fraction"] * (record["height"] - 1)
        assert abs(record["anchor_row_output"] - expected_row) < 0.1  # commanded = achieved
    _check_against_stamps(session_dir, records)
    verify = run_rig("session", "verify", str(session_dir))
    assert verify.returncode == 0, verify.stdout
    session = json.loads((session_dir / "session.json").read_text())
    assert session["tags"] == {"motion": "handheld"} and session["stop"]["ended_normally"]


def test_faults_leave_every_trigger_accounted_for(tmp_path) -> None:
    faults = [
        *STAMPS,
        "sim.mcu.corrupt_rate=0.01",
        "sim.mcu.drop_rate=0.002",
        "sim.mcu.reset_after_s=4.0",
        "sim.rs.faults.drop_rate=0.05",
        "sim.gs.faults.drop_rate=0.1",
        "sim.gs.faults.seed=4",
    ]
    with rig_daemon(tmp_path, *faults) as (socket, _, _):
        result = run_rig(
            "session",
            "start",
            "--scene",
            "faults",
            "--duration",
            "6",
            "--wait",
            "--socket",
            str(socket),
            timeout=120,
        )
    assert result.returncode == 0, result.stdout + result.stderr
    session_dir = session_dir_of(result)
    records = _pairs(str(session_dir))
    events = _events(session_dir)
    kinds = [e["kind"] for e in events]
    assert "pause" in kinds and "resume" in kinds, kinds  # the MCU reset paused the session
    pause = next(e for e in events if e["kind"] == "pause")
    assert "mcu reset" in pause["reason"]
    segments = [e for e in events if e["kind"] == "segment_end"]
    assert len(segments) >= 2
    session = json.loads((session_dir / "session.json").read_text())
    drops = session["stop"]["drops_by_reason"]
    assert drops.get("no_gs_frame", 0) > 0 and drops.get("no_rs_frame", 0) > 0
    # Every slot of every RS trigger is exactly one pair or one drop.
    assert sum(s["slot_results"] for s in segments) == len(records) + sum(drops.values())
    _check_against_stamps(session_dir, records)
    assert run_rig("session", "verify", str(session_dir)).returncode == 0


def test_kill_9_mid_session_leaves_a_verifiable_session(tmp_path) -> None:
    rng = random.Random(7)
    for attempt in range(3):
        run_dir = tmp_path / f"run{attempt}"
        run_dir.mkdir()
        with rig_daemon(run_dir) as (socket, data_root, proc):
            started = run_rig(
                "session", "start", "--scene", "crash", "--duration", "60", "--socket", str(socket)
            )
            assert started.returncode == 0, started.stderr
            time.sleep(rng.uniform(0.5, 2.5))
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
        session_dir = session_dir_of(started)
        verify = run_rig("session", "verify", str(session_dir))
        assert verify.returncode == 0, verify.stdout
        assert "no stop record" in verify.stdout  # reported, but the pairs are intact
        listed = run_rig("session", "list", "--data-root", str(data_root))
        assert "crashed" in listed.stdout


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    return result.returncode == 0


def test_full_disk_stops_cleanly(tmp_path) -> None:
    small = tmp_path / "sessions"
    if os.geteuid() != 0 or not _mount_tmpfs(small, "3M"):
        pytest.skip("needs root to mount a small tmpfs for a real ENOSPC")
    try:
        with rig_daemon(tmp_path) as (socket, _, _):
            result = run_rig(
                "session",
                "start",
                "--scene",
                "full",
                "--pairs",
                "100000",
                "--wait",
                "--socket",
                str(socket),
                timeout=120,
            )
            status = json.loads(run_rig("status", "--socket", str(socket), "--json").stdout)
        assert result.returncode == 1, result.stdout + result.stderr
        assert "disk full" in result.stdout
        assert status["session"] is None  # the daemon is idle again, not wedged
        session_dir = session_dir_of(result)
        records = _pairs(str(session_dir))
        assert len(records) > 3
        assert run_rig("session", "verify", str(session_dir)).returncode == 0
    finally:
        subprocess.run(["umount", "-l", str(small)], capture_output=True)


def test_bad_requests_are_refused_and_change_nothing(tmp_path) -> None:
    with rig_daemon(tmp_path) as (socket, data_root, _):
        bad_name = run_rig(
            "session", "start", "--scene", "../etc", "--pairs", "5", "--socket", str(socket)
        )
        assert bad_name.returncode != 0 and "bad scene name '../etc'" in bad_name.stderr
        infeasible = run_rig(
            "session",
            "start",
            "--scene",
            "x",
            "--pairs",
            "5",
            "--anchors",
            "0,0.1",
            "--mode",
            "per_frame",
            "--socket",
            str(socket),
        )
        assert infeasible.returncode != 0 and "GS" in infeasible.stderr
        out_of_range = run_rig(
            "session",
            "start",
            "--scene",
            "x",
            "--pairs",
            "5",
            "--anchors",
            "1.5",
            "--socket",
            str(socket),
        )
        assert out_of_range.returncode != 0 and "1.5" in out_of_range.stderr
        assert not data_root.exists() or not any(data_root.iterdir())
        first = run_rig(
            "session", "start", "--scene", "one", "--duration", "30", "--socket", str(socket)
        )
        assert first.returncode == 0
        second = run_rig(
            "session", "start", "--scene", "two", "--pairs", "5", "--socket", str(socket)
        )
        assert second.returncode != 0 and "is recording; stop it first" in second.stderr
        stopped = run_rig("session", "stop", "--socket", str(socket))
        assert stopped.returncode == 0


def test_daemon_refuses_a_calibration_for_other_cameras(tmp_path) -> None:
    calibration = tmp_path / "other.json"
    made = run_rig(
        "sim",
        "calibration",
        "--set",
        "sim.rs.intrinsics.width_px=1280",
        "--set",
        "sim.rs.intrinsics.height_px=720",
        "--out",
        str(calibration),
    )
    assert made.returncode == 0, made.stderr
    result = run_rig(
        "daemon",
        "--config",
        str(REPO / "configs/sim.toml"),
        "--set",
        f'rig.calibration="{calibration}"',
        "--socket",
        str(tmp_path / "s.sock"),
        timeout=60,
    )
    assert result.returncode != 0
    assert "is for a 1280x720 RS image" in result.stderr and "640x400" in result.stderr


def test_clients_without_a_daemon_say_how_to_start_one(tmp_path) -> None:
    result = run_rig("status", "--socket", str(tmp_path / "none.sock"))
    assert result.returncode != 0 and "start one with `rig daemon --config FILE`" in result.stderr


def test_camera_disconnect_pauses_and_resumes(tmp_path) -> None:
    lost = ["sim.gs.faults.disconnect_after_frames=40", "sim.gs.faults.reconnect_after_s=1.0"]
    with rig_daemon(tmp_path, *lost) as (socket, _, _):
        result = run_rig(
            "session",
            "start",
            "--scene",
            "unplug",
            "--duration",
            "5",
            "--wait",
            "--socket",
            str(socket),
            timeout=120,
        )
    assert result.returncode == 0, result.stdout + result.stderr
    session_dir = session_dir_of(result)
    events = _events(session_dir)
    kinds = [e["kind"] for e in events]
    assert kinds.index("pause") < kinds.index("resume"), kinds
    pause = next(e for e in events if e["kind"] == "pause")
    assert "gs camera lost" in pause["reason"]
    records = _pairs(str(session_dir))
    resumed_at = [e for e in events if e["kind"] == "schedule_started"][1]
    assert len(records) > 40 and resumed_at  # pairs on both sides of the outage
    segments = [e for e in events if e["kind"] == "segment_end"]
    session = json.loads((session_dir / "session.json").read_text())
    drops = sum(session["stop"]["drops_by_reason"].values())
    assert sum(s["slot_results"] for s in segments) == len(records) + drops


def test_camera_that_never_comes_back_ends_the_session(tmp_path) -> None:
    lost = ["sim.rs.faults.disconnect_after_frames=20", "capture.device_timeout_s=1.5"]
    with rig_daemon(tmp_path, *lost) as (socket, _, _):
        result = run_rig(
            "session",
            "start",
            "--scene",
            "gone",
            "--duration",
            "30",
            "--wait",
            "--socket",
            str(socket),
            timeout=120,
        )
    assert result.returncode == 1, result.stdout + result.stderr
    assert "device lost: rs camera lost" in result.stdout
    session_dir = session_dir_of(result)
    assert len(_pairs(str(session_dir))) > 5
    assert run_rig("session", "verify", str(session_dir)).returncode == 0


def test_real_rig_config_without_hardware_fails_clearly(tmp_path) -> None:
    calibration = tmp_path / "oak.json"
    made = run_rig(
        "sim",
        "calibration",
        "--set",
        "sim.rs.intrinsics.width_px=1920",
        "--set",
        "sim.rs.intrinsics.height_px=1080",
        "--out",
        str(calibration),
    )
    assert made.returncode == 0, made.stderr
    result = run_rig(
        "daemon",
        "--config",
        str(REPO / "configs/oak.toml"),
        "--set",
        f'rig.calibration="{calibration}"',
        "--set",
        f'rig.data_root="{tmp_path / "data"}"',
        "--socket",
        str(tmp_path / "s.sock"),
        timeout=60,
    )
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert "could not start" in result.stderr and "OAK" in result.stderr
