"""``rig sim``: the simulated rig (MCU on a pty, truth, calibration, offline pairs)."""

from __future__ import annotations

import json
import signal
import sys
import threading

import click

from rig.cli.options import (
    SET_OPTION,
    FullHelpGroup,
    anchor_fractions,
    call_daemon,
    config_option,
    json_option,
    load_config,
    socket_option,
)


@click.group(cls=FullHelpGroup)
def sim() -> None:
    """The simulated rig: devices that behave like the real ones, for tests and demos."""


@sim.command("mcu")
@click.option(
    "--corrupt-rate",
    type=click.FloatRange(0, 1),
    default=0.0,
    show_default=True,
    help="Fraction of bytes altered on the simulated USB link, each direction.",
)
@click.option(
    "--drop-rate",
    type=click.FloatRange(0, 1),
    default=0.0,
    show_default=True,
    help="Fraction of bytes lost on the link, each direction.",
)
@click.option(
    "--drift-ppm",
    type=float,
    default=0.0,
    show_default=True,
    help="Device clock drift against the host clock, parts per million.",
)
@click.option(
    "--offset-us",
    type=float,
    default=1_000_000.0,
    show_default=True,
    help="Device minus host clock at start, microseconds.",
)
@click.option(
    "--latency-us",
    type=click.FloatRange(0),
    default=150.0,
    show_default=True,
    help="One-way USB latency, microseconds.",
)
@click.option(
    "--jitter-us",
    type=click.FloatRange(0),
    default=50.0,
    show_default=True,
    help="Uniform one-way jitter added to the latency, microseconds.",
)
@click.option(
    "--reset-after-s",
    type=click.FloatRange(0),
    default=None,
    help="Reset the MCU (new boot id, state lost) after this many seconds.",
)
@click.option(
    "--stall-after-s",
    type=click.FloatRange(0),
    default=None,
    help="Hang the firmware after this many seconds ...",
)
@click.option(
    "--stall-s", type=click.FloatRange(0), default=1.0, show_default=True, help="... for this long."
)
@click.option(
    "--protocol-version",
    type=int,
    default=None,
    help="Announce another protocol version (to test the host's refusal).",
)
@click.option(
    "--engine",
    type=click.Choice(["cpython", "micropython"]),
    default="cpython",
    show_default=True,
    help="Run the firmware core in-process, or in the MicroPython VM (make micropython-vm).",
)
@click.option(
    "--tick-hz",
    type=click.IntRange(1_000_000),
    default=10_000_000,
    show_default=True,
    help="Device tick rate (whole MHz); the board's is 125000000.",
)
@click.option(
    "--loopback",
    multiple=True,
    metavar="LINE=INPUT",
    help="Wire trigger line rs/gs/led to strobe input INPUT (e.g. gs=1); repeatable.",
)
@click.option("--seed", type=int, default=None, help="Random seed for faults and boot ids.")
def sim_mcu(
    corrupt_rate,
    drop_rate,
    drift_ppm,
    offset_us,
    latency_us,
    jitter_us,
    reset_after_s,
    stall_after_s,
    stall_s,
    protocol_version,
    engine,
    tick_hz,
    loopback,
    seed,
) -> None:
    """Run a simulated sync MCU on a pseudo-terminal until SIGINT/SIGTERM.

    The first line of standard output is `port: /dev/pts/N`; open it with any rig
    command (`rig mcu info --port /dev/pts/N`). SIGUSR1 resets the simulated MCU.
    """
    from rig.backends.sim.mcu import SimMcu, SimMcuConfig
    from rig.backends.sim.mcu_core import EngineUnavailableError

    try:
        wiring = {line: int(index) for line, index in (w.split("=", 1) for w in loopback)}
    except ValueError:
        raise click.BadParameter("use LINE=INPUT, e.g. gs=1", param_hint="--loopback") from None
    try:
        config = SimMcuConfig(
            engine=engine,
            tick_hz=tick_hz,
            strobe_loopback=wiring,
            corrupt_rate=corrupt_rate,
            drop_rate=drop_rate,
            drift_ppm=drift_ppm,
            clock_offset_us=offset_us,
            usb_latency_us=latency_us,
            usb_jitter_us=jitter_us,
            reset_after_s=reset_after_s,
            stall_after_s=stall_after_s,
            stall_s=stall_s,
            seed=seed,
        )
    except ValueError as error:
        raise click.UsageError(str(error)) from None
    if protocol_version is not None:
        config.protocol_version = protocol_version
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        mcu = SimMcu(config).start()
    except EngineUnavailableError as error:
        raise click.ClickException(str(error)) from None
    try:
        signal.signal(signal.SIGUSR1, lambda *_: mcu.reset())
        click.echo(f"port: {mcu.port}")
        sys.stdout.flush()
        while not stop.wait(0.2):
            pass
        truth = mcu.truth
        click.echo(
            f"stopped: {sum(truth.applied.values())} commands applied, "
            f"{truth.duplicates} duplicates answered from cache, "
            f"{truth.events_sent} events sent, {truth.resets} resets",
            err=True,
        )
    finally:
        mcu.stop()


@sim.command("truth")
@config_option()
@SET_OPTION
@json_option()
def sim_truth(config_path: str | None, overrides: tuple[str, ...], as_json: bool) -> None:
    """Print the simulator's physical truth: timing, optics, homography, motion, MCU clock.

    Only tests, benchmarks and people look at this; the daemon never does.
    """
    import json

    from rig.backends.sim.rig import SimRigConfig, truth_dict

    config = load_config(config_path, overrides)
    truth = truth_dict(SimRigConfig.from_dict(config.sim))
    if as_json:
        click.echo(json.dumps(truth))
        return
    for section, values in truth.items():
        if isinstance(values, dict):
            click.echo(f"[{section}]")
            for key, value in values.items():
                click.echo(f"  {key} = {value}")
        else:
            click.echo(f"{section} = {values}")


@sim.command("calibration")
@config_option()
@SET_OPTION
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Write the calibration to this file instead of the calibration store.",
)
@click.option("--force", is_flag=True, help="With --out: replace an existing file.")
def sim_calibration(
    config_path: str | None, overrides: tuple[str, ...], out_path: str | None, force: bool
) -> None:
    """Write the calibration the simulator's truth implies (stands in for `rig calibrate`).

    Without --out it is saved in the calibration store (the directory of the config's
    rig.calibration) and put in force when rig.calibration is the store's current.json.
    """
    import datetime
    from dataclasses import replace
    from pathlib import Path

    from calibration.store import CURRENT_NAME, CalibrationStore
    from rig import __version__
    from rig.backends.sim.rig import SimRigConfig, truth_calibration

    config = load_config(config_path, overrides)
    calibration = truth_calibration(SimRigConfig.from_dict(config.sim), __version__)
    if out_path is not None:
        path = Path(out_path)
        if path.exists():
            if not force:
                raise click.ClickException(f"{path} exists; pass --force to replace it")
            path.unlink()
        path.parent.mkdir(parents=True, exist_ok=True)
        calibration.save(path)
        click.echo(f"calibration: {path} ({calibration.calibration_id})")
        return
    target = config.calibration_path
    if target.name != CURRENT_NAME:
        raise click.ClickException(
            f"rig.calibration is {target}, not a store's {CURRENT_NAME}: give --out FILE"
        )
    store = CalibrationStore(target.parent, target)
    now = datetime.datetime.now(datetime.UTC)
    calibration = replace(calibration, calibration_id=store.new_id("sim-truth", now))
    path = store.save(calibration)
    store.use(calibration.calibration_id)
    click.echo(f"calibration: {path} ({calibration.calibration_id}, in force)")


@sim.command("render")
@config_option()
@SET_OPTION
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    required=True,
    help="Directory for the pairs and pairs.jsonl (created).",
)
@click.option(
    "--anchors",
    default="0,0.25,0.5",
    show_default=True,
    help="Anchor fractions on the output image, cycled pair by pair.",
)
@click.option(
    "--pairs",
    "n_pairs",
    type=click.IntRange(1),
    default=30,
    show_default=True,
    help="Number of pairs to render.",
)
def sim_render(
    config_path: str | None, overrides: tuple[str, ...], out_dir: str, anchors: str, n_pairs: int
) -> None:
    """Render a synthetic RS/GS dataset with exact ground-truth metadata, offline.

    Each pair is registered (GS onto RS, pixel-aligned) and carries the anchor row the
    timing implies; pairs.jsonl has one record per pair in the daemon's record shape.
    """
    from pathlib import Path

    from tqdm import tqdm

    from rig.backends.sim.dataset import render_dataset

    config = load_config(config_path, overrides)
    fractions = anchor_fractions(anchors)
    with tqdm(total=n_pairs, unit="pair", desc="rendering", disable=None) as bar:
        try:
            jsonl = render_dataset(config, Path(out_dir), fractions, n_pairs, bar.update)
        except ValueError as error:
            raise click.ClickException(str(error)) from None
    click.echo(f"pairs: {jsonl}")


@sim.command("scene")
@click.argument("name", type=click.Choice(["board", "led", "room"]))
@socket_option("Control socket of the daemon (as for rig status).")
@json_option()
def sim_scene(name: str, socket_path: str | None, as_json: bool) -> None:
    """Switch what the simulated cameras of the running daemon see.

    board: a ChArUco board (11x8 squares of 20 mm, 15 mm DICT_5X5_250 markers) held
    still in poses covering the image corners and tilts, at two distances; led: an LED
    diffuser panel filling both views, the rig still; room: the default scene and motion.
    """
    reply = call_daemon(socket_path, "sim_scene", scene=name)
    if as_json:
        click.echo(json.dumps(reply))
        return
    click.echo(f"scene: {reply['scene']} ({reply['description']})")
