"""`rig session info`: one summary of a recorded session, checked against its own files."""

from __future__ import annotations

import json
import re
import shutil
from collections import Counter
from pathlib import Path

from capture_sessions import open_session
from rig.testing.cli import run_rig
from rig.testing.plugin import RECORDED_PAIRS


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
