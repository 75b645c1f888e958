"""``rig qa``: the anchor row from the pixels of a pair, and QA of recorded sessions.

``rig qa anchor RS GS`` for one pair of image files, ``rig qa session SESSION...`` for
recorded sessions; ``rig qa SESSION...`` (anything that is not a subcommand) is the latter.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from rig.cli.options import (
    SESSION_IDS_ROOT_OPTION,
    BadInput,
    FullHelpGroup,
    session_errors,
    workers_option,
)

SKIPPED_FIX = (
    "skipped pairs have no QA results: restore their files from the session's original "
    "copy (`rig session verify SESSION` lists every problem), then run QA again"
)


class _SessionsByDefault(FullHelpGroup):
    """``rig qa SESSION...`` means ``rig qa session SESSION...``."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        """Put ``session`` in front of arguments that do not start with a subcommand."""
        if args and args[0] not in self.commands and args[0] not in ctx.help_option_names:
            args = ["session", *args]
        return super().parse_args(ctx, args)


@click.group(cls=_SessionsByDefault)
def qa() -> None:
    """Check pairs from their pixels: the anchor row, motion, exposure, focus.

    rig qa SESSION... is rig qa session SESSION...
    """


@qa.command("anchor")
@click.argument("rs_path", type=click.Path(exists=True, dir_okay=False))
@click.argument("gs_path", type=click.Path(exists=True, dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def qa_anchor(rs_path: str, gs_path: str, as_json: bool) -> None:
    """Estimate the anchor row of a pixel-aligned RS/GS pair (PNG or TIFF) from its pixels.

    Prints the anchor row (0 = top row, subpixel) and fraction (row / (H - 1)), a confidence
    in 0..1 and the motion (95th percentile of the RS-to-GS displacement, px); no estimate,
    with the reason, when the pair has too little motion or texture.
    """
    from capture_sessions.names import printable
    from capture_sessions.qa.anchor import estimate_anchor
    from capture_sessions.qa.images import ImageReadError, read_image

    try:
        estimate = estimate_anchor(read_image(Path(rs_path)), read_image(Path(gs_path)))
    except (ImageReadError, ValueError) as error:
        raise BadInput(printable(str(error))) from None
    except OSError as error:
        raise click.ClickException(printable(str(error))) from None
    if as_json:
        click.echo(json.dumps(estimate.as_json()))
    elif estimate.anchor_row is None:
        click.echo(f"no estimate: {estimate.reason} (motion {estimate.motion_px:.1f} px)")
    else:
        click.echo(
            f"anchor row {estimate.anchor_row:.1f} (fraction {estimate.anchor_fraction:.3f}), "
            f"confidence {estimate.confidence:.2f}, motion {estimate.motion_px:.1f} px"
        )


FLAGGED_SHOWN = 20  # flagged pairs listed per session in the text output (--json: all)


def _flagged_lines(flagged: list[dict]) -> list[str]:
    """One line per flagged pair (the first ``FLAGGED_SHOWN``), then how many more."""
    lines = []
    for pair in flagged[:FLAGGED_SHOWN]:
        anchor = ""
        if pair["anchor_error_rows"] is not None:
            anchor = (
                f"; anchor row recorded {pair['anchor_row_recorded']:.1f}, from the pixels "
                f"{pair['anchor_row_pixels']:.1f} (confidence {pair['anchor_confidence']:.2f})"
            )
        lines.append(f"  pair {pair['pair_index']}: {', '.join(pair['flags'])}{anchor}")
    if len(flagged) > FLAGGED_SHOWN:
        lines.append(
            f"  ... and {len(flagged) - FLAGGED_SHOWN} more flagged pairs (--json lists all)"
        )
    return lines


@qa.command("session")
@click.argument("session_refs", nargs=-1, required=True)
@SESSION_IDS_ROOT_OPTION
@workers_option("Worker processes (default: one per CPU; 1 measures in this process).")
@click.option(
    "--dask",
    "dask_address",
    metavar="ADDRESS",
    default=None,
    help="Measure on a dask.distributed cluster instead (its scheduler, e.g. "
    "tcp://10.0.0.5:8786). Needs pip install 'rsgs-rig[cluster]'; every worker needs "
    "rsgs-rig and the session files at the same paths.",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object: sessions + total.")
def qa_session(
    session_refs: tuple[str, ...],
    data_root: str | None,
    workers: int | None,
    dask_address: str | None,
    as_json: bool,
) -> None:
    """Measure every pair of the sessions and store the results in each manifest's qa table.

    Per pair: the anchor row from the pixels against the recorded one (flagged beyond 3 %
    of the height), the share of pixels moving more than 2/6/10 % of the width, and flags
    for saturation, underexposure, blur and missing texture. A second run replaces the
    first; the recorded records are never changed. Prints a summary per session and over
    all of them, and the pairs it flagged (index, flags, recorded and estimated anchor
    row; --json: every one). Each file is checked against the manifest (size, crc32) first; a pair
    that fails is skipped, with the reason. Exit status 1 if a pair's anchor disagrees
    with its record or a pair was skipped, 2 for a session that cannot be read.
    """
    import os

    from tqdm import tqdm

    from capture_sessions.names import printable
    from capture_sessions.qa.session import flagged_pairs, run_qa, summarise

    if workers is not None and dask_address is not None:
        raise click.UsageError("--workers and --dask: choose one (the cluster has its own)")
    with tqdm(unit="pair", desc="qa", disable=None, file=sys.stderr) as bar, session_errors():
        results = run_qa(
            session_refs,
            workers or os.cpu_count() or 1,
            data_root,
            progress=bar.update,
            on_total=lambda n: bar.reset(total=n),
            dask_address=dask_address,
        )
    sessions = [
        {"session_dir": str(r.session_dir), **r.summary(), "flagged": flagged_pairs(r.rows)}
        for r in results
    ]
    heights = {r.height_px for r in results}
    total = summarise(
        [row for r in results for row in r.rows], heights.pop() if len(heights) == 1 else None
    )
    total["skipped"] = sum(s["skipped"] for s in sessions)
    for result in results:
        for reason in result.skipped.values():
            click.echo(f"skipped: {result.session_id}: {printable(reason)}", err=True)
    if as_json:
        click.echo(json.dumps({"sessions": sessions, "total": total}))
    else:
        for summary in [*sessions, {"session_id": "all sessions", **total}]:
            flags = ", ".join(f"{k} {v}" for k, v in summary["flags"].items() if v) or "none"
            median = summary["anchor_error_rows_median"]
            click.echo(
                f"{summary['session_id']}: {summary['pairs']} pairs, anchor estimated "
                f"{summary['anchor_estimated']}, compared {summary['anchor_compared']}, "
                f"mismatches {summary['anchor_mismatches']}, median |error| "
                f"{'-' if median is None else f'{median:.1f}'} rows; flags: {flags}; skipped "
                f"{summary['skipped']}"
            )
            for line in _flagged_lines(summary.get("flagged", [])):
                click.echo(line)
    if total["skipped"]:
        click.echo(SKIPPED_FIX, err=True)
    if total["anchor_mismatches"] or total["skipped"]:
        sys.exit(1)
