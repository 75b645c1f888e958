"""Shared pytest set-up: tests marked ``hardware`` run only with ``--hardware``."""

from __future__ import annotations

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    """Add ``--hardware`` to run tests that need a real sync MCU or OAK cameras."""
    parser.addoption(
        "--hardware",
        action="store_true",
        default=False,
        help="run tests marked 'hardware' (need a real sync MCU or OAK cameras)",
    )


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
