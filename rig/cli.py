"""The ``rig`` command line. Heavy modules are imported inside commands, so that
``rig --help`` and ``rig mcu ping`` start in a fraction of a second."""

from __future__ import annotations

import json
import signal
import sys
import threading

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="rsgs-rig")
def main() -> None:
    """Capture-rig controller for collocated rolling-shutter / global-shutter cameras.

    The rig's sync MCU triggers both cameras; the delay between the RS and the GS
    trigger selects the anchor row. Start with `rig mcu info --port PORT` to check the
    MCU, or `rig sim mcu` for a simulated one.
    """


# -- rig sim ---------------------------------------------------------------------------


@main.group()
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
    seed,
) -> None:
    """Run a simulated sync MCU on a pseudo-terminal until SIGINT/SIGTERM.

    The first line of standard output is `port: /dev/pts/N`; open it with any rig
    command (`rig mcu info --port /dev/pts/N`). SIGUSR1 resets the simulated MCU.
    """
    from rig.sim.mcu import SimMcu, SimMcuConfig

    config = SimMcuConfig(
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
    if protocol_version is not None:
        config.protocol_version = protocol_version
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with SimMcu(config) as mcu:
        signal.signal(signal.SIGUSR1, lambda *_: mcu.reset())
        click.echo(f"port: {mcu.port}")
        sys.stdout.flush()
        while not stop.wait(0.2):
            pass
        truth = mcu.truth
        click.echo(
            f"stopped: {sum(truth.applied.values())} commands applied, "
            f"{truth.duplicates} duplicates answered from cache, "
            f"{len(truth.events_emitted)} events sent, {truth.resets} resets",
            err=True,
        )


# -- rig mcu ---------------------------------------------------------------------------

PORT_OPTION = click.option(
    "--port",
    required=True,
    help="Serial port or pyserial URL of the sync MCU "
    "(/dev/ttyACM0, /dev/pts/N, socket://host:port).",
)
JSON_OPTION = click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
TIMEOUT_OPTION = click.option(
    "--timeout-s",
    type=click.FloatRange(0.01),
    default=2.0,
    show_default=True,
    help="Give up on a command after this long (retransmitting).",
)


@main.group()
def mcu() -> None:
    """Bring-up of a sync MCU, real or simulated: versions, capabilities, clock."""


def _open(port: str, timeout_s: float):
    from firmware_protocol.errors import LinkError
    from firmware_protocol.link import open_link

    try:
        return open_link(port, command_timeout_s=timeout_s)
    except LinkError as error:
        raise click.ClickException(str(error)) from None


@mcu.command("info")
@PORT_OPTION
@TIMEOUT_OPTION
@JSON_OPTION
def mcu_info(port: str, timeout_s: float, as_json: bool) -> None:
    """Handshake with the MCU and print its versions, capabilities and boot id."""
    link = _open(port, timeout_s)
    try:
        info = link.info.as_dict()
    finally:
        link.close()
    if as_json:
        click.echo(json.dumps(info))
        return
    click.echo(f"port:              {info['port']}")
    click.echo(f"protocol version:  {info['protocol_version']}")
    click.echo(f"firmware version:  {info['firmware_version']}")
    click.echo(f"boot id:           {info['boot_id']}")
    for key, value in info["capabilities"].items():
        click.echo(f"{key + ':':<19}{value}")


@mcu.command("ping")
@PORT_OPTION
@click.option(
    "--count", type=click.IntRange(1), default=20, show_default=True, help="Number of pings."
)
@click.option(
    "--interval-s",
    type=click.FloatRange(0),
    default=0.05,
    show_default=True,
    help="Pause between pings, seconds.",
)
@TIMEOUT_OPTION
@JSON_OPTION
def mcu_ping(port: str, count: int, interval_s: float, timeout_s: float, as_json: bool) -> None:
    """Ping the MCU COUNT times: round-trip statistics and the fitted clock model.

    Exits with status 1 if any ping was lost for good (not answered after retries).
    """
    import time

    from firmware_protocol.clock import ClockModel
    from firmware_protocol.errors import LinkError, McuResetError

    link = _open(port, timeout_s)
    clock = ClockModel(link.info.capabilities.tick_hz)
    rtts, lost, error_text = [], 0, ""
    try:
        for i in range(count):
            try:
                sample = link.ping()
            except LinkError as error:
                lost += 1
                error_text = str(error)
                if isinstance(error, McuResetError):
                    link.handshake()
                    clock.reset()
                continue
            rtts.append(sample.rtt_us)
            clock.add_sample(sample.host_send_ns, sample.host_recv_ns, sample.device_ticks)
            if i + 1 < count:
                time.sleep(interval_s)
        stats = link.stats
    finally:
        link.close()
    estimate = clock.estimate()
    result = {
        "port": port,
        "sent": count,
        "answered": len(rtts),
        "lost": lost,
        "retransmits": stats.retransmits,
        "frames_bad": stats.frames_bad,
        "rtt_us": _summary(rtts),
        "clock": estimate.as_dict(),
    }
    if error_text:
        result["last_error"] = error_text
    if as_json:
        click.echo(json.dumps(result))
    else:
        r = result["rtt_us"]
        click.echo(
            f"{len(rtts)}/{count} answered, {lost} lost, {stats.retransmits} retransmits, "
            f"{stats.frames_bad} bad frames"
        )
        if rtts:
            click.echo(
                f"rtt us: min {r['min']:.0f}  median {r['median']:.0f}  "
                f"p95 {r['p95']:.0f}  max {r['max']:.0f}"
            )
        click.echo(
            f"clock: offset {estimate.offset_us:.1f} us, drift {estimate.drift_ppm:.2f} "
            f"ppm, uncertainty {estimate.uncertainty_us:.1f} us ({estimate.reason})"
        )
        if error_text:
            click.echo(f"last error: {error_text}", err=True)
    if lost:
        sys.exit(1)


def _summary(values: list[float]) -> dict:
    if not values:
        return {}
    ordered = sorted(values)
    n = len(ordered)
    return {
        "min": ordered[0],
        "median": ordered[n // 2],
        "p95": ordered[min(n - 1, int(0.95 * n))],
        "max": ordered[-1],
    }


if __name__ == "__main__":
    main()
