"""``rig firmware trace`` and ``rig firmware build`` through the CLI."""

import json
import subprocess

import mpy_cross
import pytest
from click.testing import CliRunner

from firmware_protocol.messages import Channel, GsMode, SetSchedule
from firmware_protocol.pio_trace import FIRMWARE_DIR, firmware_module
from firmware_protocol.schedule import frame_edges
from rig.cli import main

TRACE = [
    "firmware",
    "trace",
    "--period-us",
    "16",
    "--width-us",
    "2",
    "--gs-offsets-us",
    "-4,6.4",
    "--gs-width-us",
    "1.2",
    "--led-offset-us",
    "1,-3",
    "--led-width-us",
    "1.4",
    "--duration-us",
    "48",
]
# the same schedule in ticks (PIO cycles, 8 ns)
SCHEDULE = SetSchedule(2_000, 250, 150, 175, GsMode.PER_FRAME, 2, 2, 0, (-500, 800), (125, -375))
LINE = {Channel.RS: "rs", Channel.GS: "gs", Channel.LED: "led"}


def _invoke(args):
    return CliRunner().invoke(main, args, catch_exceptions=False)


def test_trace_json_has_every_edge_on_its_cycle(tmp_path):
    result = _invoke([*TRACE, "--json", "--vcd", str(tmp_path / "t.vcd")])
    assert result.exit_code == 0, result.output
    trace = json.loads(result.output)
    assert trace["clock_hz"] == 125_000_000
    cycles = firmware_module("ticks").CYCLES_PER_TICK
    expected = sorted(
        (
            LINE[e.channel],
            e.device_time_ticks * cycles,
            (e.device_time_ticks + e.pulse_ticks) * cycles,
        )
        for f in range(4)
        for e in frame_edges(SCHEDULE, 0, f)
        if e.device_time_ticks < 48 * 125
    )
    got = sorted((e["line"], e["rising_cycle"], e["falling_cycle"]) for e in trace["edges"])
    assert got == expected
    for e in trace["edges"]:
        assert e["rising_us"] == pytest.approx(e["rising_cycle"] / 125)
        assert e["falling_us"] == pytest.approx(e["falling_cycle"] / 125)
    vcd = _read_vcd(tmp_path / "t.vcd")
    shift = -min(e["rising_cycle"] for e in trace["edges"]) * 8
    for e in trace["edges"]:
        assert (e["rising_cycle"] * 8 + shift, 1) in vcd[e["line"]]
        assert (e["falling_cycle"] * 8 + shift, 0) in vcd[e["line"]]
    assert sum(len(v) for v in vcd.values()) == 2 * len(trace["edges"]) + 3


def _read_vcd(path):
    codes, changes, now = {}, {}, 0
    for line in path.read_text().splitlines():
        if line.startswith("$var"):
            _, _, _, code, name, _ = line.split()
            codes[code] = name
            changes[name] = []
        elif line.startswith("#"):
            now = int(line[1:])
        elif line[:1] in "01" and line[1:] in codes:
            changes[codes[line[1:]]].append((now, int(line[0])))
    return changes


def test_trace_text_and_help():
    result = _invoke(TRACE)
    assert result.exit_code == 0
    assert "gs" in result.output and "-500" in result.output  # -4 us = -500 cycles
    help_text = _invoke(["firmware", "trace", "--help"]).output
    assert "50 000 cycles per second" in help_text


def test_trace_refuses_what_the_firmware_refuses():
    result = CliRunner().invoke(
        main, ["firmware", "trace", "--period-us", "2", "--width-us", "2", "--duration-us", "10"]
    )
    assert result.exit_code != 0
    assert "NACK code 10" in result.output  # PERIOD_TOO_SHORT
    result = CliRunner().invoke(main, [*TRACE[:4], "--width-us", "1.003", "--duration-us", "10"])
    assert result.exit_code != 0 and "multiple of 0.008 us" in result.output


def test_build_compiles_every_module_for_armv6m(tmp_path):
    result = _invoke(["firmware", "build", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    sources = sorted(p.stem for p in FIRMWARE_DIR.glob("*.py"))
    built = sorted(p.stem for p in tmp_path.iterdir())
    assert built == sources
    assert (tmp_path / "main.py").read_text() == (FIRMWARE_DIR / "main.py").read_text()
    for mpy in tmp_path.glob("*.mpy"):
        # mpy v6, which MicroPython 1.22+ loads; bytecode carries no arch (native code would)
        assert mpy.read_bytes()[:2] == b"M\x06", mpy.name


def test_mpy_cross_compiles_the_generated_asm_pio_programs_and_catches_cpython_only_syntax(
    tmp_path,
):
    programs = firmware_module("pio_programs")
    cases = {name: programs.asm_pio_source(name) for name in programs.PROGRAMS}
    cases["host_only"] = "match 1:\n    case 1:\n        pass\n"
    failed = set()
    for name, source in cases.items():
        path = tmp_path / f"{name}.py"
        path.write_text(source)
        run = subprocess.run(
            [mpy_cross.mpy_cross, "-march=armv6m", str(path)], capture_output=True, text=True
        )
        if run.returncode != 0:
            failed.add(name)
    assert failed == {"host_only"}
