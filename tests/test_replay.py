"""`rig session replay`: a recorded session into a rerun recording that rerun itself reads,
with the live preview's layout, its flagged pairs on a timeline of their own, or served to
the web viewer."""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import urllib.request
from collections import Counter
from pathlib import Path

from capture_sessions import open_session
from rig.preview import paths
from rig.preview.replay import FLAGGED_TIMELINE
from rig.testing.cli import RIG, rig_env, run_rig
from rig.testing.sim_rig import SimRig
from tests.dataset_support import edit_manifest

RERUN = str(Path(sys.executable).parent / "rerun")


def _printed(rrd: Path, verbosity: str = "") -> str:
    """``rerun rrd print`` of the recording, after rerun's own ``rrd verify``."""
    verify = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    args = [RERUN, "rrd", "print", *([verbosity] if verbosity else []), str(rrd)]
    printed = subprocess.run(args, capture_output=True, text=True)
    assert printed.returncode == 0, printed.stderr
    return printed.stdout


def _chunks(rrd: Path) -> list[tuple[str, int, set[str], str]]:
    """Each chunk's entity path, rows, timelines (index columns) and printed header."""
    chunks = []
    for text in _printed(rrd, "-vv").split("\nChunk(")[1:]:
        head = re.match(r"\S+\) with (\d+) rows .* - /(\S+) - ", text)
        assert head, text[:200]
        indexes = set(re.findall(r"index_name: (\w+)", text)) - {"log_time"}
        chunks.append((head.group(2), int(head.group(1)), indexes, text))
    return chunks


def _entity_rows(rrd: Path, timeline: str | None = None) -> dict[str, int]:
    """Rows per entity path in the recording (those on ``timeline``, if given)."""
    rows: Counter[str] = Counter()
    for path, count, indexes, _ in _chunks(rrd):
        if timeline is None or timeline in indexes:
            rows[path] += count
    return dict(rows)


def _row_cells(chunk_text: str) -> list[list[str]]:
    """The data cells of each row of a printed blueprint chunk (after row id and times)."""
    rows = re.findall(r"│ │ row_.*", chunk_text)
    return [re.findall(r"\[([^\]]*)\]", row.split("┆", 3)[3]) for row in rows]


def _blueprint(rrd: Path) -> tuple[Counter, list[str]]:
    """The recording's default layout: its views (kind, name, origin) and the time panel's
    timeline."""
    views: Counter[tuple[str, ...]] = Counter()
    timelines = []
    for text in _printed(rrd, "-vvv").split("\nChunk(")[1:]:
        if "ViewBlueprint:display_name" in text:
            views.update(tuple(row) for row in _row_cells(text))
        elif "TimePanelBlueprint:timeline" in text:
            timelines += [row[0] for row in _row_cells(text)]
    return views, timelines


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
    # Recorded anchor rows 150 rows off what the pixels show: QA flags those pairs.
    edit_manifest(copy, "UPDATE pairs SET anchor_row_output = anchor_row_output + 150 "
                        "WHERE pair_index % 4 = 1")  # fmt: skip
    qa = run_rig("qa", "session", str(copy), "--workers", "1", "--json", timeout=120)
    flagged = json.loads(qa.stdout)["sessions"][0]["flagged"]
    pairs = len(list(open_session(copy).pairs()))
    assert {1, 5, 9} <= {row["pair_index"] for row in flagged} and len(flagged) < pairs
    rrd = tmp_path / "flagged.rrd"
    result = run_rig("session", "replay", str(copy), "--save", str(rrd), "--flagged")
    assert result.returncode == 0, result.stderr
    assert f"replay: {len(flagged)} pairs ({len(flagged)} flagged)" in result.stdout
    assert _entity_rows(rrd).get(paths.RS_IMAGE) == len(flagged)

    # The whole session: every pair, and the flagged ones on their own timeline to jump to.
    everything = tmp_path / "all.rrd"
    result = run_rig("session", "replay", str(copy), "--save", str(everything))
    assert result.returncode == 0, result.stderr
    assert f"replay: {pairs} pairs ({len(flagged)} flagged)" in result.stdout
    assert _entity_rows(everything).get(paths.RS_IMAGE) == pairs
    on_flagged = _entity_rows(everything, FLAGGED_TIMELINE)
    assert on_flagged.get(paths.RS_IMAGE) == on_flagged.get("replay/flags") == len(flagged)


def test_a_replay_has_the_live_previews_layout(
    recorded_session: Path, sim_rig: SimRig, tmp_path
) -> None:
    preview = tmp_path / "preview.rrd"
    recorded = sim_rig.rig("preview", "--save", str(preview), "--duration", "1")
    assert recorded.returncode == 0, recorded.stderr
    replay = tmp_path / "replay.rrd"
    replayed = run_rig("session", "replay", str(recorded_session), "--save", str(replay))
    assert replayed.returncode == 0, replayed.stderr
    views, timelines = _blueprint(replay)
    assert (views, timelines) == _blueprint(preview)
    assert ("2D", "RS + anchor row", "rs") in views and timelines == ["trigger_index"]


def test_web_serves_the_viewer_on_loopback_until_ctrl_c(recorded_session: Path) -> None:
    port = paths.free_port()
    replay = subprocess.Popen(
        [*RIG, "session", "replay", str(recorded_session), "--web", "--web-port", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=rig_env(),
    )  # fmt: skip
    try:
        lines = []
        for line in replay.stdout:
            lines.append(line)
            if line.startswith("Ctrl-C ends"):
                break
        assert f"replay: web viewer at http://localhost:{port}/?url=" in "".join(lines), lines
        assert "pairs (0 flagged) to the web viewer" in "".join(lines)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30) as answer:
            assert answer.status == 200 and "web viewer" in answer.read().decode()
        replay.send_signal(signal.SIGINT)
        assert replay.wait(timeout=60) == 0, replay.stderr.read()
    finally:
        if replay.poll() is None:
            replay.kill()
            replay.wait()
