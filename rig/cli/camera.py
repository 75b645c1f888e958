"""``rig camera``: the cameras' exposure and gain, shown and changed live through the daemon."""

from __future__ import annotations

import json
import math

import click

from rig.cli.options import (
    BadInput,
    FullHelpGroup,
    call_daemon,
    config_option,
    json_option,
    socket_option,
)
from rig.daemon import commands as cmd

SETTING_KEYS = ("rs.exposure_us", "rs.iso_gain", "gs.exposure_us", "gs.iso_gain")


@click.group("camera", cls=FullHelpGroup)
def camera() -> None:
    """Show and change the cameras' exposure and gain on the running rig."""


@camera.command("show")
@socket_option()
@json_option()
def show(socket_path: str | None, as_json: bool) -> None:
    """The exposure and gain each camera runs with now."""
    cameras = call_daemon(socket_path, "status")["cameras"]
    settings = {
        name: {"exposure_us": cam["exposure_us"], "iso_gain": cam["iso_gain"]}
        for name, cam in cameras.items()
    }
    if as_json:
        click.echo(json.dumps(settings))
        return
    for name, values in settings.items():
        click.echo(
            f"{name}: exposure {values['exposure_us']:g} us, iso_gain {values['iso_gain']:g}"
        )


def parse_settings(items: tuple[str, ...]) -> dict[str, float]:
    """``rs.exposure_us=1500`` items as camera_set arguments; BadInput naming a bad item."""
    arguments: dict[str, float] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in SETTING_KEYS:
            raise BadInput(f"{item!r}: give KEY=VALUE with KEY one of {', '.join(SETTING_KEYS)}")
        try:
            value = float(text)
        except ValueError:
            raise BadInput(f"{item!r}: {text!r} is not a number") from None
        if not math.isfinite(value):
            raise BadInput(f"{item!r}: the value must be a finite number")
        arguments[key.replace(".", "_")] = value
    return arguments


@camera.command("set")
@click.argument("settings", nargs=-1, required=True, metavar="KEY=VALUE...")
@click.option(
    "--save",
    is_flag=True,
    help="Also write the values into the config file (--config or $RIG_CONFIG), comments "
    "kept, so the next daemon starts with them.",
)
@config_option(help="The config file --save writes (the daemon's own); default $RIG_CONFIG.")
@socket_option()
@json_option()
def set_(
    settings: tuple[str, ...],
    save: bool,
    config_path: str | None,
    socket_path: str | None,
    as_json: bool,
) -> None:
    """Change exposure and gain live, e.g. rig camera set rs.exposure_us=1500 gs.iso_gain=200.

    KEY is rs.exposure_us, rs.iso_gain, gs.exposure_us or gs.iso_gain. The daemon applies
    them from the next frame on, after checking them against the config's limits, the
    sensors and the anchor plans (an exposure the capture's anchors cannot be planned with
    is refused with the reason, and nothing changes). Refused while a session records.
    Watch the effect in `rig preview --align`: each camera's histogram and clipped shares.
    """
    from rig.config_file import save_camera_settings
    from strictdata import ConfigError

    arguments = parse_settings(settings)
    if save and not config_path:
        raise click.UsageError(
            "--save needs the config file: give --config FILE or set $RIG_CONFIG"
        )
    reply = call_daemon(socket_path, "camera_set", **arguments)
    applied = reply["cameras"]
    saved = None
    if save:
        try:
            save_camera_settings(config_path, cmd.CameraSet(**arguments).settings())
        except (ConfigError, OSError) as error:
            raise BadInput(f"applied, but not saved to {config_path}: {error}") from None
        saved = config_path
    if as_json:
        click.echo(json.dumps({"cameras": applied, "saved": saved}))
        return
    for name, values in applied.items():
        click.echo(
            f"{name}: exposure {values['exposure_us']:g} us, iso_gain {values['iso_gain']:g}"
        )
    if saved:
        click.echo(f"saved to {saved}")
    else:
        click.echo("live only: rig camera set ... --save writes them into the config file")
