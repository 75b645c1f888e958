"""What the IMU costs the daemon, and how well its samples are placed on the MCU clock.

Records the same session on the simulated rig twice, with the board's IMU and without it
(``sim.imu.present=false``, the baseline of the same run), and prints the daemon's CPU per
second of capture for each and the difference. For the session with the IMU it prints how
far the recorded sample times are from the simulator's truth (max and RMS, us) and the
median time uncertainty the samples carry, with the share of samples inside it.

    python benchmarks/bench_imu.py [--seconds S]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from capture_sessions.store import open_session
from rig.daemon.control import request
from rig.testing.cli import run_rig, session_dir_of
from rig.testing.sim_rig import start_sim_rig

TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S


def _session(root: Path, seconds: float, *overrides: str) -> tuple[float, Path, dict]:
    """Record one session; its daemon's CPU per capture second, its directory, IMU truth."""
    with start_sim_rig(root, *overrides) as rig:
        before, started = _cpu_s(rig.process.pid), time.monotonic()
        result = rig.rig("session", "start", "--wait", "--scene", "bench",
                         "--duration", f"{seconds:g}", timeout=seconds + 120)  # fmt: skip
        elapsed = time.monotonic() - started
        cpu_per_s = (_cpu_s(rig.process.pid) - before) / elapsed
        truth = request(rig.socket_path, "sim_imu_truth", timeout_s=30.0)
    assert result.returncode == 0, result.stderr
    return cpu_per_s, session_dir_of(result), truth


def main() -> None:
    """Record both sessions and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        without_cpu, _, _ = _session(Path(tmp) / "without", args.seconds, "sim.imu.present=false")
        with_cpu, session_dir, truth = _session(Path(tmp) / "with", args.seconds)
        gyro = open_session(session_dir).imu("gyro")
        assert run_rig("session", "verify", str(session_dir)).returncode == 0
    board = np.asarray(truth["board_time_ns"], dtype=np.int64)
    nearest = np.clip(np.searchsorted(board, gyro.board_time_ns), 1, len(board) - 1)
    nearest -= (gyro.board_time_ns - board[nearest - 1]) < (board[nearest] - gyro.board_time_ns)
    error = gyro.mcu_time_us - np.asarray(truth["mcu_time_us"])[nearest]
    print(f"baseline_daemon_cores_without_imu: {without_cpu:.3f} cores")
    print(f"daemon_cores_with_imu: {with_cpu:.3f} cores")
    print(f"imu_cost_cores: {with_cpu - without_cpu:+.3f} cores (CPU s per capture s)")
    print(f"imu_samples: {len(gyro.report)} gyro in {args.seconds:g} s")
    print(f"imu_time_error_max_us: {np.abs(error).max():.1f} us (target 50)")
    print(f"imu_time_error_rms_us: {np.sqrt(np.mean(error**2)):.1f} us")
    inside = float(np.mean(np.abs(error) <= gyro.time_uncertainty_us))
    print(f"imu_time_uncertainty_median_us: {np.median(gyro.time_uncertainty_us):.1f} us "
          f"({100 * inside:.1f} % of samples inside it)")  # fmt: skip


if __name__ == "__main__":
    main()
