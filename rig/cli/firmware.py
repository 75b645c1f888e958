"""``rig firmware``: the RP2040 reference firmware: PIO edge traces, the .mpy build, install."""

import json
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import click

from rig.cli.options import FullHelpGroup

HARDWARE_MODULES = ("main.py",)  # MicroPython runs main.py as source


@click.group(cls=FullHelpGroup)
def firmware() -> None:
    """The RP2040 reference firmware (MicroPython + PIO): edge traces, build."""


def _ticks(us: float, what: str) -> int:
    from firmware_protocol.pio_trace import firmware_module

    per_us = firmware_module("ticks").TICKS_PER_US
    ticks = round(us * per_us)
    if abs(ticks - us * per_us) > 1e-6:
        raise click.BadParameter(f"{what}: {us} us is not a multiple of {1 / per_us} us")
    return ticks


def _offsets(text: str, what: str) -> list[int]:
    if not text.strip():
        return []
    try:
        return [_ticks(float(item), what) for item in text.split(",")]
    except ValueError as error:
        raise click.BadParameter(f"{what}: {text!r} is not a comma-separated list of us") from error


@firmware.command("trace")
@click.option("--period-us", type=float, required=True, help="RS trigger period.")
@click.option("--width-us", type=float, required=True, help="RS pulse width.")
@click.option("--gs-offsets-us", default="", help="GS offsets from the RS edge, e.g. -20,35.")
@click.option("--gs-width-us", type=float, default=1.0, show_default=True, help="GS width.")
@click.option(
    "--gs-mode",
    type=click.Choice(["per-frame", "round-robin"]),
    default="per-frame",
    show_default=True,
    help="Every GS offset on every frame, or one per frame in turn.",
)
@click.option("--led-offset-us", default="", help="LED offset(s) from the RS edge (a sweep).")
@click.option("--led-width-us", type=float, default=1.0, show_default=True, help="LED width.")
@click.option("--duration-us", type=float, required=True, help="Trace this long.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option("--vcd", type=click.Path(dir_okay=False, path_type=Path), help="Write a VCD file.")
def firmware_trace(
    period_us: float,
    width_us: float,
    gs_offsets_us: str,
    gs_width_us: float,
    gs_mode: str,
    led_offset_us: str,
    led_width_us: float,
    duration_us: float,
    as_json: bool,
    vcd: Path | None,
) -> None:
    """Run the firmware's PIO programs in a PIO emulator; print every trigger edge.

    Times are exact PIO cycles at the 125 MHz system clock, from the first RS rising
    edge (GS and LED edges before it are negative). The emulator runs about 50 000
    cycles per second: keep --duration-us to a few ms.
    """
    from firmware_protocol.pio_trace import firmware_module, trace_schedule, write_vcd

    gs = _offsets(gs_offsets_us, "--gs-offsets-us")
    led = _offsets(led_offset_us, "--led-offset-us")
    schedule = {
        "rs_period_ticks": _ticks(period_us, "--period-us"),
        "rs_pulse_ticks": _ticks(width_us, "--width-us"),
        "gs_pulse_ticks": _ticks(gs_width_us, "--gs-width-us") if gs else 0,
        "led_pulse_ticks": _ticks(led_width_us, "--led-width-us") if led else 0,
        "gs_mode": 0 if gs_mode == "per-frame" else 1,
        "gs_count": len(gs),
        "led_count": len(led),
        "reserved": 0,
        "gs_offsets_ticks": gs,
        "led_offsets_ticks": led,
    }
    device = firmware_module("device")
    violation = firmware_module("schedule_rules").validate(
        schedule, device.MIN_PULSE_TICKS, 8, 16, True
    )
    if violation is not None:
        code, index, value, limit = violation
        raise click.ClickException(
            f"the firmware refuses this schedule: NACK code {code}, index {index}, "
            f"value {value} ticks, limit {limit} ticks (ticks of 8 ns)"
        )
    ticks = firmware_module("ticks")
    clock_hz = ticks.SYS_CLOCK_HZ
    per_us = ticks.CYCLES_PER_US
    pulses = trace_schedule(schedule, _ticks(duration_us, "--duration-us") * ticks.CYCLES_PER_TICK)
    if vcd is not None:
        write_vcd(pulses, vcd, clock_hz)
    edges = [
        {
            "line": p.line,
            "rising_cycle": p.rising_cycle,
            "falling_cycle": p.falling_cycle,
            "rising_us": p.rising_cycle / per_us,
            "falling_us": p.falling_cycle / per_us,
        }
        for p in pulses
    ]
    if as_json:
        click.echo(json.dumps({"clock_hz": clock_hz, "edges": edges}))
        return
    click.echo(f"clock {clock_hz} Hz; cycles and us from the first RS rising edge")
    click.echo(
        f"{'line':<5}{'rising_cycle':>14}{'falling_cycle':>15}{'rising_us':>12}{'width_us':>10}"
    )
    for e in edges:
        width = e["falling_us"] - e["rising_us"]
        click.echo(
            f"{e['line']:<5}{e['rising_cycle']:>14}{e['falling_cycle']:>15}"
            f"{e['rising_us']:>12.3f}{width:>10.3f}"
        )


@firmware.command("build")
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Folder for the .mpy files (and main.py) to copy onto the Pico.",
)
def firmware_build(out_dir: Path) -> None:
    """Compile the firmware modules with mpy-cross for the RP2040 (-march=armv6m)."""
    for built in build_firmware(out_dir):
        note = "copied" if built.suffix == ".py" else f"{built.stat().st_size} bytes"
        click.echo(f"{built.name}: {note}")


def build_firmware(out_dir: Path) -> list[Path]:
    """Compile every firmware module to ``out_dir`` (main.py copied); the files written."""
    from firmware_protocol.pio_trace import FIRMWARE_DIR

    try:
        import mpy_cross
    except (ImportError, SystemExit) as error:
        raise click.ClickException(f"mpy-cross is not installed: {error}") from None
    mpy_cross.fix_perms()
    out_dir.mkdir(parents=True, exist_ok=True)
    built = []
    for source in sorted(FIRMWARE_DIR.glob("*.py")):
        if source.name in HARDWARE_MODULES:
            shutil.copy(source, out_dir / source.name)
            built.append(out_dir / source.name)
            continue
        target = out_dir / (source.stem + ".mpy")
        result = subprocess.run(
            [mpy_cross.mpy_cross, "-march=armv6m", "-o", str(target), source.name],
            cwd=FIRMWARE_DIR,
            capture_output=True,
            text=True,
        )
        if result.returncode != 0:
            raise click.ClickException(f"mpy-cross failed on {source.name}:\n{result.stderr}")
        built.append(target)
    return built


MIN_MICROPYTHON = (1, 22, 0)  # rp2.DMA, .mpy version 6
SUPPORTED_CHIP = "RP2040"  # as hal_rp2.SUPPORTED_CHIP, which refuses other chips at boot
BOARD_PROBE = "import os, sys; print(sys.platform); print(sys.version); print(os.uname().machine)"
_VERSION = re.compile(r"MicroPython v(\d+)\.(\d+)(?:\.(\d+))?")


def parse_board_probe(text: str) -> tuple[str, tuple[int, int, int], str]:
    """Platform, MicroPython version and machine (board and chip) from the output of
    BOARD_PROBE on the board."""
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    match = _VERSION.search(text)
    if len(lines) < 3 or match is None:
        raise click.ClickException(
            f"the board did not answer like MicroPython: {text.strip()!r}. Flash the "
            "MicroPython UF2 for the Raspberry Pi Pico first (docs/firmware.md)."
        )
    major, minor, patch = (int(g or 0) for g in match.groups())
    return lines[0], (major, minor, patch), lines[2]


def check_board(platform: str, version: tuple[int, int, int], machine: str) -> None:
    """Refuse a board that is not an RP2040 on a recent enough MicroPython."""
    if platform != "rp2":
        raise click.ClickException(
            f"the board's platform is {platform!r}, not 'rp2': this firmware is for the "
            "RP2040 (Raspberry Pi Pico)."
        )
    if not machine.endswith(SUPPORTED_CHIP):
        raise click.ClickException(
            f"the board is a {machine!r}: this firmware drives the {SUPPORTED_CHIP} only "
            "(the RP2350 of a Pico 2 has another timer and DMA); it would refuse to start."
        )
    if version < MIN_MICROPYTHON:
        have = ".".join(map(str, version))
        need = ".".join(map(str, MIN_MICROPYTHON))
        raise click.ClickException(
            f"the board runs MicroPython v{have}; the firmware needs v{need} or later "
            "(rp2.DMA, .mpy version 6). Flash a current MicroPython UF2 (docs/firmware.md)."
        )


def install_commands(mpremote: list[str], port: str, files: list[Path]) -> list[list[str]]:
    """The mpremote command lines that copy ``files`` to the board and restart it.

    ``main.py`` is among the files: MicroPython runs it at every boot.
    """
    connect = [*mpremote, "connect", port]
    return [
        [*connect, "fs", "cp", *(str(f) for f in files), ":"],
        [*connect, "reset"],
    ]


def _mpremote() -> list[str]:
    found = shutil.which("mpremote")
    if found is None:
        raise click.ClickException("mpremote is not installed: pip install mpremote")
    return [found]


def _run(command: list[str], what: str) -> str:
    result = subprocess.run(command, capture_output=True, text=True, timeout=120)
    if result.returncode != 0:
        raise click.ClickException(
            f"{what} failed ({' '.join(command)}):\n{result.stderr or result.stdout}\n"
            "If the firmware is already running, mpremote cannot interrupt it: put the "
            "safe-mode jumper (GP22 to GND), reset the board, and try again."
        )
    return result.stdout


def _handshake(port: str, wait_s: float) -> dict:
    import time

    from firmware_protocol.errors import LinkError
    from firmware_protocol.link import open_link

    deadline = time.monotonic() + wait_s
    while True:
        try:
            link = open_link(port, command_timeout_s=1.0)
        except LinkError as error:
            if time.monotonic() >= deadline:
                raise click.ClickException(
                    f"installed, but the firmware does not answer: {error}"
                ) from None
            time.sleep(0.5)
            continue
        try:
            return link.info.as_dict()
        finally:
            link.close()


@firmware.command("install")
@click.option("--port", required=True, help="Serial port of the Pico (/dev/ttyACM0).")
@click.option(
    "--dry-run", is_flag=True, help="Build, then print the mpremote commands instead of running."
)
@click.option(
    "--build-dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Keep the compiled firmware here (default: a temporary folder).",
)
@click.option(
    "--wait-s",
    type=click.FloatRange(0),
    default=10.0,
    show_default=True,
    help="How long to wait for the firmware's handshake after the reset.",
)
def firmware_install(port: str, dry_run: bool, build_dir: Path | None, wait_s: float) -> None:
    """Install the firmware on a Pico running MicroPython, to start at every boot.

    Checks the board's platform and MicroPython version (mpremote), compiles the
    firmware (as `rig firmware build`), copies it with main.py, resets the board and
    confirms with a handshake. The board must be at the REPL (docs/firmware.md).
    """
    import tempfile

    mpremote = ["mpremote"] if dry_run else _mpremote()
    probe = [*mpremote, "connect", port, "exec", BOARD_PROBE]
    with tempfile.TemporaryDirectory(prefix="rig-firmware-") as tmp:
        files = build_firmware(build_dir or Path(tmp))
        commands = install_commands(mpremote, port, files)
        if dry_run:
            for command in (probe, *commands):
                click.echo(shlex.join(command))
            return
        platform, version, machine = parse_board_probe(_run(probe, "reading the board's version"))
        check_board(platform, version, machine)
        click.echo(f"board: {machine}, MicroPython v{'.'.join(map(str, version))}")
        for command, what in zip(commands, ("copying the firmware", "resetting"), strict=True):
            _run(command, what)
            click.echo(f"{what}: done")
    info = _handshake(port, wait_s)
    click.echo(
        f"firmware {info['firmware_version']} answers (protocol {info['protocol_version']}, "
        f"boot id {info['boot_id']})"
    )
