"""Options shared by two or more ``rig`` commands, and the helpers every command uses.

Each option is defined here once; where commands word the help differently, the option
is a function taking that help. The helpers load the rig config and call the daemon,
turning their errors into ClickExceptions. Nothing heavy is imported at module level.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import click

from rig.daemon import commands as cmd

JSON_HELP = "Print one JSON object."
SOCKET_HELP = (
    "Control socket of the daemon (default: $XDG_RUNTIME_DIR/rig/rig.sock, "
    "else /tmp/rig-$UID/rig.sock)."
)
CONFIG_ENV = "RIG_CONFIG"  # the config file every command takes when --config is not given
CONFIG_HELP = (
    "Rig config file (e.g. configs/sim.toml); default: $RIG_CONFIG, else built-in simulator "
    "defaults."
)


class BadInput(click.ClickException):
    """Input the user must fix (a config or calibration file, a session, manifest, image or
    name that cannot be used as given): exit status 2, as for usage errors."""

    exit_code = 2


def config_option(required: bool = False, help: str = CONFIG_HELP):
    """``--config FILE`` (as ``config_path``): the rig config file."""
    return click.option(
        "--config",
        "config_path",
        type=click.Path(dir_okay=False),
        required=required,
        default=None,
        envvar=CONFIG_ENV,
        help=help,
    )


def socket_option(help: str = SOCKET_HELP):
    """``--socket PATH`` (as ``socket_path``): the daemon's control socket."""
    return click.option(
        "--socket", "socket_path", type=click.Path(dir_okay=False), default=None, help=help
    )


def json_option(help: str = JSON_HELP):
    """``--json`` (as ``as_json``): machine-readable output."""
    return click.option("--json", "as_json", is_flag=True, help=help)


SET_OPTION = click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a config key, e.g. --set sim.rs.line_time_us=18.7 (repeatable).",
)
DATA_ROOT_OPTION = click.option(
    "--data-root",
    type=click.Path(file_okay=False),
    default=None,
    help="Where sessions live, to find a session by id (default: from --config).",
)
SESSION_IDS_ROOT_OPTION = click.option(
    "--data-root",
    type=click.Path(file_okay=False),
    default=None,
    help="Where session ids (instead of directories) are looked up.",
)


def workers_option(help: str):
    """``--workers N`` (at least 1; None: one per CPU) for commands that measure pairs."""
    return click.option("--workers", type=click.IntRange(1), default=None, help=help)


STORE_OPTION = click.option(
    "--store",
    "store_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Calibration store directory (default: the directory of the config's rig.calibration).",
)
REPORT_OPTION = click.option(
    "--report",
    "report_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Report directory (default: STORE/reports/ID).",
)
LIVE_OPTION = click.option(
    "--live",
    "live_views",
    type=click.IntRange(cmd.MIN_VIEWS),
    default=None,
    help="Capture N still board views on the rig through the running daemon instead of "
    "reading folders (hold the board still in each pose, then move it).",
)
LIVE_TIMEOUT_OPTION = click.option(
    "--live-timeout-s",
    type=click.FloatRange(cmd.MIN_CAPTURE_TIMEOUT_S),
    default=120.0,
    show_default=True,
    help="With --live: give up when the views are not all captured by then.",
)
PORT_OPTION = click.option(
    "--port",
    required=True,
    help="Serial port or pyserial URL of the sync MCU "
    "(/dev/ttyACM0, /dev/pts/N, socket://host:port).",
)
TIMEOUT_OPTION = click.option(
    "--timeout-s",
    type=click.FloatRange(0.01),
    default=2.0,
    show_default=True,
    help="Give up on a command after this long (retransmitting).",
)


class FullHelpGroup(click.Group):
    """A command group whose --help gives each command's whole first sentence, wrapped
    (click cuts it at about 45 characters with "...")."""

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """The Commands section: every visible command and its first sentence."""
        rows = []
        for name in self.list_commands(ctx):
            command = self.get_command(ctx, name)
            if command is not None and not command.hidden:
                rows.append((name, command.get_short_help_str(limit=1_000)))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


BOARD_OPTIONS = (
    click.option(
        "--board",
        "board_file",
        type=click.Path(dir_okay=False),
        default=None,
        help="Board file (JSON/TOML: squares, square_mm, marker_mm, dictionary); "
        "replaces the --board-* options.",
    ),
    click.option(
        "--board-squares", default="11x8", show_default=True, help="Squares, COLUMNSxROWS."
    ),
    click.option(
        "--square-mm", type=float, default=20.0, show_default=True, help="Square side, mm."
    ),
    click.option(
        "--marker-mm", type=float, default=15.0, show_default=True, help="Marker side, mm."
    ),
    click.option(
        "--dictionary", default="DICT_5X5_250", show_default=True, help="ArUco dictionary."
    ),
    click.option(
        "--legacy-pattern",
        is_flag=True,
        help="Board made by OpenCV < 4.6 or calib.io (matters for an even row count).",
    ),
)


def board_options(command):
    """The ChArUco board options (``--board`` or the ``--board-*`` figures), in this order."""
    for option in reversed(BOARD_OPTIONS):
        command = option(command)
    return command


@contextmanager
def session_errors(*refusals: type[Exception]) -> Iterator[None]:
    """Errors of reading sessions as one-line messages: bad input (a session, manifest, file
    or name that cannot be used) exits 2; a session being recorded, an I/O error or one of
    ``refusals`` (the command's own: an existing export...) exits 1."""
    from capture_sessions.names import BadNameError, printable
    from capture_sessions.paths import SessionFileError
    from capture_sessions.store import SessionFormatError, SessionInUseError, SessionNotFoundError

    try:
        yield
    except (SessionNotFoundError, SessionFormatError, SessionFileError, BadNameError) as error:
        raise BadInput(printable(str(error))) from None
    except (SessionInUseError, OSError, *refusals) as error:
        raise click.ClickException(printable(str(error))) from None


def load_config(config_path: str | None, overrides: tuple[str, ...]):
    """The rig config from a file or the defaults, with overrides; BadInput on errors."""
    from rig.config_file import load_rig_config, rig_config_from_dict
    from strictdata import ConfigError, apply_overrides

    try:
        if config_path is None:
            return rig_config_from_dict(apply_overrides({}, list(overrides)))
        return load_rig_config(config_path, overrides)
    except (ConfigError, ValueError) as error:
        raise BadInput(str(error)) from None


def socket_path_or_default(socket_path: str | None) -> Path:
    """The control socket: ``--socket`` if given, else the default path."""
    from rig.daemon.control import default_socket_path

    return Path(socket_path) if socket_path else default_socket_path()


def call_daemon(
    socket_path: str | None, command: str, *, timeout_s: float = 30.0, **args: Any
) -> dict:
    """Send ``command`` to the daemon and return its reply; ClickException on errors.

    The request is checked first as the daemon checks it (:func:`cmd.parse_request`): a
    bad one is a UsageError with the daemon's message, with or without a daemon.
    """
    from rig.daemon.control import ControlError, request

    try:
        cmd.parse_request(command, args)
    except ValueError as error:
        raise click.UsageError(str(error)) from None
    try:
        return request(socket_path_or_default(socket_path), command, timeout_s, **args)
    except ControlError as error:
        raise click.ClickException(str(error)) from None


def anchor_fractions(text: str) -> tuple[float, ...]:
    """The fractions of an ``--anchors`` value; ClickException naming a bad item."""
    from capture_sessions.anchors import parse_anchor_fractions

    try:
        return parse_anchor_fractions(text, what="--anchors")
    except ValueError as error:
        raise click.ClickException(str(error)) from None
