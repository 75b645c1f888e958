"""``rig mcu``: bring-up of a sync MCU, real or simulated."""

from __future__ import annotations

import json
import sys

import click

from rig.cli.options import PORT_OPTION, TIMEOUT_OPTION, FullHelpGroup, json_option


@click.group(cls=FullHelpGroup)
def mcu() -> None:
    """Bring-up of a sync MCU, real or simulated: versions, capabilities, clock."""


def _open(port: str, timeout_s: float):
    from firmware_protocol.errors import ProtocolError
    from firmware_protocol.link import open_link

    try:
        return open_link(port, command_timeout_s=timeout_s)
    except ProtocolError as error:
        raise click.ClickException(str(error)) from None


@mcu.command("info")
@PORT_OPTION
@TIMEOUT_OPTION
@json_option()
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
@json_option()
def mcu_ping(port: str, count: int, interval_s: float, timeout_s: float, as_json: bool) -> None:
    """Ping the MCU COUNT times: round-trip statistics and the fitted clock model.

    Exits with status 1 if any ping was lost for good (not answered after retries).
    """
    import time

    from firmware_protocol.clock import ClockModel
    from firmware_protocol.errors import McuResetError, ProtocolError

    link = _open(port, timeout_s)
    clock = ClockModel(link.info.capabilities.tick_hz)
    rtts, lost, error_text = [], 0, ""
    try:
        for i in range(count):
            try:
                sample = link.ping()
            except ProtocolError as error:
                lost += 1
                error_text = str(error)
                if isinstance(error, McuResetError):
                    _handshake_again(link)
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
            f"+- {estimate.drift_uncertainty_ppm:.2f} ppm, uncertainty "
            f"{estimate.uncertainty_us:.1f} us ({estimate.reason})"
        )
        if error_text:
            click.echo(f"last error: {error_text}", err=True)
    if lost:
        sys.exit(1)


def _handshake_again(link) -> None:
    """Handshake after an MCU reset; ClickException if the MCU does not answer it."""
    from firmware_protocol.errors import ProtocolError

    try:
        link.handshake()
    except ProtocolError as error:
        raise click.ClickException(f"the MCU reset and then: {error}") from None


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


@mcu.command("selftest")
@PORT_OPTION
@click.option(
    "--rs-input", type=click.IntRange(0), default=0, show_default=True,
    help="Strobe input the RS trigger output is wired back to.",
)  # fmt: skip
@click.option(
    "--gs-input", type=click.IntRange(0), default=1, show_default=True,
    help="Strobe input the GS trigger output is wired back to.",
)  # fmt: skip
@click.option(
    "--period-us", type=click.FloatRange(100), default=10_000.0, show_default=True,
    help="RS trigger period.",
)  # fmt: skip
@click.option(
    "--gs-offset-us", type=float, default=2_500.0, show_default=True,
    help="Commanded GS offset from each RS edge.",
)  # fmt: skip
@click.option(
    "--duration-s", type=click.FloatRange(0.1), default=2.0, show_default=True,
    help="How long the outputs run.",
)  # fmt: skip
@TIMEOUT_OPTION
@json_option()
def mcu_selftest(
    port: str,
    rs_input: int,
    gs_input: int,
    period_us: float,
    gs_offset_us: float,
    duration_s: float,
    timeout_s: float,
    as_json: bool,
) -> None:
    """Loopback self-test: trigger outputs wired into the strobe inputs (hardware, opt-in).

    Runs an RS + GS schedule, pairs every trigger edge with the edge its strobe input
    captured, and prints the capture delay and jitter and the accuracy of the measured
    GS-minus-RS offset. Exits 1 if no edge came back (check the wiring).
    """
    import time

    from firmware_protocol.link import EventRecord
    from firmware_protocol.messages import (
        Arm,
        Channel,
        GsMode,
        SetSchedule,
        Start,
        Stop,
        StrobeEdge,
        TriggerEdge,
    )
    from firmware_protocol.selftest import analyse_loopback

    link = _open(port, timeout_s)
    try:
        tick_hz = link.info.capabilities.tick_hz
        period = round(period_us * tick_hz / 1e6)
        pulse = max(link.info.capabilities.min_pulse_ticks, round(100 * tick_hz / 1e6))
        offsets = (round(gs_offset_us * tick_hz / 1e6),)
        link.request(Stop())  # a host before may have left a run going (or an RS train)
        link.request(SetSchedule(period, pulse, pulse, 0, GsMode.PER_FRAME, 1, 0, 0, offsets, ()))
        link.request(Arm())
        link.request(Start(0))
        time.sleep(duration_s)
        link.request(Stop())
        events = []
        while (item := link.get_event(0.3)) is not None:
            if isinstance(item, EventRecord):
                events.append(item.message)
    finally:
        link.close()
    triggers = [m for m in events if isinstance(m, TriggerEdge)]
    strobes = [m for m in events if isinstance(m, StrobeEdge)]
    wiring = {Channel.RS: rs_input, Channel.GS: gs_input}
    try:
        report = analyse_loopback(triggers, strobes, wiring, tick_hz, offsets)
    except ValueError as error:
        click.echo(str(error), err=True)
        sys.exit(1)
    if as_json:
        click.echo(json.dumps(report.as_dict()))
        return
    click.echo(f"edges paired: {report.edges_paired} ({report.edges_unpaired} unpaired)")
    click.echo(
        f"capture delay: median {report.capture_delay_median_us:.3f} us, jitter "
        f"{report.capture_jitter_us:.3f} us rms, {report.capture_delay_p2p_us:.3f} us p-p"
    )
    click.echo(
        f"GS-RS offset error: median {report.offset_error_median_us:.3f} us, "
        f"max {report.offset_error_max_us:.3f} us over {report.frames_with_offset} frames"
    )
