"""``rig export``: recorded sessions to the layouts RS-correction training code reads."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from rig.cli.options import anchor_fractions, session_errors


@click.command("export")
@click.argument("session_refs", nargs=-1, required=True)
@click.option(
    "--layout",
    type=click.Choice(["fastec", "bsrsc", "index"]),
    required=True,
    help="fastec: NNN_rolling.png + NNN_global_first|middle.png; bsrsc: <seq>/RS|GS/NNNNN.png; "
    "index: JSONL + CSV of the records only.",
)
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True)
@click.option(
    "--anchors",
    default=None,
    help="Anchor fractions to export, e.g. 0,0.5 (default: all; fastec: 0 and 0.5).",
)
@click.option("--split", "split_text", default="80/10/10", show_default=True)
@click.option(
    "--by",
    "split_by",
    type=click.Choice(["scene", "session"]),
    default="scene",
    show_default=True,
    help="What the split keeps together.",
)
@click.option(
    "--require-qa",
    is_flag=True,
    help="Every session needs `rig qa session` results; leave out pairs flagged "
    "anchor_mismatch, textureless, saturated or underexposed.",
)
@click.option(
    "--force",
    is_flag=True,
    help="Replace a previous export in --out: remove the files its export-manifest.json lists.",
)
def export(
    session_refs: tuple[str, ...],
    layout: str,
    out_dir: str,
    anchors: str | None,
    split_text: str,
    split_by: str,
    require_qa: bool,
    force: bool,
) -> None:
    """Export the pairs of recorded sessions (directories) for training; sessions are only read.

    Each anchor gets a tree OUT/anchor_<fraction>/<train|val|test>/<sequence>/; the split
    is deterministic per scene (or session). OUT/index.jsonl and index.csv list every pair
    with its record, readout ratio gamma and QA results; OUT/export-manifest.json has the
    sha256 of every file written. Every file is checked against its session's manifest
    (size, crc32) first: a pair that fails is skipped, with the reason. Exit status 1 if a
    pair was skipped (or the export was refused), 2 for a session that cannot be read.
    """
    from tqdm import tqdm

    from capture_sessions.export.layouts import ExportError, export_sessions, parse_split
    from capture_sessions.names import printable

    fractions = anchor_fractions(anchors) if anchors is not None else None
    bar = tqdm(unit="pair", desc="export", disable=None, file=sys.stderr, leave=False)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    with session_errors(ExportError), bar:
        report = export_sessions(
            session_refs,
            layout,
            Path(out_dir),
            fractions,
            parse_split(split_text),
            split_by,
            require_qa,
            force,
            warn=lambda message: click.echo(f"warning: {printable(message)}", err=True),
            progress=progress,
        )
    for reason in report.skipped:
        click.echo(f"skipped: {printable(reason)}", err=True)
    splits = ", ".join(f"{name} {n}" for name, n in report.splits.items())
    click.echo(
        f"exported {report.pairs} pairs in {report.sequences} sequences ({splits}); "
        f"skipped {len(report.skipped)}"
    )
    click.echo(f"export: {report.out_dir}")
    if report.skipped:
        sys.exit(1)
