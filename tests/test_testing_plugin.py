"""The pytest plugin ``rig.testing.plugin``: how pytest finds it, its fixtures, and the
example tests of docs/testing.md (the tests a lab would write against the simulated rig)."""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import OpenImageIO as oiio
import pytest

import rig.testing.plugin
from calibration.model import RigCalibration
from rig.testing.cli import PACKAGE_ROOT, run_rig, takes_socket
from rig.testing.sim_rig import SimRig, start_sim_rig

REPO = Path(__file__).resolve().parents[1]
ENTRY_POINT = "rig"


def _pytest11() -> dict[str, str]:
    """The ``pytest11`` entry points pyproject.toml declares."""
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    return pyproject["project"]["entry-points"]["pytest11"]


def test_pyproject_declares_the_plugin_entry_point(pytestconfig: pytest.Config) -> None:
    assert _pytest11() == {ENTRY_POINT: "rig.testing.plugin"}
    assert pytestconfig.pluginmanager.is_registered(rig.testing.plugin)


def test_the_plugin_is_registered_once(pytestconfig: pytest.Config, sim_rig_factory) -> None:
    """Run by the test below in a fresh pytest: prints the name pytest registered it under."""
    assert callable(sim_rig_factory)  # its fixtures are there (none started: no daemon)
    manager = pytestconfig.pluginmanager
    names = [name for name, plugin in manager.list_name_plugin() if plugin is rig.testing.plugin]
    print(f"rig plugin registered as {names}")
    assert len(names) == 1


def _installed_entry_point(site: Path) -> None:
    """Make ``site`` hold a distribution with the entry points pyproject.toml declares."""
    dist_info = site / "rig_plugin_probe-0.dist-info"
    dist_info.mkdir(parents=True)
    (dist_info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: rig-plugin-probe\nVersion: 0\n"
    )
    lines = [f"{name} = {target}" for name, target in _pytest11().items()]
    (dist_info / "entry_points.txt").write_text("[pytest11]\n" + "\n".join(lines) + "\n")


@pytest.mark.parametrize(
    ("installed", "registered_as"),
    [(True, ENTRY_POINT), (False, "rig.testing.plugin")],
    ids=["through-the-entry-point", "through-the-conftest"],
)
def test_pytest_loads_the_plugin_once_either_way(
    tmp_path: Path, installed: bool, registered_as: str
) -> None:
    site = tmp_path / "site"
    site.mkdir()
    options = []
    if installed:
        _installed_entry_point(site)
    else:
        options = ["-p", f"no:{ENTRY_POINT}"]  # as from a source tree: only the conftest
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(PACKAGE_ROOT)])}
    this_test = f"{Path(__file__).relative_to(REPO)}::test_the_plugin_is_registered_once"
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", *options, this_test],
        capture_output=True, text=True, cwd=REPO, env=env, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"rig plugin registered as ['{registered_as}']" in result.stdout, result.stdout


def test_rig_adds_the_socket_only_to_commands_that_take_one() -> None:
    assert takes_socket("status") and takes_socket("session", "start", "--pairs", "5")
    assert takes_socket("calibrate", "timing") and takes_socket("preview")
    assert not takes_socket("session", "pairs", "DIR") and not takes_socket("sim", "truth")


@pytest.mark.sim_rig("sim.rs.line_time_us=30.0")
def test_marker_overrides_reach_the_daemon_and_its_calibration(sim_rig: SimRig) -> None:
    status = json.loads(sim_rig.rig("status", "--json").stdout)
    calibration = RigCalibration.load(sim_rig.calibration_path)
    assert status["calibration_id"] == calibration.calibration_id
    assert calibration.timing.line_time_us == 30.0
    assert sim_rig.data_root.parent == sim_rig.socket_path.parent.parent  # one per rig


def test_factory_calibration_can_differ_from_the_rig(sim_rig_factory) -> None:
    nominal = sim_rig_factory("sim.rs.line_time_us=30.0", calibration_overrides=())
    other = sim_rig_factory("sim.rs.line_time_us=30.0")
    assert RigCalibration.load(nominal.calibration_path).timing.line_time_us == 40.0
    assert RigCalibration.load(other.calibration_path).timing.line_time_us == 30.0
    assert nominal.socket_path != other.socket_path
    assert nominal.process.poll() is None and other.process.poll() is None  # both running


def test_a_sim_rig_stops_cleanly_when_the_test_is_done(tmp_path: Path) -> None:
    with start_sim_rig(tmp_path / "rig") as sim_rig:
        assert sim_rig.rig("status").returncode == 0
    assert sim_rig.process.returncode == 0, sim_rig.log()
    assert sim_rig.log().rstrip().endswith("rig daemon: stopped")
    assert run_rig("status", "--socket", str(sim_rig.socket_path)).returncode != 0


# --- the examples of docs/testing.md ------------------------------------------------------


@pytest.mark.sim_rig("sim.trajectory.kind=static")
def test_my_client_records_the_anchor_it_asked_for(sim_rig):
    session_dir = sim_rig.record("--scene", "lab", "--anchors", "0.5", "--pairs", "5")
    listed = sim_rig.rig("session", "pairs", str(session_dir), "--json")
    pairs = [json.loads(line) for line in listed.stdout.splitlines()]
    assert len(pairs) >= 5
    for pair in pairs:
        assert pair["anchor_row_output"] == pytest.approx((pair["height"] - 1) / 2, abs=0.1)


def test_my_analysis_reads_every_pair(recorded_session):
    listed = run_rig("session", "pairs", str(recorded_session), "--json")
    pairs = [json.loads(line) for line in listed.stdout.splitlines()]
    assert {pair["anchor_fraction"] for pair in pairs} == {0.0, 0.25, 0.5}
    for pair in pairs:
        rs = oiio.ImageBuf(str(recorded_session / pair["rs_path"])).get_pixels(oiio.UINT8)
        gs = oiio.ImageBuf(str(recorded_session / pair["gs_path"])).get_pixels(oiio.UINT8)
        assert rs.shape[:2] == gs.shape[:2] == (pair["height"], pair["width"])


def test_docs_show_these_examples() -> None:
    docs = (REPO / "docs" / "testing.md").read_text()
    for example in (
        test_my_client_records_the_anchor_it_asked_for,
        test_my_analysis_reads_every_pair,
    ):
        source = inspect.getsource(example)
        assert "\n".join("    " + line if line else "" for line in source.splitlines()) in docs
