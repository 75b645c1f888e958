"""``rig preview``: watch the running daemon in rerun (native viewer, web viewer or a file).

The daemon owns the rerun recording (rig.preview.hub): this client asks it to start a sink,
keeps the preview's lease alive while it waits, and asks it to stop and flush at the end.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import quote

import click

from rig.cli.options import call_daemon, socket_option

POLL_INTERVAL_S = 1.0
WEB_PORT = 9090


def _viewer_executable() -> str:
    beside = Path(sys.executable).parent / "rerun"
    found = str(beside) if beside.exists() else shutil.which("rerun")
    if found is None:
        raise click.ClickException(
            "the rerun viewer is not installed (pip install rerun-sdk); or use --web / --save"
        )
    return found


def _metrics_line(latest: dict) -> str:
    """One terminal line of the alignment metrics, for `--align`."""
    from rig.preview import paths as p

    parts = []
    for label, key, unit in (
        ("residual", p.ALIGNMENT_RESIDUAL, "px"),
        ("board", p.BOARD_RESIDUAL, "px"),
        ("parallax", p.PARALLAX, "px"),
        ("anchor", p.ANCHOR_ROW, ""),
        ("estimated", p.ANCHOR_ROW_ESTIMATED, ""),
        ("rs", p.RS_FPS, "fps"),
        ("gs", p.GS_FPS, "fps"),
    ):
        if key in latest:
            parts.append(f"{label} {latest[key]:.2f}{(' ' + unit) if unit else ''}")
    return ", ".join(parts) if parts else "waiting for pairs"


@click.command("preview")
@socket_option()
@click.option(
    "--web", is_flag=True, help="Serve the web viewer on localhost and print its address."
)
@click.option(
    "--save",
    "save_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Record the preview stream to this .rrd file, with no viewer (headless).",
)
@click.option(
    "--duration",
    "duration_s",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Stop after this many seconds (default: until Ctrl-C, or the viewer closes).",
)
@click.option(
    "--align",
    is_flag=True,
    help="Alignment mode: with no session running, trigger the rig without recording; "
    "print the alignment metrics every second.",
)
@click.option(
    "--rate",
    "rate_hz",
    type=click.FloatRange(min=0, min_open=True),
    default=5.0,
    show_default=True,
    help="Pairs per second previewed at most (the rest are skipped; capture is unaffected).",
)
@click.option(
    "--markers",
    "marker_dictionary",
    default="DICT_5X5_100",
    show_default=True,
    help="ArUco dictionary of the board used for the board residual and parallax.",
)
@click.option(
    "--port", "grpc_port", type=int, default=None, help="gRPC port (default: a free one)."
)
def preview(
    socket_path: str | None,
    web: bool,
    save_path: str | None,
    duration_s: float | None,
    align: bool,
    rate_hz: float,
    marker_dictionary: str,
    grpc_port: int | None,
) -> None:
    """Stream the daemon's images and metrics into rerun, laid out for aligning the rig.

    Without options it opens the native viewer (needs a display); --web serves the web
    viewer on localhost; --save FILE.rrd records the same stream with no viewer. Entity
    paths and the alignment procedure: docs/preview.md.
    """
    if save_path and web:
        raise click.UsageError("--save records without a viewer; drop --web")
    if (
        not save_path
        and not web
        and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    ):
        raise click.ClickException(
            "no display for the native viewer: use --web (browser) or --save FILE.rrd"
        )
    started = call_daemon(
        socket_path,
        "preview_start",
        save_path=str(Path(save_path).resolve()) if save_path else None,
        align=align,
        rate_hz=rate_hz,
        grpc_port=grpc_port,
        marker_dictionary=marker_dictionary,
    )
    preview_id = started["preview_id"]
    viewer = None
    try:
        if save_path:
            click.echo(f"preview: recording to {started['target']}")
        elif web:
            import rerun as rr

            rr.serve_web_viewer(web_port=WEB_PORT, open_browser=False, connect_to=started["target"])
            address = f"http://localhost:{WEB_PORT}/?url={quote(started['target'], safe='')}"
            click.echo(f"preview: web viewer at {address}")
        else:
            viewer = subprocess.Popen([_viewer_executable(), started["target"]])
            click.echo(f"preview: viewer connected to {started['target']}")
        sys.stdout.flush()
        _wait(socket_path, preview_id, duration_s, align, viewer)
    except KeyboardInterrupt:
        pass
    finally:
        stopped = call_daemon(socket_path, "preview_stop", preview_id=preview_id)
    click.echo(
        f"preview: {stopped['images']} images, {stopped['scalars']} scalars logged, "
        f"{stopped['queue_drops']} dropped by the preview queue"
    )
    if stopped["images"] == 0 and not align and not stopped["error"]:
        click.echo(
            "preview: no images: they come from a recording session's pairs, or with --align "
            "(triggers both cameras without recording); start a session or add --align"
        )
    if stopped["error"]:
        raise click.ClickException(stopped["error"])


def _wait(
    socket_path: str | None,
    preview_id: str,
    duration_s: float | None,
    align: bool,
    viewer: subprocess.Popen | None,
) -> None:
    """Renew the lease until the duration passed or the viewer closed; print metrics if aligning."""
    deadline = None if duration_s is None else time.monotonic() + duration_s
    while deadline is None or time.monotonic() < deadline:
        if viewer is not None and viewer.poll() is not None:
            return
        status = call_daemon(socket_path, "preview_status", preview_id=preview_id)
        if status["error"]:
            return
        if align:
            state = "session" if status["session"] else "aligning" if status["aligning"] else "idle"
            click.echo(f"[{state}] {_metrics_line(status['latest'])}")
        remaining = POLL_INTERVAL_S if deadline is None else deadline - time.monotonic()
        time.sleep(max(0.0, min(POLL_INTERVAL_S, remaining)))
