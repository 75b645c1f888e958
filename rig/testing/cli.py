"""Running the real ``rig`` command line from tests, as a user would."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import click

RIG = [sys.executable, "-m", "rig.cli"]
PACKAGE_ROOT = Path(__file__).resolve().parents[2]  # the directory that holds this rig package


def rig_env() -> dict[str, str]:
    """The environment for ``rig`` subprocesses: they import the same rig package as the
    tests, and a ``RIG_CONFIG`` of the person running them does not reach them."""
    path = [str(PACKAGE_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
    env.pop("RIG_CONFIG", None)
    return env


def run_rig(
    *args: str, timeout: float = 60.0, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    """Run ``rig ARGS`` in a fresh interpreter (``env`` added to :func:`rig_env`) and return
    the completed process (text)."""
    return subprocess.run(
        [*RIG, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**rig_env(), **(env or {})},
    )


def takes_socket(*args: str) -> bool:
    """Whether the ``rig`` command that ``args`` name has a ``--socket`` option."""
    from rig.cli import main

    command: click.Command = main
    for arg in args:
        if not isinstance(command, click.Group) or arg not in command.commands:
            break
        command = command.commands[arg]
    return any("--socket" in param.opts for param in command.params)


def session_dir_of(result: subprocess.CompletedProcess) -> Path:
    """The directory ``rig session start`` printed on its first line (``session: DIR``)."""
    lines = result.stdout.splitlines()
    first = lines[0] if lines else ""
    assert first.startswith("session: "), result.stdout + result.stderr
    return Path(first.split(": ", 1)[1].strip())


@contextmanager
def rig_sim_mcu(*args: str) -> Iterator[str]:
    """Run ``rig sim mcu ARGS`` (a simulated MCU on a pty); yield its port; stop it after."""
    proc = subprocess.Popen(
        [*RIG, "sim", "mcu", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=rig_env(),
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("port: "), f"unexpected first line {line!r}: {proc.stderr.read()}"
        yield line.split(" ", 1)[1].strip()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
