"""The run checks: FSIN lock and frames missing the pairing window by a constant offset.

Pure logic on synthetic frames, then the real daemon on the simulated rig: a free-running RS
and an RS latency the calibration does not know each pause the session with the reason,
which ``rig status``, the session's events and the ``--wait`` client all show.
"""

from __future__ import annotations

import json
import random
import re
import sqlite3
import time
from pathlib import Path

import pytest

from rig.engine.fsin_lock import FSIN_LOCK_FAULT, FsinLock
from rig.engine.schedule_run import TIMING_OFFSET_FAULT, is_run_check_fault
from rig.testing.cli import session_dir_of
from tests.test_pairing import L_RS, PERIOD, START, gs_frame, pairer, rs_frame

PERIOD_US = PERIOD / 10
START_US = START / 10


def _lock_after(frame_times_us: list[float]) -> FsinLock:
    lock = FsinLock(START_US, PERIOD_US, L_RS)
    for t in frame_times_us:
        lock.add_frame(t)
    return lock


def test_a_locked_rs_passes_with_jitter_and_a_constant_offset() -> None:
    rng = random.Random(1)
    for offset_us in (0.0, 2_000.0):
        times = [
            START_US + f * PERIOD_US + L_RS + offset_us + rng.uniform(-50, 50) for f in range(300)
        ]
        lock = _lock_after(times)
        assert lock.verdict() is None, (offset_us, lock.spread_us(), lock.drift_us())
        assert abs(lock.drift_us()) < 50


def test_a_free_running_rs_is_not_locked() -> None:
    free_period_us = PERIOD_US * 1.003  # its own rate
    times = [START_US + 5_000 + f * free_period_us for f in range(30)]
    verdict = _lock_after(times).verdict()
    assert verdict is not None and verdict.startswith(FSIN_LOCK_FAULT)
    assert "rig doctor" in verdict


def test_a_slow_drift_is_caught_over_the_run() -> None:
    drift_period_us = PERIOD_US * (1 + 60e-6)  # 2 us per frame, under the spread limit
    lock = FsinLock(START_US, PERIOD_US, L_RS)
    verdicts = []
    for f in range(1_200):
        lock.add_frame(START_US + L_RS + f * drift_period_us)
        verdicts.append(lock.verdict())
    assert verdicts[100] is None and verdicts[-1] is not None
    assert lock.spread_us() < 100  # the recent frames alone look locked


def test_an_rs_on_the_gs_line_is_not_locked() -> None:
    times = [START_US + L_RS + f * PERIOD_US / 2 for f in range(20)]  # twice the RS rate
    assert _lock_after(times).verdict() is not None


def test_frames_of_an_earlier_run_are_ignored() -> None:
    lock = _lock_after([START_US - 3 * PERIOD_US + 7_000, START_US - 2 * PERIOD_US])
    assert lock.frames == 0


def test_frames_missing_by_a_constant_offset_are_measured() -> None:
    p = pairer()
    for f in range(20):
        p.add_frame("rs", rs_frame(f, shift_us=2_000.0 + (f % 3) * 10))
        p.add_frame("gs", gs_frame(f, 0))
    late = p.late_offset()
    assert late is not None and late.camera == "rs"
    assert late.offset_us == pytest.approx(2_010.0, abs=1)
    message = late.describe()
    assert "about 2.0 ms after" in message and "rig calibrate timing" in message


def test_scattered_misses_and_paired_frames_are_not_an_offset() -> None:
    p = pairer()
    rng = random.Random(2)
    for f in range(30):
        p.add_frame("rs", rs_frame(f, shift_us=rng.choice([-1, 1]) * rng.uniform(1_500, 15_000)))
    assert p.late_offset() is None
    p = pairer()
    for f in range(30):
        p.add_frame("rs", rs_frame(f, shift_us=2_000.0 if f != 25 else 0.0))
    assert p.late_offset() is None  # frame 25 paired: the last misses are too few
    p.add_frame("gs", gs_frame(1, 1, shift_us=-3_000.0))
    assert p.late_offset() is None


def test_run_check_faults_are_told_apart() -> None:
    assert is_run_check_fault(f"{FSIN_LOCK_FAULT}: ...")
    assert is_run_check_fault(f"{TIMING_OFFSET_FAULT}: ...")
    assert not is_run_check_fault("mcu reset (boot id changed)")


# -- end to end ------------------------------------------------------------------------------


def _events(session_dir: Path) -> list[dict]:
    with sqlite3.connect(f"file:{session_dir / 'manifest.sqlite'}?mode=ro", uri=True) as db:
        rows = db.execute("SELECT kind, detail_json FROM events ORDER BY rowid").fetchall()
    return [{"kind": kind, **json.loads(detail)} for kind, detail in rows]


def _session_ends_on(rig, reason: str) -> tuple[str, Path]:
    """Record with --wait; meanwhile rig status must show the reason as the rig's fault."""
    import subprocess
    import sys

    deadline = time.monotonic() + 60
    while not json.loads(rig.rig("status", "--json").stdout)["clock"]["converged"]:
        assert time.monotonic() < deadline, "the clock model did not converge"
        time.sleep(0.5)
    command = [sys.executable, "-m", "rig.cli", "session", "start", "--wait", "--scene", "x"]
    command += ["--duration", "30", "--socket", str(rig.socket_path)]
    client = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    faults = []
    deadline = time.monotonic() + 60
    while client.poll() is None and time.monotonic() < deadline:
        status = json.loads(rig.rig("status", "--json").stdout)
        faults.append(status["fault"])
        time.sleep(0.5)
    out, err = client.communicate(timeout=60)
    assert client.returncode == 1, (out, err)
    assert any(reason in fault for fault in faults), faults
    return out, Path(session_dir_of(subprocess.CompletedProcess(command, 1, out, err)))


def test_a_free_running_rs_pauses_the_session_and_ends_it(sim_rig_factory) -> None:
    rig = sim_rig_factory("sim.wiring.rs_fsin_connected=false", "capture.device_timeout_s=2")
    out, session_dir = _session_ends_on(rig, FSIN_LOCK_FAULT)
    assert FSIN_LOCK_FAULT in out
    pause = next(e for e in _events(session_dir) if e["kind"] == "pause")
    assert pause["reason"].startswith(FSIN_LOCK_FAULT)
    assert json.loads(rig.rig("status", "--json").stdout)["fault"] == ""  # cleared at the end


def test_an_unknown_latency_is_measured_and_told(sim_rig_factory) -> None:
    rig = sim_rig_factory(
        "sim.rs.trigger_latency_us=2060", "capture.device_timeout_s=2", calibration_overrides=()
    )
    out, session_dir = _session_ends_on(rig, TIMING_OFFSET_FAULT)
    # The truth is 2.0 ms late. The frames are placed on the MCU clock through the clock
    # model, whose offset a loaded host leaves a few hundred us off (CI measured 1.8): the
    # measurement, rounded to 0.1 ms, within 0.3 ms of the truth.
    measured = (
        r"every RS frame arrived about (1\.[7-9]|2\.[0-3]) ms after its predicted exposure time"
    )
    assert re.search(measured, out), out
    assert "rig calibrate timing" in out
    pause = next(e for e in _events(session_dir) if e["kind"] == "pause")
    assert re.search(measured, pause["reason"]), pause["reason"]


def test_an_offset_is_measured_through_clock_noise_and_outliers() -> None:
    p = pairer()
    rng = random.Random(3)
    for f in range(20):
        noise_us = 9_000.0 if f in (4, 11) else rng.uniform(-400, 400)  # two outliers
        p.add_frame("rs", rs_frame(f, shift_us=-2_500.0 + noise_us))
    late = p.late_offset()
    assert late is not None and late.offset_us == pytest.approx(-2_500.0, abs=300)
    assert "before its predicted exposure time" in late.describe()
