"""``rig firmware install``: the board probe, refusals, the mpremote commands, the handshake.

A fake ``mpremote`` on PATH stands in for the board (it answers the probe and logs
every call); the handshake goes to a simulated MCU. The real board is a hardware test.
"""

from __future__ import annotations

import ast
import os
import shlex
import stat
from pathlib import Path

import click
import pytest

from firmware_protocol.pio_trace import FIRMWARE_DIR
from rig.cli.firmware import (
    BOARD_PROBE,
    SUPPORTED_CHIP,
    check_board,
    install_commands,
    parse_board_probe,
)
from rig.testing.cli import rig_sim_mcu, run_rig

PICO = "Raspberry Pi Pico with RP2040"
PICO_PROBE = f"rp2\n3.4.0; MicroPython v1.24.1 on 2024-11-29\n{PICO}\n"


def test_probe_output_gives_platform_version_and_machine() -> None:
    assert parse_board_probe(PICO_PROBE) == ("rp2", (1, 24, 1), PICO)
    assert parse_board_probe(f"rp2\n3.4.0; MicroPython v1.22 on 2024-02-22\n{PICO}\n") == (
        "rp2",
        (1, 22, 0),
        PICO,
    )
    with pytest.raises(click.ClickException, match="did not answer like MicroPython"):
        parse_board_probe("Traceback (most recent call last):\n")


def test_old_micropython_and_other_boards_are_refused() -> None:
    check_board("rp2", (1, 22, 0), PICO)
    with pytest.raises(click.ClickException, match=r"v1\.20\.0; the firmware needs v1\.22\.0"):
        check_board("rp2", (1, 20, 0), PICO)
    with pytest.raises(click.ClickException, match="not 'rp2'"):
        check_board("esp32", (1, 24, 1), "ESP32 module with ESP32")
    with pytest.raises(click.ClickException, match="RP2350"):
        check_board("rp2", (1, 24, 1), "Raspberry Pi Pico 2 with RP2350")


def test_the_install_check_names_the_chip_the_firmware_accepts() -> None:
    source = (FIRMWARE_DIR / "hal_rp2.py").read_text()
    (value,) = [
        node.value.value
        for node in ast.parse(source).body
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "SUPPORTED_CHIP"
    ]
    assert value == SUPPORTED_CHIP


def test_install_copies_main_py_and_resets() -> None:
    files = [Path("/b/device.mpy"), Path("/b/main.py")]
    assert install_commands(["mpremote"], "/dev/ttyACM0", files) == [
        ["mpremote", "connect", "/dev/ttyACM0", "fs", "cp", "/b/device.mpy", "/b/main.py", ":"],
        ["mpremote", "connect", "/dev/ttyACM0", "reset"],
    ]


def test_dry_run_prints_probe_copy_and_reset(tmp_path: Path) -> None:
    result = run_rig(
        "firmware", "install", "--port", "/dev/ttyACM0", "--dry-run", "--build-dir", str(tmp_path)
    )
    assert result.returncode == 0, result.stderr
    lines = [shlex.split(line) for line in result.stdout.splitlines()]
    assert lines[0] == ["mpremote", "connect", "/dev/ttyACM0", "exec", BOARD_PROBE]
    assert lines[1][:5] == ["mpremote", "connect", "/dev/ttyACM0", "fs", "cp"]
    copied = {Path(p).name for p in lines[1][5:-1]}
    assert "main.py" in copied and "device.mpy" in copied and "hal_rp2.mpy" in copied
    assert copied == {p.name for p in tmp_path.iterdir()}
    assert lines[2] == ["mpremote", "connect", "/dev/ttyACM0", "reset"]


def _fake_mpremote(tmp_path: Path, probe_answer: str) -> tuple[dict, Path]:
    """An ``mpremote`` that answers the probe and logs its arguments; the env using it."""
    log = tmp_path / "mpremote.log"
    script = tmp_path / "bin" / "mpremote"
    script.parent.mkdir()
    script.write_text(
        f'#!/bin/sh\necho "$@" >> {log}\ncase "$*" in *exec*) printf "%s" "$PROBE_ANSWER";; esac\n'
    )
    script.chmod(script.stat().st_mode | stat.S_IEXEC)
    env = {"PATH": f"{script.parent}{os.pathsep}{os.environ['PATH']}", "PROBE_ANSWER": probe_answer}
    return env, log


def test_install_runs_mpremote_then_confirms_with_a_handshake(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    env, log = _fake_mpremote(tmp_path, PICO_PROBE)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    with rig_sim_mcu() as port:
        result = run_rig("firmware", "install", "--port", port, "--wait-s", "5")
    assert result.returncode == 0, result.stderr
    assert "MicroPython v1.24.1" in result.stdout and "firmware 0.2.0 answers" in result.stdout
    calls = log.read_text().splitlines()
    assert [c.split()[2] for c in calls] == ["exec", "fs", "reset"]
    assert all(c.split()[1] == port for c in calls)


def test_install_refuses_an_old_micropython_before_copying(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    env, log = _fake_mpremote(tmp_path, f"rp2\n3.4.0; MicroPython v1.19.1 on 2022-06-18\n{PICO}\n")
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    result = run_rig("firmware", "install", "--port", "/dev/ttyACM0")
    assert result.returncode != 0 and "needs v1.22.0 or later" in result.stderr
    assert [c.split()[2] for c in log.read_text().splitlines()] == ["exec"]


@pytest.mark.hardware
def test_install_on_a_real_pico() -> None:
    port = os.environ.get("RIG_MCU_PORT")
    if not port:
        pytest.skip("set RIG_MCU_PORT to the Pico's serial port (board at the REPL)")
    result = run_rig("firmware", "install", "--port", port, timeout=300)
    assert result.returncode == 0, result.stderr
    info = run_rig("mcu", "info", "--port", port, "--json")
    assert info.returncode == 0, info.stderr
