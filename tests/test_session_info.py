"""`rig session info`: one summary of a recorded session, checked against its own files;
`rig session list`: one line per session, in columns."""

from __future__ import annotations

import json
import re
import shutil
from collections import Counter
from pathlib import Path

from capture_sessions import open_session
from rig.testing.cli import run_rig
from rig.testing.plugin import RECORDED_PAIRS
from tests.dataset_support import (
    assert_clear,
    edit_manifest,
    edit_session_json,
    record_session,
    rig,
)


def test_info_summarises_the_session_from_its_files(recorded_session: Path) -> None:
    result = run_rig("session", "info", str(recorded_session), "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    session = open_session(recorded_session)
    pairs = list(session.pairs())
    assert info["pairs"] == len(pairs) == RECORDED_PAIRS
    assert info["pairs_by_anchor"] == dict(Counter(str(p["anchor_fraction"]) for p in pairs))
    drops = Counter(d["reason"] for d in session.drops())
    assert info["slots_not_needed"] == drops.pop("pairs_reached", 0)
    assert info["drops_by_reason"] == dict(drops)
    files = [p for p in recorded_session.rglob("*") if p.is_file()]
    assert info["size_bytes"] == sum(p.stat().st_size for p in files)
    stop = session.stop_record()
    assert info["status"] == stop["end_reason"] and info["ended_normally"] is True
    assert 0 < info["duration_s"] < 120
    assert info["calibration_id"] == session.record["calibration_id"]
    assert info["qa"] is None  # rig qa never ran on it
    assert info["imu"]["gyro_samples"] == len(session.imu("gyro").report) > 0
    assert info["imu"]["placed_share"] == 1.0 and info["imu"]["time_uncertainty_median_us"] < 50


def test_info_shows_what_qa_stored(recorded_session: Path, tmp_path: Path) -> None:
    copy = tmp_path / recorded_session.name
    shutil.copytree(recorded_session, copy)
    measured = run_rig("qa", "session", str(copy), "--workers", "1", "--json", timeout=120)
    summary = json.loads(measured.stdout)["sessions"][0]
    info = json.loads(run_rig("session", "info", str(copy), "--json").stdout)
    assert info["qa"]["pairs_measured"] == summary["pairs"]
    assert info["qa"]["pairs_flagged"] == len(summary["flagged"])
    assert info["qa"]["flags"] == {k: v for k, v in summary["flags"].items() if v}


def test_info_as_text_lines_up_its_names(recorded_session: Path) -> None:
    result = run_rig("session", "info", str(recorded_session))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert [line.split(":", 1)[0] for line in lines][:4] == [
        "session",
        "directory",
        "status",
        "started",
    ]
    value_columns = {re.match(r"[\w ]+:\s+", line).end() for line in lines}
    assert len(value_columns) == 1  # every value starts in the same column
    assert "pairs:" in result.stdout and "per anchor: 0.0: " in result.stdout


def test_session_list_lines_up_its_columns(tmp_path: Path) -> None:
    data = tmp_path / "data"
    for scene, pairs in (("a", 1), ("a-much-longer-scene-name", 12), ("mid-scene", 0)):
        record_session(data, pairs=pairs, scene=scene)
    crashed = record_session(data, pairs=3, scene="crash")
    edit_session_json(crashed, stop=None)  # no stop record: it reads as crashed
    edit_manifest(crashed, "DELETE FROM events WHERE kind = 'stop'")
    listed = rig("session", "list", "--data-root", data)
    assert_clear(listed, 0)
    lines = listed.output.splitlines()
    assert len(lines) == 4
    # name, pair count (right-aligned), "pairs", status: the counts end, and the statuses
    # start, at one offset on every line
    columns = [re.fullmatch(r"\S+ +\d+( pairs  )(\S.*)", line) for line in lines]
    assert all(columns), lines
    assert len({match.start(1) for match in columns}) == 1
    assert len({match.start(2) for match in columns}) == 1
    assert {match.group(2) for match in columns} >= {"pairs reached", "crashed (no stop record)"}
