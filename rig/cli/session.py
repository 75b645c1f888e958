"""``rig daemon``, ``rig status`` and ``rig session ...``: running and using the rig.

Clients talk to the daemon over its control socket (``--socket``). ``list``, ``pairs`` and
``verify`` read the session files directly, so they work without a daemon (after a
crash too): give a session directory, or an id with ``--config``/``--data-root``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from urllib.parse import quote

import click

from rig.cli.options import (
    DATA_ROOT_OPTION,
    SET_OPTION,
    BadInput,
    FullHelpGroup,
    anchor_fractions,
    call_daemon,
    config_option,
    json_option,
    load_config,
    session_errors,
    socket_option,
    socket_path_or_default,
)
from rig.daemon import commands as cmd

REPLAY_WEB_PORT = 9091  # the replay's web viewer (rig preview --web takes 9090)


@click.command("daemon")
@config_option(
    required=True,
    help="Rig config file (configs/sim.toml runs the simulated rig); default $RIG_CONFIG.",
)
@SET_OPTION
@socket_option()
def daemon(config_path: str, overrides: tuple[str, ...], socket_path: str | None) -> None:
    """Run the rig daemon in the foreground: owns the MCU and cameras, serves the socket.

    Stop it with Ctrl-C or SIGTERM; a session in progress is ended cleanly first.
    """
    from firmware_protocol.errors import ProtocolError
    from rig.backends.base import CameraError
    from rig.daemon.control import ControlError, prepare_socket_path
    from rig.daemon.daemon import RigDaemon
    from strictdata import ConfigError

    config = load_config(config_path, overrides)
    path = socket_path_or_default(socket_path)
    try:
        prepare_socket_path(path)  # before the devices: a second daemon must not open them
        rig = RigDaemon(config)
    except (ConfigError, OSError, ValueError, CameraError, ProtocolError, ControlError) as error:
        failure = BadInput if isinstance(error, ConfigError) else click.ClickException
        raise failure(f"the rig daemon could not start: {error} (config {config_path})") from None
    info = rig.sync.info

    def ready() -> None:
        click.echo(
            f"rig daemon: {config.rig.name} ({rig.devices.backend}), MCU {info.port} "
            f"boot {info.boot_id:08x}, calibration "
            f"{rig.calibration.calibration_id if rig.calibration else 'none'}"
        )
        missing = rig.status().calibration_missing
        if missing:
            click.echo(f"calibration:  {missing}")
        click.echo(f"socket: {path}")
        sys.stdout.flush()

    try:
        rig.serve(path, on_ready=ready)
    except (ControlError, OSError) as error:  # another daemon took the socket meanwhile
        raise click.ClickException(f"the rig daemon could not serve: {error}") from None
    click.echo("rig daemon: stopped")


@click.command("status")
@socket_option()
@json_option()
def status(socket_path: str | None, as_json: bool) -> None:
    """Devices, clock model, frame rates, drops, disk free and the current session."""
    reply = call_daemon(socket_path, "status")
    reply.pop("ok", None)
    if as_json:
        click.echo(json.dumps(reply))
        return
    mcu, clock = reply["mcu"], reply["clock"]
    click.echo(f"backend:      {reply['backend']}")
    click.echo(
        f"mcu:          {mcu['port']} fw {mcu['firmware_version']} boot {mcu['boot_id']}, "
        f"{mcu['link']['retransmits']} retransmits, {mcu['link']['events_lost']} events "
        "lost"
    )
    train = mcu.get("rs_train") or {}
    if train.get("period_us"):
        train_state = f"running at {train['period_us']:.1f} us"
    else:
        train_state = "stopped (the RS camera free-runs)"
    click.echo(f"rs train:     {train_state}, {train.get('restarts', 0)} restarts")
    click.echo(
        f"clock:        {clock['reason']}; offset {clock['offset_us']:.1f} us, drift "
        f"{clock['drift_ppm']:.2f} ppm, +-{clock['uncertainty_us']:.1f} us"
    )
    for name, cam in reply["cameras"].items():
        state = f"LOST: {cam['lost']}" if cam["lost"] else f"{cam['fps']:.1f} fps"
        if not cam["lost"] and cam["fps"] == 0:
            state += " (not triggered: no run; the GS takes frames only during one)"
        if cam.get("host_behind"):
            state += f", {cam['host_behind']} frames lost: the host fell behind (host_behind)"
        click.echo(f"{name} camera:    {cam['sensor']} {cam['size']}, {state}")
    imu = reply.get("imu") or {}
    if "absent" in imu:
        click.echo(f"imu:          none ({imu['absent']})")
    elif imu:
        error = f"; {imu['last_error']}" if imu["last_error"] else ""
        calibrated = "calibrated" if imu["calibrated"] else "not calibrated (rig calibrate imu)"
        click.echo(
            f"imu:          {imu['name']}, gyro {imu['gyro_rate_hz']:g} Hz, accel "
            f"{imu['accel_rate_hz']:g} Hz, {imu['reports']} reports, {calibrated}{error}"
        )
    click.echo(f"calibration:  {reply['calibration_id'] or 'none'}")
    if reply["calibration_missing"]:
        click.echo(f"              {reply['calibration_missing']}")
    click.echo(f"disk free:    {reply['disk_free_gb']} GB at {reply['data_root']}")
    if reply["fault"]:
        click.echo(f"fault:        {reply['fault']}")
    session = reply["session"]
    if session:
        click.echo(
            f"session:      {session['session_id']} ({session['scene']}): "
            f"{session['pairs']} pairs, {session['drops']} drops, "
            f"{session['elapsed_s']:.0f} s; writer queue {session['writer_queue_depth']}/"
            f"{session['writer_queue_capacity']} ({session['writer_behind_drops']} "
            "writer_behind drops)"
        )
    else:
        click.echo("session:      none")
    activity = reply.get("activity")
    if activity:
        click.echo(
            f"running:      {activity['what']}: {activity['step']} ({activity['done']}/"
            f"{activity['total']} {activity['unit']}s done, {activity['elapsed_s']:.0f} s)"
        )


@click.group("session", cls=FullHelpGroup)
def session() -> None:
    """Record, stop, list, read and verify capture sessions."""


@session.command("start")
@click.option("--scene", required=True, help="Scene name (letters, digits, . _ -).")
@click.option(
    "--anchors",
    default=None,
    help="Anchor fractions on the output image, e.g. 0,0.25,0.5 (default: config).",
)
@click.option("--tag", "tags", multiple=True, metavar="KEY=VALUE", help="Tag the session.")
@click.option(
    "--duration",
    "duration_s",
    type=click.FloatRange(cmd.MIN_DURATION_S),
    default=None,
    help="Stop after this many seconds.",
)
@click.option(
    "--pairs", type=click.IntRange(cmd.MIN_PAIRS), default=None, help="Stop after N pairs."
)
@click.option("--raw", is_flag=True, default=None, help="Also keep the raw full-size frames.")
@click.option(
    "--mode",
    type=click.Choice(["auto", "per_frame", "round_robin"]),
    default=None,
    help="Several anchors per RS frame, or one per frame in turn (default: config).",
)
@click.option(
    "--wait",
    is_flag=True,
    help="Block until the session ends; exit non-zero if it ended abnormally.",
)
@socket_option()
def session_start(scene, anchors, tags, duration_s, pairs, raw, mode, wait, socket_path) -> None:
    """Start recording a session; prints `session: <directory>` once recording has begun."""
    tag_dict = {}
    for item in tags:
        key, sep, value = item.partition("=")
        if not sep:
            raise click.UsageError(f"--tag {item!r}: expected KEY=VALUE")
        tag_dict[key] = value
    args = {
        "scene": scene,
        "tags": tag_dict,
        "duration_s": duration_s,
        "pairs": pairs,
        "mode": mode,
    }
    if anchors is not None:
        args["anchors"] = list(anchor_fractions(anchors))
    if raw is not None:
        args["raw"] = raw
    reply = call_daemon(socket_path, "session_start", **args)
    click.echo(f"session: {reply['session_dir']}")
    sys.stdout.flush()
    if reply.get("estimated_bytes"):
        click.echo(f"size: up to {reply['estimated_bytes'] / 1e6:.0f} MB on disk", err=True)
    if wait:
        _wait_until_ended(socket_path, reply)


def _wait_until_ended(socket_path: str | None, reply: dict) -> None:
    """Wait until the session of ``reply`` has closed its files; print how it ended; exit 1
    if it ended abnormally."""
    session_id = reply["session_id"]
    while True:
        current = call_daemon(socket_path, "status")["session"]
        if not current or current["session_id"] != session_id:
            break
        time.sleep(0.3)
    record = json.loads((Path(reply["session_dir"]) / "session.json").read_text())
    stop = record.get("stop") or {}
    click.echo(
        f"ended: {stop.get('end_reason', 'unknown')}; {stop.get('pairs_recorded', 0)} "
        f"pairs, drops {stop.get('drops_by_reason', {})}, "
        f"{stop.get('slots_not_needed', 0)} slots not needed after the --pairs target"
    )
    if not stop.get("ended_normally"):
        sys.exit(1)


@session.command("stop")
@socket_option()
@click.option(
    "--wait/--no-wait", default=True, show_default=True,
    help="Return once the session has ended and its files are closed.",
)  # fmt: skip
def session_stop(socket_path: str | None, wait: bool) -> None:
    """Stop the session being recorded (keeps everything recorded so far)."""
    reply = call_daemon(socket_path, "session_stop")
    click.echo(f"stopping: {reply['session_dir']} ({reply['pairs']} pairs so far)")
    if wait:
        _wait_until_ended(socket_path, reply)


def _data_root(config_path: str | None, overrides: tuple[str, ...], data_root: str | None):
    if data_root:
        return Path(data_root)
    if config_path:
        return load_config(config_path, overrides).data_root
    return None


def _find(ref: str, config_path, overrides, data_root) -> Path:
    from capture_sessions.store import find_session

    with session_errors():
        return find_session(ref, _data_root(config_path, overrides, data_root))


@session.command("list")
@config_option()
@SET_OPTION
@DATA_ROOT_OPTION
@json_option("One JSON object per line.")
def session_list(config_path, overrides, data_root, as_json) -> None:
    """List the sessions under the data root, oldest first, with how each ended."""
    from capture_sessions.names import printable
    from capture_sessions.store import list_sessions

    root = _data_root(config_path, overrides, data_root)
    if root is None:
        raise click.UsageError("give --config FILE or --data-root DIR")
    with session_errors():
        sessions = list_sessions(root)
    width = max((len(printable(s.session_id)) for s in sessions), default=0)
    for s in sessions:
        if as_json:
            click.echo(json.dumps({**s.__dict__, "path": str(s.path)}))
        else:
            name = printable(s.session_id)
            click.echo(f"{name:<{width}}  {s.pairs:6d} pairs  {printable(s.status)}")


@session.command("info")
@click.argument("session_ref")
@config_option()
@SET_OPTION
@DATA_ROOT_OPTION
@json_option()
def session_info_command(session_ref, config_path, overrides, data_root, as_json) -> None:
    """Summarise SESSION_REF: duration, pairs per anchor, drops, size, calibration, rig."""
    from capture_sessions.info import info_lines, session_info

    session_dir = _find(session_ref, config_path, overrides, data_root)
    with session_errors():
        info = session_info(session_dir)
    if as_json:
        click.echo(json.dumps(info))
        return
    for line in info_lines(info):
        click.echo(line)


@session.command("replay")
@click.argument("session_ref")
@click.option(
    "--save", "save_path", type=click.Path(dir_okay=False), default=None,
    help="Write the replay to FILE.rrd (open it with `rerun FILE.rrd`) instead of a viewer.",
)  # fmt: skip
@click.option("--web", is_flag=True, help="Serve the web viewer on localhost (Ctrl-C ends).")
@click.option(
    "--web-port", type=click.IntRange(1, 65535), default=REPLAY_WEB_PORT, show_default=True,
    help="The web viewer's port (with --web).",
)  # fmt: skip
@click.option(
    "--flagged", is_flag=True,
    help="Only the pairs rig qa flagged (run rig qa SESSION first).",
)  # fmt: skip
@config_option()
@SET_OPTION
@DATA_ROOT_OPTION
def session_replay(
    session_ref, save_path, web, web_port, flagged, config_path, overrides, data_root
) -> None:
    """Play SESSION_REF back into rerun: its pairs, anchor rows and QA flags, pair by pair.

    The preview's layout and timelines (trigger_index, mcu_time): scrub the viewer's own
    time line from pair to pair; each pair's flags are in the replay/flags text log.
    """
    import rerun as rr

    from capture_sessions.names import printable
    from rig.preview.paths import blueprint, free_port
    from rig.preview.replay import APPLICATION_ID, replay_session

    if save_path and web:
        raise click.UsageError("--save writes a file without a viewer; drop --web")
    if (
        not save_path
        and not web
        and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    ):
        raise click.UsageError("no display for the native viewer: use --web or --save FILE.rrd")
    session_dir = _find(session_ref, config_path, overrides, data_root)
    recording = None
    if not save_path:
        recording = rr.RecordingStream(APPLICATION_ID, recording_id=Path(session_dir).name)
        if web:
            target = recording.serve_grpc(grpc_port=free_port(), default_blueprint=blueprint())
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=target)
            address = f"http://localhost:{web_port}/?url={quote(target, safe='')}"
            click.echo(f"replay: web viewer at {address}")
        else:
            recording.spawn(default_blueprint=blueprint())
    with session_errors():
        try:
            replayed = replay_session(
                session_dir,
                save_path=Path(save_path) if save_path else None,
                flagged_only=flagged,
                recording=recording,
            )
        except ValueError as error:
            raise click.ClickException(str(error)) from None
    for reason in replayed.skipped:
        click.echo(f"skipped: {printable(reason)}", err=True)
    where = save_path or ("the web viewer" if web else "the viewer")
    click.echo(f"replay: {replayed.pairs} pairs ({replayed.flagged} flagged) to {where}")
    if web:
        click.echo("Ctrl-C ends the replay's web viewer")
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass


@session.command("pairs")
@click.argument("session_ref")
@config_option()
@SET_OPTION
@DATA_ROOT_OPTION
@json_option("One JSON object per pair (per line).")
def session_pairs(session_ref, config_path, overrides, data_root, as_json) -> None:
    """Print the pair records of SESSION_REF (a session directory or id).

    A record with a path that leads outside the session (or through a symbolic link) is
    not printed: its reason goes to stderr, and the exit status is 1.
    """
    from capture_sessions.format import FILE_ROLES, path_key
    from capture_sessions.paths import UnsafePathError, check_beneath
    from capture_sessions.store import SessionReader

    session_dir = _find(session_ref, config_path, overrides, data_root)
    skipped = 0
    with session_errors():
        for record in SessionReader(session_dir).pairs():
            try:
                for key in (path_key(role) for role in FILE_ROLES):
                    if record[key] is not None:
                        check_beneath(
                            session_dir, record[key], f"pair {record['pair_index']} {key}"
                        )
            except UnsafePathError as error:
                click.echo(f"skipped: {error}", err=True)
                skipped += 1
                continue
            if as_json:
                click.echo(json.dumps(record))
            else:
                click.echo(
                    f"{record['pair_index']:6d}  anchor {record['anchor_fraction']:.3f} "
                    f"row {record['anchor_row_output']:.2f}  {record['rs_path']}"
                )
    if skipped:
        sys.exit(1)


@session.command("verify")
@click.argument("session_ref")
@config_option()
@SET_OPTION
@DATA_ROOT_OPTION
@click.option(
    "--repair",
    is_flag=True,
    help="Move files no pair references into orphans/ (never touches pairs).",
)
def session_verify(session_ref, config_path, overrides, data_root, repair) -> None:
    """Check that every recorded pair is complete and consistent; exit 1 if not.

    Everything found is listed, a session.json or manifest that cannot be read too.
    """
    from capture_sessions.names import printable
    from capture_sessions.store import repair as repair_session
    from capture_sessions.store import verify

    session_dir = _find(session_ref, config_path, overrides, data_root)
    if repair:
        with session_errors():
            moved = repair_session(session_dir)
        click.echo(f"repair: moved {len(moved)} unreferenced files to orphans/")
    report = verify(session_dir)
    click.echo(printable(f"{report.session_dir}: {report.pairs_checked} pairs, {report.status}"))
    for problem in report.problems:
        click.echo(f"  {printable(problem)}")
    click.echo("ok" if report.ok else "FAILED")
    if not report.ok:
        sys.exit(1)
