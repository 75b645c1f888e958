"""The board's IMU recorded with a session on the simulated rig, on the MCU clock."""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np

from capture_sessions.store import open_session
from rig.daemon.control import request
from rig.testing.cli import run_rig, session_dir_of
from rig.testing.sim_rig import SimRig

TARGET_US = 50.0  # issue 20: every sample within 50 us of the truth


def test_a_session_records_the_imu_on_the_mcu_clock_within_50_us(sim_rig: SimRig) -> None:
    status = json.loads(sim_rig.rig("status", "--json").stdout)
    assert status["imu"]["name"] == "sim-imu" and status["imu"]["gyro_rate_hz"] == 400.0
    session_dir = sim_rig.record("--scene", "imu", "--duration", "6")
    truth = request(sim_rig.socket_path, "sim_imu_truth", timeout_s=30.0)
    reader = open_session(session_dir)
    gyro, accel = reader.imu("gyro"), reader.imu("accel")
    assert len(gyro.mcu_time_us) > 0.8 * 400 * 6 and len(accel.mcu_time_us) > 0.8 * 250 * 6
    placed = np.isfinite(gyro.mcu_time_us)
    assert placed.all()  # every sample on the MCU clock (the fit came with the first pairs)
    # Each recorded sample against the truth of the sample with the nearest board time (the
    # recorded one carries the IMU's timestamp jitter, a few us; samples are 2.5 ms apart).
    board = np.asarray(truth["board_time_ns"], dtype=np.int64)
    nearest = np.clip(np.searchsorted(board, gyro.board_time_ns), 1, len(board) - 1)
    nearest -= (gyro.board_time_ns - board[nearest - 1]) < (board[nearest] - gyro.board_time_ns)
    assert np.abs(board[nearest] - gyro.board_time_ns).max() < 50_000  # matched
    error_us = gyro.mcu_time_us - np.asarray(truth["mcu_time_us"])[nearest]
    assert np.abs(error_us).max() < TARGET_US, np.abs(error_us).max()
    # The uncertainty each sample carries is honest: the error is inside it.
    inside = np.abs(error_us) <= gyro.time_uncertainty_us
    assert inside.mean() >= 0.99 and np.median(gyro.time_uncertainty_us) < TARGET_US
    # A still accelerometer would read 9.81 m/s^2; hand-held, it averages near it.
    assert 8.0 < float(np.linalg.norm(accel.values, axis=1).mean()) < 11.5
    events = [e for e in reader.events() if e["kind"] == "imu"]
    assert [e["detail"]["state"] for e in events] == ["recording", "ended"]
    assert events[-1]["detail"]["samples"] == len(gyro.report) + len(accel.report)
    assert events[-1]["detail"]["reports_lost"] == 0
    verify = run_rig("session", "verify", str(session_dir))
    assert verify.returncode == 0, verify.stdout


def test_kill_9_keeps_the_imu_samples_already_committed(sim_rig: SimRig) -> None:
    started = sim_rig.rig("session", "start", "--scene", "crash", "--duration", "60")
    assert started.returncode == 0, started.stderr
    time.sleep(3.0)
    os.kill(sim_rig.process.pid, signal.SIGKILL)
    sim_rig.process.wait()
    session_dir = session_dir_of(started)
    gyro = open_session(session_dir).imu("gyro")
    # at most one flush (0.25 s) and what the fit waited for is lost: most of 3 s is there
    assert len(gyro.report) > 400 * 1.5
    verify = run_rig("session", "verify", str(session_dir))
    assert verify.returncode == 0, verify.stdout


def test_a_board_without_an_imu_records_as_before_and_says_so(sim_rig_factory) -> None:
    rig = sim_rig_factory("sim.imu.present=false")
    status = rig.rig("status")
    assert "imu:          none (the simulated board has no IMU" in status.stdout
    session_dir = rig.record("--scene", "no-imu", "--pairs", "5")
    reader = open_session(session_dir)
    assert len(reader.imu("gyro").report) == 0
    assert not [e for e in reader.events() if e["kind"] == "imu"]
