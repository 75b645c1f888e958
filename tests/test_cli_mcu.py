"""The real command line: `rig sim mcu`, `rig mcu info`, `rig mcu ping`."""

from __future__ import annotations

import json
import os
import time

import pytest

from rig.testing.cli import rig_sim_mcu, run_rig


def test_help_is_fast_and_lists_commands() -> None:
    started = time.monotonic()
    result = run_rig("--help")
    assert result.returncode == 0
    assert "sim" in result.stdout and "mcu" in result.stdout
    assert time.monotonic() - started < 5.0  # a fresh interpreter, no heavy imports
    probe = run_rig("mcu", "ping", "--help")
    assert "--count" in probe.stdout and "Exits with status 1" in probe.stdout


def test_info_json_over_a_noisy_link() -> None:
    with rig_sim_mcu("--corrupt-rate", "0.02", "--seed", "5") as port:
        assert port.startswith("/dev/pts/")
        result = run_rig("mcu", "info", "--port", port, "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["protocol_version"] == 2
    assert info["firmware_version"] == "0.2.0"
    assert len(info["boot_id"]) == 8
    assert info["capabilities"]["tick_hz"] == 10_000_000
    assert info["capabilities"]["has_led"] is True


def test_ping_json_reports_rtt_and_clock() -> None:
    with rig_sim_mcu("--corrupt-rate", "0.02", "--drift-ppm", "100", "--seed", "6") as port:
        result = run_rig(
            "mcu", "ping", "--port", port, "--count", "40", "--interval-s", "0.04", "--json"
        )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["answered"] == 40 and report["lost"] == 0
    assert report["retransmits"] > 0  # 2 % corruption really happened
    assert 0 < report["rtt_us"]["min"] <= report["rtt_us"]["median"]
    assert report["clock"]["n_samples"] == 40
    clock = report["clock"]
    # 40 pings over ~2 s of a noisy link pin the drift down only so far: within what it says.
    assert abs(clock["drift_ppm"] - 100) < clock["drift_uncertainty_ppm"] + 5.0


def test_ping_exits_nonzero_when_pings_are_lost() -> None:
    # A stalled MCU loses pings for good; the command says so and exits 1.
    # The stall starts late enough for the command to start and shake hands under load.
    with rig_sim_mcu("--stall-after-s", "2.5", "--stall-s", "30") as port:
        result = run_rig(
            "mcu",
            "ping",
            "--port",
            port,
            "--count",
            "40",
            "--interval-s",
            "0.1",
            "--timeout-s",
            "0.3",
            "--json",
        )
    assert result.returncode == 1
    report = json.loads(result.stdout)
    assert report["lost"] >= 1 and "not acknowledged" in report["last_error"]


def test_incompatible_firmware_is_refused_with_advice() -> None:
    with rig_sim_mcu("--protocol-version", "7") as port:
        result = run_rig("mcu", "info", "--port", port)
    assert result.returncode != 0
    assert "protocol version 7" in result.stderr and "Flash firmware" in result.stderr


def test_missing_port_is_a_clear_error() -> None:
    result = run_rig("mcu", "info", "--port", "/dev/ttyDOES_NOT_EXIST")
    assert result.returncode != 0
    assert "cannot open serial port '/dev/ttyDOES_NOT_EXIST'" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.hardware
def test_real_mcu_info_and_ping() -> None:
    port = os.environ.get("RIG_MCU_PORT")
    if not port:
        pytest.skip("set RIG_MCU_PORT to the sync MCU's serial port")
    info = run_rig("mcu", "info", "--port", port, "--json")
    assert info.returncode == 0, info.stderr
    ping = run_rig("mcu", "ping", "--port", port, "--count", "100", "--json")
    assert ping.returncode == 0, ping.stderr
    assert json.loads(ping.stdout)["clock"]["converged"]
