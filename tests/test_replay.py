"""`rig session replay`: a recorded session into a rerun recording that rerun itself reads."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

from capture_sessions import open_session
from rig.preview import paths
from rig.testing.cli import run_rig

RERUN = str(Path(sys.executable).parent / "rerun")


def _entity_rows(rrd: Path) -> dict[str, int]:
    """Rows per entity path in the recording, after rerun's own `rrd verify`."""
    verify = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True)
    assert printed.returncode == 0, printed.stderr
    rows: dict[str, int] = {}
    for line in printed.stdout.splitlines():
        words = line.split()
        if "rows" in words and "/" in line:
            path = next(w for w in words if w.startswith("/")).rstrip(":").lstrip("/")
            rows[path] = rows.get(path, 0) + int(words[words.index("rows") - 1])
    return rows


def test_a_replay_holds_every_pair_and_rerun_verifies_it(recorded_session: Path, tmp_path):
    rrd = tmp_path / "replay.rrd"
    result = run_rig("session", "replay", str(recorded_session), "--save", str(rrd))
    assert result.returncode == 0, result.stderr
    n = len(list(open_session(recorded_session).pairs()))
    assert f"replay: {n} pairs (0 flagged)" in result.stdout
    rows = _entity_rows(rrd)
    for path in (paths.RS_IMAGE, paths.GS_REGISTERED, paths.RS_ANCHOR_ROW, "replay/flags"):
        assert rows.get(path) == n, (path, rows)


def test_flagged_replays_only_what_qa_flagged(recorded_session: Path, tmp_path) -> None:
    copy = tmp_path / recorded_session.name
    shutil.copytree(recorded_session, copy)
    refused = run_rig(
        "session", "replay", str(copy), "--save", str(tmp_path / "x.rrd"), "--flagged"
    )
    assert refused.returncode != 0 and "run `rig qa SESSION` first" in refused.stderr
    qa = run_rig("qa", "session", str(copy), "--workers", "1", "--json", timeout=120)
    flagged = json.loads(qa.stdout)["sessions"][0]["flagged"]
    rrd = tmp_path / "flagged.rrd"
    result = run_rig("session", "replay", str(copy), "--save", str(rrd), "--flagged")
    assert result.returncode == 0, result.stderr
    assert f"replay: {len(flagged)} pairs ({len(flagged)} flagged)" in result.stdout
    if flagged:
        assert _entity_rows(rrd).get(paths.RS_IMAGE) == len(flagged)
