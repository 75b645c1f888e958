"""Each package's public API: every name in ``__all__`` resolves, and imports stay light."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

PACKAGES = ("strictdata", "firmware_protocol", "calibration", "capture_sessions")


@pytest.mark.parametrize("package", PACKAGES)
def test_every_public_name_resolves(package: str) -> None:
    module = importlib.import_module(package)
    missing = [name for name in module.__all__ if not hasattr(module, name)]
    assert module.__all__ and not missing


def test_the_timing_model_does_not_pull_in_opencv() -> None:
    probe = "import sys, calibration, calibration.timing_model; print('cv2' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert result.stdout.strip() == "False", result.stderr
