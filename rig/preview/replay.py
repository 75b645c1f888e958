"""``rig session replay``: a recorded session played back into rerun, pair by pair.

Each pair is logged on the preview's timelines (``trigger_index``, ``mcu_time``) at the
preview's entity paths and with its blueprint: the RS image with its recorded anchor row
(and the row its pixels give, where ``rig qa`` measured one), the GS registered onto it,
the overlays, and the pair's QA flags as a text log (``replay/flags``, a warning for a
flagged pair), so the viewer's own time line jumps between pairs and ``--flagged`` keeps
only the flagged ones. The flagged pairs are also on a timeline of their own
(``flagged_pair``: 0, 1, ... in pair order): with it chosen, the time line steps from one
flagged pair to the next.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capture_sessions.qa.images import as_rgb8, decode_image
from capture_sessions.qa.results import read_qa
from capture_sessions.store import RecordedFile, SessionFileError, open_session, read_recorded
from rig.preview.overlays import checkerboard, edge_overlay, false_colour
from rig.preview.paths import (
    ANCHOR_ROW,
    ANCHOR_ROW_ESTIMATED,
    GS_REGISTERED,
    MCU_TIME_TIMELINE,
    OVERLAY_CHECKERBOARD,
    OVERLAY_EDGES,
    OVERLAY_FALSE_COLOUR,
    RS_ANCHOR_ROW,
    RS_ESTIMATED_ANCHOR_ROW,
    RS_IMAGE,
    TRIGGER_INDEX_TIMELINE,
    blueprint,
)

APPLICATION_ID = "rsgs-rig-replay"
REPLAY_FLAGS = "replay/flags"
FLAGGED_TIMELINE = "flagged_pair"
JPEG_QUALITY = 85


@dataclass(frozen=True)
class Replayed:
    """What a replay logged."""

    pairs: int
    flagged: int
    target: str
    skipped: tuple[str, ...] = ()  # why pairs were left out (a file outside or altered)


def _luma(rgb: np.ndarray) -> np.ndarray:
    return np.round(rgb @ np.array([0.299, 0.587, 0.114])).astype(np.uint8)


def replay_session(
    session_dir: str | os.PathLike[str],
    *,
    save_path: Path | None = None,
    flagged_only: bool = False,
    recording: Any = None,
) -> Replayed:
    """Log the session's pairs into ``recording`` (default: a new one saved to
    ``save_path``); ``flagged_only`` logs only the pairs ``rig qa`` flagged."""
    import rerun as rr

    session = open_session(session_dir)
    qa = read_qa(session.session_dir)
    if flagged_only and not qa:
        raise ValueError(
            f"{session.session_dir}: rig qa never measured this session, so no pair is "
            "flagged yet: run `rig qa SESSION` first, or replay without --flagged"
        )
    if recording is None:
        recording = rr.RecordingStream(APPLICATION_ID, recording_id=session.session_id)
        if save_path is not None:
            recording.save(save_path, default_blueprint=blueprint())
    files = session.files()
    pairs = flagged = 0
    skipped: list[str] = []
    for record in session.pairs():
        row = qa.get(record["pair_index"])
        flags = row["flags"] if row else []
        if flagged_only and not flags:
            continue
        try:
            images = [_checked_image(session.session_dir, files[record["pair_index"]][role])
                      for role in ("rs", "gs")]  # fmt: skip
        except SessionFileError as error:  # outside the session, or altered since recorded
            skipped.append(str(error))
            continue
        _log_pair(recording, record, row, *images, flagged_number=flagged if flags else None)
        pairs += 1
        flagged += bool(flags)
    recording.flush()
    target = str(save_path) if save_path is not None else "the recording stream"
    return Replayed(pairs, flagged, target, tuple(skipped))


def _checked_image(session_dir: Path, recorded: RecordedFile) -> np.ndarray:
    """A pair's image, read only if it is inside the session and as the manifest recorded."""
    rgb, _ = as_rgb8(decode_image(read_recorded(session_dir, recorded), recorded.what))
    return rgb


def _log_pair(
    recording: Any,
    record: dict,
    qa_row: dict | None,
    rs: np.ndarray,
    gs: np.ndarray,
    flagged_number: int | None,
) -> None:
    """Log one pair; ``flagged_number`` (None: not flagged) places it on the flagged timeline."""
    import rerun as rr

    rs_luma, gs_luma = _luma(rs), _luma(gs)
    width = rs.shape[1]
    recording.reset_time()
    recording.set_time(TRIGGER_INDEX_TIMELINE, sequence=record["rs_trigger_index"])
    recording.set_time(MCU_TIME_TIMELINE, duration=record["rs_trigger_time_us"] / 1e6)
    if flagged_number is not None:
        recording.set_time(FLAGGED_TIMELINE, sequence=flagged_number)

    def jpeg(image: np.ndarray):
        return rr.Image(np.ascontiguousarray(image)).compress(jpeg_quality=JPEG_QUALITY)

    def row_line(row: float, colour: tuple[int, int, int], label: str):
        return rr.LineStrips2D(
            [[[0, row], [width - 1, row]]], colors=[colour], labels=[label], radii=0.6
        )

    anchor_row = record["anchor_row_output"]
    recording.log(RS_IMAGE, jpeg(rs))
    recording.log(GS_REGISTERED, jpeg(gs))
    recording.log(OVERLAY_FALSE_COLOUR, jpeg(false_colour(rs_luma, gs_luma)))
    recording.log(OVERLAY_CHECKERBOARD, jpeg(checkerboard(rs_luma, gs_luma)))
    recording.log(OVERLAY_EDGES, jpeg(edge_overlay(rs_luma, gs_luma)))
    recording.log(RS_ANCHOR_ROW, row_line(anchor_row, (255, 40, 40), "anchor (recorded)"))
    recording.log(ANCHOR_ROW, rr.Scalars(anchor_row))
    estimated = None if qa_row is None else qa_row["anchor_row_pixels"]
    if estimated is not None:
        recording.log(RS_ESTIMATED_ANCHOR_ROW, row_line(estimated, (255, 220, 0), "from pixels"))
        recording.log(ANCHOR_ROW_ESTIMATED, rr.Scalars(estimated))
    flags = qa_row["flags"] if qa_row else []
    text = (
        f"pair {record['pair_index']} (anchor {record['anchor_fraction']:g}, "
        f"row {anchor_row:.1f}): {', '.join(flags) if flags else 'no flags'}"
    )
    level = rr.TextLogLevel.WARN if flags else rr.TextLogLevel.INFO
    recording.log(REPLAY_FLAGS, rr.TextLog(text, level=level))
