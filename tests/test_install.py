"""The README's set-up puts `rig` on the PATH of a fresh shell, and installs without
setuptools' warnings."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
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


# The editable build `make demo` runs (pip install -e), in this process's setuptools, with
# every warning recorded. InformationOnly is setuptools' notice that an install is editable,
# whatever the project says (the Makefile silences it).
EDITABLE_BUILD = """
import json, sys, warnings
from setuptools import build_meta
wheel_dir, warnings_path = sys.argv[1:]  # the build replaces sys.argv
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    build_meta.build_editable(wheel_dir)
lines = [f"{w.category.__name__}: {str(w.message).strip()}" for w in caught
         if w.category.__name__ != "InformationOnly"]
with open(warnings_path, "w") as out:
    json.dump(lines, out)
"""


def _packaging_copy(destination: Path) -> Path:
    """pyproject.toml, the readme and the packages it finds, copied to ``destination``."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    destination.mkdir()
    for name in ("pyproject.toml", project["project"]["readme"]):
        shutil.copy2(REPO / name, destination / name)
    for pattern in project["tool"]["setuptools"]["packages"]["find"]["include"]:
        package = pattern.rstrip("*")
        shutil.copytree(
            REPO / package, destination / package, ignore=shutil.ignore_patterns("__pycache__")
        )
    return destination


def test_the_packaging_builds_without_setuptools_warnings(tmp_path) -> None:
    source = _packaging_copy(tmp_path / "source")  # the build writes into its source tree
    (tmp_path / "wheel").mkdir()
    warnings_file = tmp_path / "warnings.json"
    build = subprocess.run(
        [sys.executable, "-c", EDITABLE_BUILD, str(tmp_path / "wheel"), str(warnings_file)],
        cwd=source, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    assert json.loads(warnings_file.read_text()) == []
    assert list((tmp_path / "wheel").glob("*.whl"))
