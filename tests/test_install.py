"""The README's set-up puts `rig` on the PATH of a fresh shell."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from rig import __version__

REPO = Path(__file__).resolve().parent.parent
BARE_PATH = "/usr/bin:/bin"  # a fresh shell's PATH without the venv


def _fresh_shell(command: str, path: str, home: Path) -> subprocess.CompletedProcess:
    env = {"PATH": path, "HOME": str(home), "LANG": "C.UTF-8"}
    return subprocess.run(
        ["bash", "--noprofile", "--norc", "-c", command],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip


def test_rig_is_not_found_without_the_setup(tmp_path) -> None:
    result = _fresh_shell("rig --version", BARE_PATH, tmp_path)
    assert result.returncode == 127  # what a new lab member met: command not found


def test_activating_the_venv_finds_rig(tmp_path) -> None:
    result = _fresh_shell("source .venv/bin/activate && rig --version", BARE_PATH, tmp_path)
    assert result.returncode == 0, result.stderr
    assert __version__ in result.stdout


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_make_install_links_rig_for_every_shell(tmp_path) -> None:
    bindir = tmp_path / "bin"
    make = subprocess.run(
        ["make", "-s", "install", f"BINDIR={bindir}"],
        cwd=REPO, env={**os.environ, "PATH": BARE_PATH}, capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    assert make.returncode == 0, make.stderr
    assert f"add {bindir} to PATH" in make.stdout  # it says what to do when BINDIR is not on it
    result = _fresh_shell("rig --version", f"{bindir}:{BARE_PATH}", tmp_path)
    assert result.returncode == 0, result.stderr
    assert __version__ in result.stdout
