"""``rig --help``: every command group listed, every command documented, nothing heavy loaded."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from importlib.metadata import version

import click
import pytest
from click.testing import CliRunner

from rig.cli import main
from rig.testing.cli import PACKAGE_ROOT, run_rig

GROUPS = {
    "daemon",
    "status",
    "session",
    "sim",
    "mcu",
    "preview",
    "camera",
    "calibrate",
    "firmware",
    "qa",
    "export",
    "report",
    "synth",
    "doctor",
    "hardware",
}
HEAVY_MODULES = ("depthai", "rerun", "cv2")


def _commands(command: click.Command, path: tuple[str, ...] = ()) -> Iterator[tuple[str, ...]]:
    """The path of ``command`` and of every command below it, depth first."""
    yield path
    if isinstance(command, click.Group):
        for name, sub in command.commands.items():
            yield from _commands(sub, (*path, name))


def _listed_commands(help_text: str) -> set[str]:
    """Names in the ``Commands:`` section of a help text."""
    section = help_text.split("Commands:", 1)[1]
    # a command's line starts two spaces in; its wrapped description further in
    return {line.split()[0] for line in section.splitlines() if line[:3].strip() and line.strip()}


def _description(help_text: str) -> str:
    """The text between the usage line and the options."""
    body = help_text.split("\n", 1)[1]
    return body.split("Options:", 1)[0].strip()


def test_top_level_help_lists_every_command_group() -> None:
    result = run_rig("--help")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("Usage: ")
    assert _listed_commands(result.stdout) == GROUPS
    assert "..." not in result.stdout.split("Commands:", 1)[1]  # whole, wrapped, not cut


def test_the_tree_reaches_nested_commands() -> None:
    paths = set(_commands(main))
    assert {("calibrate", "intrinsics"), ("session", "start"), ("sim", "mcu")} <= paths
    assert ("mcu", "ping") in paths


@pytest.mark.parametrize("path", list(_commands(main)), ids=lambda p: " ".join(p) or "rig")
def test_every_command_answers_help_with_a_description(path: tuple[str, ...]) -> None:
    result = CliRunner().invoke(main, [*path, "--help"], prog_name="rig")
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"Usage: {' '.join(('rig', *path))} ")
    assert _description(result.output)
    assert "Options:" in result.output and "--help" in result.output


def test_version_is_the_package_version() -> None:
    result = CliRunner().invoke(main, ["--version"], prog_name="rig")
    assert result.exit_code == 0
    assert result.output == f"rig, version {version('rsgs-rig')}\n"


def test_help_does_not_import_the_heavy_libraries() -> None:
    probe = (
        "import json, sys\n"
        "from rig.cli import main\n"
        "try:\n"
        "    main(['--help'], prog_name='rig')\n"
        "except SystemExit as stop:\n"
        "    code = stop.code\n"
        f"loaded = sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY_MODULES!r})\n"
        "print(json.dumps({'code': code, 'loaded': loaded}))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, cwd=PACKAGE_ROOT, timeout=60
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.splitlines()[-1])
    assert report == {"code": 0, "loaded": []}


def test_rig_config_in_the_environment_is_every_commands_config(tmp_path) -> None:
    """One config for every command: $RIG_CONFIG stands in for --config."""
    config = tmp_path / "rig.toml"
    store = tmp_path / "store"
    config.write_text(f'[rig]\ncalibration = "{store / "current.json"}"\n')
    env = {"RIG_CONFIG": str(config)}
    listed = run_rig("calibrate", "list", "--json", env=env)
    assert listed.returncode == 0, listed.stderr
    made = run_rig("sim", "calibration", env=env)
    assert made.returncode == 0, made.stderr
    assert str(store) in made.stdout  # written to the store of $RIG_CONFIG's rig.calibration
    shown = run_rig("calibrate", "show", "--json", env=env)
    assert shown.returncode == 0, shown.stderr
