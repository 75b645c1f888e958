"""Shared pytest set-up: the rig's pytest plugin, and ``hardware`` tests only with ``--hardware``.

Installed, the package registers ``rig.testing.plugin`` through its ``pytest11`` entry
point; from a source tree (or with ``-p no:rig``) this conftest registers it instead.
"""

from __future__ import annotations

import pytest

import rig.testing.plugin


def pytest_addoption(parser: pytest.Parser) -> None:
    """Add ``--hardware`` to run tests that need a real sync MCU or OAK cameras."""
    parser.addoption(
        "--hardware",
        action="store_true",
        default=False,
        help="run tests marked 'hardware' (need a real sync MCU or OAK cameras)",
    )


def pytest_configure(config: pytest.Config) -> None:
    """Register the rig plugin unless pytest already did (through the entry point)."""
    if not config.pluginmanager.is_registered(rig.testing.plugin):
        config.pluginmanager.register(rig.testing.plugin, "rig.testing.plugin")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip ``hardware`` tests unless ``--hardware`` was given."""
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(
        reason="needs real hardware (sync MCU / OAK cameras): run with --hardware"
    )
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
