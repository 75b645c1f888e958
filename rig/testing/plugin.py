"""pytest plugin: the simulated rig as fixtures, for the project's tests and labs' own.

Loaded through the ``pytest11`` entry point ``rig`` once the package is installed.

- ``sim_rig``: a running ``rig daemon`` on the simulated rig (a :class:`SimRig`); the
  marker ``@pytest.mark.sim_rig(*overrides, calibration_overrides=(...))`` passes
  ``--set`` overrides to it.
- ``sim_rig_factory(*overrides, calibration_overrides=None)``: start as many as a test
  needs, each in its own directory under the test's ``tmp_path``.
- ``recorded_session``: a small session directory recorded once per test run through the
  real daemon (:data:`RECORDED_PAIRS` pairs at anchors 0, 0.25 and 0.5, raw frames kept,
  frames stamped with the simulator's truth under :data:`RECORDED_OVERRIDES`).

Every daemon stops cleanly at teardown. The ini option ``rig_sim_config`` names another
rig config for the simulated rig (default: the project's ``configs/sim.toml``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest

from rig.testing.sim_rig import SIM_CONFIG, SimRig, start_sim_rig

RECORDED_PAIRS = 12
RECORDED_ANCHORS = "0,0.25,0.5"
RECORDED_OVERRIDES = ("sim.rs.stamp_truth=true", "sim.gs.stamp_truth=true", "capture.raw=true")


def pytest_addoption(parser: pytest.Parser) -> None:
    """The ``rig_sim_config`` ini option."""
    parser.addini(
        "rig_sim_config",
        "rig config of the simulated rig for the rig fixtures, relative to the rootdir "
        "(default: the project's configs/sim.toml)",
        default="",
    )


def pytest_configure(config: pytest.Config) -> None:
    """Declare the ``sim_rig`` marker."""
    config.addinivalue_line(
        "markers",
        "sim_rig(*overrides, calibration_overrides=None): --set overrides for the sim_rig "
        "fixture's daemon (and its calibration, unless calibration_overrides are given)",
    )


def sim_config(config: pytest.Config) -> Path:
    """The rig config the fixtures run: ``rig_sim_config`` or the project's sim.toml."""
    configured = config.getini("rig_sim_config")
    return config.rootpath / configured if configured else SIM_CONFIG


@pytest.fixture
def sim_rig_factory(tmp_path: Path, pytestconfig: pytest.Config) -> Iterator[Callable[..., SimRig]]:
    """Start daemons on the simulated rig: ``start(*overrides, calibration_overrides=None)``."""
    with ExitStack() as running:
        started = 0

        def start(*overrides: str, calibration_overrides: tuple[str, ...] | None = None) -> SimRig:
            nonlocal started
            directory = tmp_path / f"sim_rig{started}"
            started += 1
            return running.enter_context(
                start_sim_rig(
                    directory,
                    *overrides,
                    calibration_overrides=calibration_overrides,
                    config=sim_config(pytestconfig),
                )
            )

        yield start


@pytest.fixture
def sim_rig(request: pytest.FixtureRequest, sim_rig_factory: Callable[..., SimRig]) -> SimRig:
    """A running daemon on the simulated rig, with the ``sim_rig`` marker's overrides."""
    marker = request.node.get_closest_marker("sim_rig")
    if marker is None:
        return sim_rig_factory()
    return sim_rig_factory(*marker.args, **marker.kwargs)


@pytest.fixture(scope="session")
def recorded_session(tmp_path_factory: pytest.TempPathFactory, pytestconfig: pytest.Config) -> Path:
    """A small session recorded through the real daemon, once per test run (its directory)."""
    directory = tmp_path_factory.mktemp("recorded_session")
    with start_sim_rig(directory, *RECORDED_OVERRIDES, config=sim_config(pytestconfig)) as rig:
        return rig.record(
            "--scene", "recorded", "--anchors", RECORDED_ANCHORS, "--pairs", str(RECORDED_PAIRS)
        )
