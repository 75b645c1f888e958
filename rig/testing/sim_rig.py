"""A running ``rig daemon`` on the simulated rig, with its own data root, calibration, socket.

:func:`start_sim_rig` writes a calibration equal to the simulator's truth (``rig sim
calibration``), starts the daemon on ``configs/sim.toml`` with ``--set`` overrides and
yields a :class:`SimRig`; on exit it stops a running session, sends SIGTERM and waits for
the daemon to end (killing it only if it does not).
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from rig.testing.cli import PACKAGE_ROOT, RIG, rig_env, run_rig, session_dir_of, takes_socket

SIM_CONFIG = PACKAGE_ROOT / "configs" / "sim.toml"
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class SimRig:
    """A daemon on the simulated rig and the files it owns."""

    socket_path: Path
    data_root: Path
    calibration_path: Path
    config_path: Path
    log_path: Path  # the daemon's stdout and stderr
    process: subprocess.Popen

    @property
    def config_options(self) -> tuple[str, ...]:
        """``--config`` and the calibration in force, for commands that read the config."""
        return (
            "--config",
            str(self.config_path),
            "--set",
            f'rig.calibration="{self.calibration_path}"',
        )

    def rig(self, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
        """Run ``rig ARGS`` against this daemon (``--socket`` added where the command has it)."""
        if takes_socket(*args) and "--socket" not in args:
            args = (*args, "--socket", str(self.socket_path))
        return run_rig(*args, timeout=timeout)

    def record(self, *args: str, timeout: float = 120.0) -> Path:
        """Run ``rig session start --wait ARGS``; assert it ended well; return its directory."""
        result = self.rig("session", "start", "--wait", *args, timeout=timeout)
        assert result.returncode == 0, result.stdout + result.stderr
        return session_dir_of(result)

    def log(self) -> str:
        """What the daemon printed so far."""
        return self.log_path.read_text(errors="replace")


def _wait_until_serving(rig: SimRig) -> None:
    """Block until the daemon printed its ``socket:`` line; AssertionError if it did not."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if any(line.startswith("socket: ") for line in rig.log().splitlines()):
            return
        if rig.process.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"rig daemon did not start:\n{rig.log()}")


def _stop(rig: SimRig) -> None:
    """End a running session, then SIGTERM the daemon and wait (kill after a timeout)."""
    if rig.process.poll() is None:
        run_rig("session", "stop", "--socket", str(rig.socket_path), timeout=10)
        rig.process.terminate()
    try:
        rig.process.wait(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        rig.process.kill()
        rig.process.wait()


@contextmanager
def start_sim_rig(
    directory: Path,
    *overrides: str,
    calibration_overrides: tuple[str, ...] | None = None,
    config: Path = SIM_CONFIG,
) -> Iterator[SimRig]:
    """Run ``rig daemon`` on the simulated rig with everything it writes under ``directory``.

    ``overrides`` are ``--set`` items for the daemon (the simulator's truth and the rig
    config). The calibration is the simulator's truth under ``calibration_overrides``
    (default: the daemon's overrides), so a test can give the rig a truth its calibration
    does not know.
    """
    directory.mkdir(parents=True, exist_ok=True)
    calibration = directory / "calibration.json"
    data_root = directory / "sessions"
    cal_overrides = overrides if calibration_overrides is None else calibration_overrides
    made = run_rig(
        "sim", "calibration", "--config", str(config), *_sets(cal_overrides),
        "--out", str(calibration),
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    sets = [*overrides, f'rig.data_root="{data_root}"', f'rig.calibration="{calibration}"']
    socket_path = directory / "control" / "rig.sock"  # a directory the daemon makes 0700
    log_path = directory / "daemon.log"
    with log_path.open("w") as log:
        process = subprocess.Popen(
            [*RIG, "daemon", "--config", str(config), *_sets(sets), "--socket", str(socket_path)],
            stdout=log,
            stderr=subprocess.STDOUT,
            text=True,
            env=rig_env(),
        )
    rig = SimRig(socket_path, data_root, calibration, Path(config), log_path, process)
    try:
        _wait_until_serving(rig)
        yield rig
    finally:
        _stop(rig)


def _sets(overrides: tuple[str, ...] | list[str]) -> list[str]:
    """``--set`` options for each override."""
    return [item for override in overrides for item in ("--set", override)]
