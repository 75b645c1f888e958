"""``rig synth``: RS/GS pairs synthesised from other footage (``capture_sessions.synth``)."""

from __future__ import annotations

import sys

import click

from rig.cli.options import FullHelpGroup, anchor_fractions


@click.group(cls=FullHelpGroup)
def synth() -> None:
    """Synthesise RS/GS pairs with known anchors from footage instead of the rig."""


@synth.command("stitch")
@click.option(
    "--frames",
    "frames_dir",
    type=click.Path(exists=True, file_okay=False),
    required=True,
    help="Folder of the GS video's frames (PNG or TIFF, in name order).",
)
@click.option("--fps", type=float, required=True, help="Frame rate of the GS video (Hz).")
@click.option(
    "--readout-ratio",
    type=float,
    required=True,
    help="Gamma: the RS readout time over the RS frame interval, in (0, 1].",
)
@click.option("--rs-fps", type=float, default=30.0, show_default=True, help="RS frames per second.")
@click.option("--anchors", default="0,0.5", show_default=True, help="GS anchor fractions.")
@click.option("--scene", default=None, help="Scene name of the records (default: the folder's).")
@click.option(
    "--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Output folder."
)
def synth_stitch(
    frames_dir: str,
    fps: float,
    readout_ratio: float,
    rs_fps: float,
    anchors: str,
    scene: str | None,
    out_dir: str,
) -> None:
    """Stitch RS frames row by row from a high-frame-rate GS video, with GS per anchor.

    Row r of an RS frame is the video at r x readout / (H - 1) after the frame's start,
    interpolated between the two nearest frames; the GS image of anchor a is the video
    at a x readout. RS frames follow each other at --rs-fps while the video lasts. Writes
    pairs/ and pairs.jsonl (the recorded sessions' pair record).
    """
    from tqdm import tqdm

    from capture_sessions.synth import StitchTiming, stitch_video

    fractions = anchor_fractions(anchors)
    try:
        timing = StitchTiming(fps, rs_fps, readout_ratio)
        with tqdm(unit="frame", desc="stitch", disable=None, file=sys.stderr) as bar:
            jsonl = stitch_video(frames_dir, out_dir, timing, fractions, scene, bar.update)
    except (OSError, ValueError) as error:
        raise click.ClickException(str(error)) from None
    click.echo(f"pairs: {jsonl}")
