"""Helpers shared by the tests: running the real CLI and the simulated MCU."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

RIG = [sys.executable, "-m", "rig.cli"]
REPO = Path(__file__).resolve().parent.parent


def run_rig(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """Run the real ``rig`` command line and return the completed process."""
    return subprocess.run([*RIG, *args], capture_output=True, text=True, timeout=timeout, cwd=REPO)


@contextmanager
def rig_sim_mcu(*args: str) -> Iterator[str]:
    """Start ``rig sim mcu ARGS`` as a process; yield its port; stop it with SIGTERM."""
    proc = subprocess.Popen(
        [*RIG, "sim", "mcu", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("port: "), f"unexpected first line {line!r}: {proc.stderr.read()}"
        yield line.split(" ", 1)[1].strip()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def session_dir_of(result: subprocess.CompletedProcess) -> Path:
    """The directory `rig session start` printed on its first line (`session: DIR`)."""
    first = result.stdout.splitlines()[0]
    assert first.startswith("session: "), result.stdout + result.stderr
    return Path(first.split(": ", 1)[1].strip())


def wait_for(predicate, timeout_s: float, interval_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passed; return its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())


def pty_pair() -> tuple[int, str]:
    """A raw pseudo-terminal: (master fd, slave path); the caller closes the master."""
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    return master, path


@contextmanager
def rig_daemon(
    tmp_path: Path,
    *overrides: str,
    config: str = "configs/sim.toml",
    calibration_overrides: tuple[str, ...] | None = None,
):
    """Run `rig daemon` on the simulated rig with its own data root, calibration, socket.

    The calibration is the simulator's truth under ``calibration_overrides`` (default: the
    same overrides as the daemon's). Yields ``(socket_path, data_root, process)``; the
    daemon is asked to shut down (and killed if it does not) on exit.
    """
    sets = [item for o in overrides for item in ("--set", o)]
    calibration = tmp_path / "calibration.json"
    data_root = tmp_path / "sessions"
    socket_path = tmp_path / "rig.sock"
    cal_overrides = overrides if calibration_overrides is None else calibration_overrides
    cal_sets = [item for o in cal_overrides for item in ("--set", o)]
    made = run_rig(
        "sim", "calibration", "--config", str(REPO / config), *cal_sets, "--out", str(calibration)
    )
    assert made.returncode == 0, made.stderr
    sets += ["--set", f'rig.data_root="{data_root}"', "--set", f'rig.calibration="{calibration}"']
    proc = subprocess.Popen(
        [*RIG, "daemon", "--config", str(REPO / config), *sets, "--socket", str(socket_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        for line in proc.stdout:
            if line.startswith("socket: "):
                break
        else:
            raise AssertionError(f"daemon did not start: {proc.stderr.read()}")
        yield socket_path, data_root, proc
    finally:
        if proc.poll() is None:
            run_rig("session", "stop", "--socket", str(socket_path), timeout=10)
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
