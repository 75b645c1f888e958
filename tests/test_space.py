"""The session size estimate against the files a recorded session holds, and the refusal."""

from __future__ import annotations

from pathlib import Path

import OpenImageIO as oiio
import pytest

from capture_sessions import open_session
from capture_sessions.space import (
    MANIFEST_BYTES_PER_PAIR,
    ImageSizes,
    InsufficientSpaceError,
    bytes_per_pair,
    planned_pairs,
    require_room,
)


def _channels(path: Path) -> int:
    return oiio.ImageInput.open(str(path)).spec().nchannels


def test_the_estimate_bounds_a_recorded_pair_closely(recorded_session: Path) -> None:
    record = next(open_session(recorded_session).pairs())
    rs, gs = recorded_session / record["rs_path"], recorded_session / record["gs_path"]
    sizes = ImageSizes(record["width"], record["height"], _channels(rs), _channels(gs))
    files = rs.stat().st_size + gs.stat().st_size
    estimate = bytes_per_pair(sizes, 1) - MANIFEST_BYTES_PER_PAIR
    assert files <= estimate <= 1.1 * files  # uncompressed pairs: an upper bound, and close


def test_planned_pairs_from_the_request() -> None:
    assert planned_pairs(40, None, 30.0, 3) == 40
    assert planned_pairs(None, 10.0, 30.0, 3) == 901  # 30 RS frames/s, 3 anchors each
    assert planned_pairs(None, None, 30.0, 1) is None  # until stopped: nothing to check


def test_a_session_that_cannot_fit_is_refused_with_the_numbers(tmp_path: Path) -> None:
    with pytest.raises(InsufficientSpaceError, match=r"record at most \d+ pairs"):
        require_room(tmp_path / "sessions", 10**12, 1_000_000)
    assert require_room(tmp_path / "sessions", 10, 1_000) == 10_000
    assert not (tmp_path / "sessions").exists()  # checking creates nothing
