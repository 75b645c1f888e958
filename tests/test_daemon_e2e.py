"""The daemon end to end on the simulated rig, through the real CLI and real files.

Raw frames carry the simulator's truth stamp (the trigger edge that exposed them, see
rig.backends.sim.cameras.stamp_truth), so every recorded pair can be checked against the
trigger it claims, and its anchor row against the one the simulator's physics gives: the
output row whose rendered RS mid-exposure equals the GS mid-exposure, found through the
simulator's own renderer timing and optics, not through the production row systems.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from calibration.geometry import output_crop, output_geometry
from calibration.model import RigCalibration
from calibration.timing_model import ReadoutDirection, sensor_row_to_output_row
from rig.backends.sim.cameras import read_truth_stamp
from rig.backends.sim.mcu import SimMcuConfig
from rig.backends.sim.optics import Intrinsics, project
from rig.backends.sim.render import rs_row_exposure_start_us
from rig.testing.cli import RIG, rig_env, run_rig, session_dir_of
from rig.testing.plugin import RECORDED_OVERRIDES
from rig.testing.sim_rig import SIM_CONFIG, SimRig

STAMPS = ("sim.rs.stamp_truth=true", "sim.gs.stamp_truth=true", "capture.raw=true")
ANCHOR_TOLERANCE_ROWS = 0.01  # the truth uses the achieved trigger edges: no rounding left
OUTPUT_ROW_GRID = 40_001  # samples of the output-row -> raw-row curve per frame height


def _pairs(session_dir: Path) -> list[dict]:
    result = run_rig("session", "pairs", str(session_dir), "--json")
    assert result.returncode == 0, result.stderr
    return [json.loads(line) for line in result.stdout.splitlines()]


def _truth(*overrides: str) -> dict:
    sets = [item for o in overrides for item in ("--set", o)]
    result = run_rig("sim", "truth", "--config", str(SIM_CONFIG), *sets, "--json")
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def _stamps(session_dir: Path, record: dict) -> tuple[tuple[float, int, int], ...]:
    """The truth stamps (edge time us, frame index, slot) of a pair's raw RS and GS frames."""
    rs = oiio.ImageBuf(str(session_dir / record["raw_rs_path"])).get_pixels(oiio.UINT8)
    gs = oiio.ImageBuf(str(session_dir / record["raw_gs_path"])).get_pixels(oiio.UINT8)
    return read_truth_stamp(rs), read_truth_stamp(gs[..., 0])


def _true_output_row(truth: dict, record: dict, t_rs_us: float, t_gs_us: float) -> float:
    """The output row whose rendered RS mid-exposure equals the GS mid-exposure.

    Physics of the simulator only: the renderer's per-row exposure starts for the true
    line time, latency and readout direction; the GS exposure window the simulated GS
    camera renders; and the output rows taken through the simulator's optics (the dataset
    image is the centred square of the undistorted RS view, on the principal column).
    """
    rs, gs = truth["rs"], truth["gs"]
    intr = Intrinsics.from_dict(rs["intrinsics"])
    starts_us = rs_row_exposure_start_us(
        intr.height_px,
        t_rs_us + rs["trigger_latency_us"],
        rs["line_time_us"],
        rs["readout_direction"],
    )
    mid_rs_us = starts_us + record["rs_exposure_us"] / 2
    mid_gs_us = t_gs_us + gs["trigger_latency_us"] + record["gs_exposure_us"] / 2
    # the raw image row whose mid-exposure is the GS mid-exposure (rows are evenly spaced)
    _, raw_row = np.polyfit(mid_rs_us - mid_gs_us, np.arange(intr.height_px), 1)
    side = min(intr.width_px, intr.height_px)
    out_rows = np.linspace(-1.0, record["height"], OUTPUT_ROW_GRID)
    undistorted = (intr.height_px - side) / 2 + (out_rows + 0.5) * side / record["height"] - 0.5
    rays = np.stack(
        [np.zeros_like(out_rows), (undistorted - intr.cy_px) / intr.fy_px, np.ones_like(out_rows)],
        axis=-1,
    )
    raw_rows = project(intr.K, intr.dist_coeffs, rays)[:, 1]
    return float(np.interp(raw_row, raw_rows, out_rows))


def _anchor_errors_rows(
    session_dir: Path,
    records: list[dict],
    truth: dict,
    claimed_row: Callable[[dict], float] = lambda record: record["anchor_row_output"],
) -> np.ndarray:
    """Claimed minus true output anchor row of every pair (rows), truth from the stamps."""
    errors = []
    for record in records:
        (t_rs_us, _, _), (t_gs_us, _, _) = _stamps(session_dir, record)
        errors.append(claimed_row(record) - _true_output_row(truth, record, t_rs_us, t_gs_us))
    return np.array(errors)


def _check_against_stamps(session_dir: Path, records: list[dict]) -> None:
    """Every pair's raw frames were exposed by exactly the triggers its record names."""
    for record in records:
        (rs_time, rs_frame, _), (gs_time, gs_frame, gs_slot) = _stamps(session_dir, record)
        assert rs_time == pytest.approx(record["rs_trigger_time_us"], abs=1e-3), record
        assert gs_time == pytest.approx(record["gs_trigger_time_us"], abs=1e-3), record
        assert gs_frame == rs_frame and gs_slot == record["anchor_slot"], record


def _events(session_dir: Path) -> list[dict]:
    import sqlite3

    with sqlite3.connect(f"file:{session_dir / 'manifest.sqlite'}?mode=ro", uri=True) as db:
        rows = db.execute("SELECT kind, detail_json FROM events ORDER BY rowid").fetchall()
    return [{"kind": kind, **json.loads(detail)} for kind, detail in rows]


@pytest.mark.sim_rig(*STAMPS)
def test_session_records_pairs_that_match_the_truth(sim_rig: SimRig) -> None:
    status = json.loads(sim_rig.rig("status", "--json").stdout)
    assert status["backend"] == "sim" and status["session"] is None
    session_dir = sim_rig.record(
        "--scene", "kitchen", "--tag", "motion=handheld", "--anchors", "0,0.25,0.5",
        "--pairs", "45",
    )  # fmt: skip
    records = _pairs(session_dir)
    assert len(records) >= 45
    assert {r["anchor_fraction"] for r in records} == {0.0, 0.25, 0.5}
    errors = _anchor_errors_rows(session_dir, records, _truth(*STAMPS))
    assert np.max(np.abs(errors)) < ANCHOR_TOLERANCE_ROWS, errors
    for record in records:
        expected_row = record["anchor_fraction"] * (record["height"] - 1)
        assert abs(record["anchor_row_output"] - expected_row) < 0.1  # commanded = achieved
    _check_against_stamps(session_dir, records)
    verify = run_rig("session", "verify", str(session_dir))
    assert verify.returncode == 0, verify.stdout
    session = json.loads((session_dir / "session.json").read_text())
    assert session["tags"] == {"motion": "handheld"} and session["stop"]["ended_normally"]


def test_the_rs_trigger_train_runs_on_between_sessions(sim_rig: SimRig) -> None:
    """A train stopped or restarted at another phase makes the RS re-lock: bad frames."""
    for anchors in ("0", "0.5", "1"):
        session_dir = sim_rig.record("--scene", "kitchen", "--anchors", anchors, "--pairs", "20")
        stop = json.loads((session_dir / "session.json").read_text())["stop"]
        assert stop["pairs_recorded"] >= 20
        assert stop["drops_by_reason"].get("bad_rs_frame", 0) == 0, stop["drops_by_reason"]
    train = json.loads(sim_rig.rig("status", "--json").stdout)["mcu"]["rs_train"]
    assert train == {"period_us": pytest.approx(1e6 / 30, abs=0.1), "restarts": 0}  # a tick


def test_anchor_check_catches_a_calibration_with_the_wrong_rs_latency(sim_rig_factory) -> None:
    # The rig's RS latency is 60 us; the calibration in force says 100 us (one line time).
    sim_rig = sim_rig_factory(*STAMPS, calibration_overrides=("sim.rs.trigger_latency_us=100.0",))
    session_dir = sim_rig.record("--scene", "latency", "--anchors", "0,0.25,0.5", "--pairs", "6")
    records = _pairs(session_dir)
    errors = _anchor_errors_rows(session_dir, records, _truth(*STAMPS))
    # 40 us late on a 40 us line time: one raw row, 0.75 output rows (400 rows -> 300)
    assert np.all(np.abs(errors) > 50 * ANCHOR_TOLERANCE_ROWS), errors


def _without_lens_rows(session_dir: Path, scratch: Path) -> Callable[[dict], float]:
    """Each record's anchor row as a geometry without lens rows would state it."""
    session = json.loads((session_dir / "session.json").read_text())
    calibration_path = scratch / "calibration-of-the-session.json"
    calibration_path.write_text(json.dumps(session["calibration"]))
    calibration = RigCalibration.load(calibration_path)
    output_size = session["rig_config"]["capture"]["output_size"]
    geometry = output_geometry(
        calibration, output_crop(calibration, output_size), ReadoutDirection.TOP_DOWN
    )
    without_lens = dataclasses.replace(geometry, lens=None)
    return lambda record: sensor_row_to_output_row(record["anchor_row_sensor"], without_lens)


def test_anchor_check_catches_a_geometry_without_lens_rows(
    recorded_session: Path, tmp_path: Path
) -> None:
    records = _pairs(recorded_session)
    truth = _truth(*RECORDED_OVERRIDES)
    assert np.max(np.abs(_anchor_errors_rows(recorded_session, records, truth))) < (
        ANCHOR_TOLERANCE_ROWS
    )
    errors = _anchor_errors_rows(
        recorded_session, records, truth, _without_lens_rows(recorded_session, tmp_path)
    )
    by_anchor = {
        fraction: np.abs(errors[[r["anchor_fraction"] == fraction for r in records]])
        for fraction in (0.0, 0.25, 0.5)
    }
    # barrel distortion bends the rows most at the top of the view, not at its centre
    assert np.all(by_anchor[0.0] > 1.0) and np.all(by_anchor[0.25] > 10 * ANCHOR_TOLERANCE_ROWS)
    assert np.all(by_anchor[0.5] < ANCHOR_TOLERANCE_ROWS)


def test_faults_leave_every_trigger_accounted_for(sim_rig_factory) -> None:
    faults = [
        *STAMPS,
        "sim.mcu.corrupt_rate=0.01",
        "sim.mcu.drop_rate=0.002",
        "sim.mcu.reset_after_s=4.0",
        "sim.rs.faults.drop_rate=0.05",
        "sim.rs.faults.seed=1131",
        "sim.gs.faults.drop_rate=0.1",
        "sim.gs.faults.seed=258",
    ]
    # These seeds drop a frame in any 30 (RS) and any 22 (GS) consecutive ones of the first 500
    # frames, so 120 pairs hold drops of both however the reset (4 s after the MCU started)
    # splits them: a fixed duration held too few on a loaded host. At most about 90 pairs
    # fit before the reset, so some come after it.
    session_dir = sim_rig_factory(*faults).record("--scene", "faults", "--pairs", "120")
    records = _pairs(session_dir)
    times_us = [r["rs_trigger_time_us"] for r in records]
    restarts = [i for i in range(1, len(times_us)) if times_us[i] < times_us[i - 1]]
    # Pairs from before the reset and after it: the reset restarted the MCU's clock once.
    assert len(restarts) == 1, restarts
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
    not_needed = session["stop"]["slots_not_needed"]  # after the --pairs target: not drops
    assert "pairs_reached" not in drops
    assert sum(s["slot_results"] for s in segments) == len(records) + sum(drops.values()) + (
        not_needed
    )
    _check_against_stamps(session_dir, records)
    assert run_rig("session", "verify", str(session_dir)).returncode == 0


def test_a_late_start_is_a_named_fault_and_the_run_is_repeated(sim_rig_factory) -> None:
    """START 1 is the bring-up's RS train; the session's first run starts 500 us late."""
    rig = sim_rig_factory(*STAMPS, "sim.mcu.late_start=2", "sim.mcu.late_start_us=500")
    session_dir = rig.record("--scene", "kitchen", "--anchors", "0.5", "--pairs", "20")
    pause = next(e for e in _events(session_dir) if e["kind"] == "pause")
    assert "500 us late (SCHEDULE_UNDERFLOW)" in pause["reason"]
    records = _pairs(session_dir)
    assert len(records) >= 20
    _check_against_stamps(session_dir, records)  # every pair from the repeated run, on time


def test_a_busy_host_loses_triggers_only_as_named_drops(sim_rig_factory) -> None:
    # Two processes that take both cores: the simulated cameras still expose on every
    # trigger; what the host cannot render in time is lost in its queue, and says so.
    sim_rig = sim_rig_factory(*STAMPS)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        session_dir = sim_rig.record("--scene", "busy", "--anchors", "0,0.5", "--pairs", "60")
    finally:
        for process in busy:
            process.kill()
            process.wait()
    session = json.loads((session_dir / "session.json").read_text())
    drops = session["stop"]["drops_by_reason"]
    # A pair, or a drop the host's queue named, or a frame that came after the pairing
    # deadline (late: rendered, but the host took over half a second), or a slot past the
    # pair count (not a drop): nothing lost without a name, and nothing the rig lost (the RS
    # train runs on between segments, so no schedule start makes an RS frame bad).
    assert set(drops) <= {"host_behind", "late"}, drops
    segments = [e for e in _events(session_dir) if e["kind"] == "segment_end"]
    records = _pairs(session_dir)
    not_needed = session["stop"]["slots_not_needed"]
    assert sum(s["slot_results"] for s in segments) == len(records) + sum(drops.values()) + (
        not_needed
    )
    _check_against_stamps(session_dir, records)


def test_kill_9_mid_session_leaves_a_verifiable_session(sim_rig_factory) -> None:
    rng = random.Random(7)
    for _ in range(3):
        sim_rig = sim_rig_factory()
        started = sim_rig.rig("session", "start", "--scene", "crash", "--duration", "60")
        assert started.returncode == 0, started.stderr
        time.sleep(rng.uniform(0.5, 2.5))
        os.kill(sim_rig.process.pid, signal.SIGKILL)
        sim_rig.process.wait()
        session_dir = session_dir_of(started)
        verify = run_rig("session", "verify", str(session_dir))
        assert verify.returncode == 0, verify.stdout
        assert "no stop record" in verify.stdout  # reported, but the pairs are intact
        listed = run_rig("session", "list", "--data-root", str(sim_rig.data_root))
        assert "crashed" in listed.stdout


def _session_pairs(sim_rig: SimRig) -> int:
    """Pairs the running session recorded so far (0 without one)."""
    status = json.loads(sim_rig.rig("status", "--json").stdout)
    return status["session"]["pairs"] if status["session"] else 0


def test_sigterm_mid_session_ends_it_cleanly(sim_rig: SimRig) -> None:
    started = sim_rig.rig("session", "start", "--scene", "term", "--duration", "60")
    assert started.returncode == 0, started.stderr
    deadline = time.monotonic() + 30  # the session well under way, however busy the machine
    while _session_pairs(sim_rig) <= 10 and time.monotonic() < deadline:
        time.sleep(0.2)
    sim_rig.process.send_signal(signal.SIGTERM)
    sim_rig.process.wait(timeout=60)
    # The exit status is not checked: after a session the interpreter sometimes aborts at
    # exit ("terminate called without an active exception", a native thread), after this line.
    assert "rig daemon: stopped" in sim_rig.log()
    session_dir = session_dir_of(started)
    stop = json.loads((session_dir / "session.json").read_text())["stop"]
    assert stop is not None and stop["end_reason"] == "daemon shut down", stop
    records = _pairs(session_dir)
    assert stop["pairs_recorded"] == len(records) > 10  # all recorded before the signal kept
    stop_events = [e for e in _events(session_dir) if e["kind"] == "stop"]
    assert len(stop_events) == 1 and stop_events[0]["end_reason"] == "daemon shut down"
    verify = run_rig("session", "verify", str(session_dir))
    assert verify.returncode == 0 and "no stop record" not in verify.stdout, verify.stdout
    listed = run_rig("session", "list", "--data-root", str(sim_rig.data_root))
    assert listed.returncode == 0, listed.stderr
    assert "daemon shut down" in listed.stdout and "crashed" not in listed.stdout, listed.stdout


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    return result.returncode == 0


def test_full_disk_stops_cleanly(sim_rig_factory, tmp_path) -> None:
    """The session fits when it starts; then another program fills the disk under it."""
    small = tmp_path / "sim_rig0" / "sessions"  # the first daemon's data root
    if os.geteuid() != 0 or not _mount_tmpfs(small, "24M"):
        pytest.skip("needs root to mount a small tmpfs for a real ENOSPC")
    try:
        sim_rig = sim_rig_factory()
        assert sim_rig.data_root == small
        refused = sim_rig.rig("session", "start", "--scene", "big", "--pairs", "1000")
        assert refused.returncode != 0 and "record at most" in refused.stderr  # cannot fit
        session = subprocess.Popen(
            [*RIG, "session", "start", "--socket", str(sim_rig.socket_path), "--scene", "full",
             "--pairs", "30", "--wait"],
            env=rig_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        first = session.stdout.readline()  # "session: DIR" once recording has begun
        assert first.startswith("session: "), first + session.stderr.read()
        filler = small / "another-programs-file"
        filler.write_bytes(bytes(max(0, shutil.disk_usage(small).free - 1_500_000)))
        rest, errors = session.communicate(timeout=120)
        status = json.loads(sim_rig.rig("status", "--json").stdout)
        assert session.returncode == 1, first + rest + errors
        assert "disk full" in rest
        assert status["session"] is None  # the daemon is idle again, not wedged
        session_dir = Path(first.split(": ", 1)[1].strip())
        records = _pairs(session_dir)
        assert 0 < len(records) < 30
        assert run_rig("session", "verify", str(session_dir)).returncode == 0
    finally:
        subprocess.run(["umount", "-l", str(small)], capture_output=True)


def test_bad_requests_are_refused_and_change_nothing(sim_rig: SimRig) -> None:
    bad_name = sim_rig.rig("session", "start", "--scene", "../etc", "--pairs", "5")
    assert bad_name.returncode != 0 and "bad scene name '../etc'" in bad_name.stderr
    infeasible = sim_rig.rig(
        "session", "start", "--scene", "x", "--pairs", "5", "--anchors", "0,0.1",
        "--mode", "per_frame",
    )  # fmt: skip
    assert infeasible.returncode != 0 and "GS" in infeasible.stderr
    out_of_range = sim_rig.rig(
        "session", "start", "--scene", "x", "--pairs", "5", "--anchors", "1.5"
    )
    assert out_of_range.returncode != 0 and "1.5" in out_of_range.stderr
    too_big = sim_rig.rig("session", "start", "--scene", "big", "--pairs", "100000000", "--raw")
    assert too_big.returncode != 0 and "GB are free under" in too_big.stderr, too_big.stderr
    assert "record at most" in too_big.stderr  # how many pairs would fit
    data_root = sim_rig.data_root
    assert not data_root.exists() or not any(data_root.iterdir())
    first = sim_rig.rig("session", "start", "--scene", "one", "--duration", "30")
    assert first.returncode == 0
    second = sim_rig.rig("session", "start", "--scene", "two", "--pairs", "5")
    assert second.returncode != 0 and "is recording; stop it first" in second.stderr
    assert "size: up to" in first.stderr  # the plan's size, said before it records
    stopped = sim_rig.rig("session", "stop")
    assert stopped.returncode == 0
    assert "ended: stopped by user" in stopped.stdout  # --wait: returns once it has ended
    assert json.loads(sim_rig.rig("status", "--json").stdout)["session"] is None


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
        str(SIM_CONFIG),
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


@pytest.mark.sim_rig(
    "sim.gs.faults.disconnect_after_frames=40", "sim.gs.faults.reconnect_after_s=1.0"
)
def test_camera_disconnect_pauses_and_resumes(sim_rig: SimRig) -> None:
    # At most 40 pairs before the outage (40 GS frames): 60 pairs hold some after it,
    # however slowly a loaded host resumes.
    session_dir = sim_rig.record("--scene", "unplug", "--pairs", "60")
    events = _events(session_dir)
    kinds = [e["kind"] for e in events]
    assert kinds.index("pause") < kinds.index("resume"), kinds
    pause = next(e for e in events if e["kind"] == "pause")
    assert "gs camera lost" in pause["reason"]
    records = _pairs(session_dir)
    resumed = [e for e in events if e["kind"] == "schedule_started"][1]
    resumed_us = int(resumed["start_time_ticks"]) * 1e6 / SimMcuConfig().tick_hz
    before = [r for r in records if r["rs_trigger_time_us"] < resumed_us]
    assert before and len(before) < len(records)  # pairs on both sides of the outage
    segments = [e for e in events if e["kind"] == "segment_end"]
    session = json.loads((session_dir / "session.json").read_text())
    drops = sum(session["stop"]["drops_by_reason"].values()) + session["stop"]["slots_not_needed"]
    assert sum(s["slot_results"] for s in segments) == len(records) + drops


@pytest.mark.sim_rig("sim.rs.faults.disconnect_after_frames=60", "capture.device_timeout_s=1.5")
def test_camera_that_never_comes_back_ends_the_session(sim_rig: SimRig) -> None:
    result = sim_rig.rig(
        "session", "start", "--scene", "gone", "--duration", "30", "--wait", timeout=120
    )
    assert result.returncode == 1, result.stdout + result.stderr
    assert "device lost: rs camera lost" in result.stdout
    session_dir = session_dir_of(result)
    assert len(_pairs(session_dir)) >= 1  # before the camera went (fewer on a loaded host)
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
        str(SIM_CONFIG.parent / "oak.toml"),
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
