"""``rig report``: a self-contained HTML page of recorded sessions' QA and timing."""

from __future__ import annotations

import os
import sys

import click

from rig.cli.options import SESSION_IDS_ROOT_OPTION, session_errors, workers_option


@click.command()
@click.argument("session_refs", nargs=-1, required=True)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    required=True,
    help="Directory the page (index.html) is written to.",
)
@SESSION_IDS_ROOT_OPTION
@workers_option("Worker processes for sessions without QA results (default: one per CPU).")
def report(
    session_refs: tuple[str, ...], out_dir: str, data_root: str | None, workers: int | None
) -> None:
    """Write one HTML page (inline plots and images, no network) about the sessions.

    Per session: recorded vs estimated anchor row, the anchor error and motion histograms,
    per-row displacement of sample pairs with their anchor rows, drops and pauses over
    time, RS trigger jitter, and sample pairs with their anchor rows drawn. A session
    without QA results is measured first (as `rig qa session` does). Every file read is
    checked against the manifest (size, crc32); a pair that fails is left out, with the
    reason. Exit status 1 if a pair was left out, 2 for a session that cannot be read.
    """
    from capture_sessions.names import printable
    from capture_sessions.report.page import write_report

    with session_errors():
        written = write_report(session_refs, out_dir, data_root, workers or os.cpu_count() or 1)
    for reason in written.skipped:
        click.echo(f"skipped: {printable(reason)}", err=True)
    click.echo(f"report: {written.path}")
    if written.skipped:
        sys.exit(1)
