"""`rig report`: a self-contained HTML page of a recorded session, checked in a real browser.

The browser test needs Debian's ``chromium`` at ``/usr/bin/chromium`` (``.ci/run`` installs
it); without it the test skips, saying so.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture_sessions.qa.results import read_qa
from capture_sessions.qa.session import ANCHOR_TOLERANCE, MIN_CONFIDENCE
from capture_sessions.report.page import trigger_periods_us
from capture_sessions.report.svg import nice_ticks
from capture_sessions.store import open_session
from rig.testing.cli import run_rig

CHROMIUM = Path("/usr/bin/chromium")
WINDOW = (1000, 5000)  # px: the whole page of one session fits
FIGURES_SCRIPT = """<script>
const boxes = [...document.querySelectorAll("figure")].map(f => {
  const r = f.querySelector("svg, img").getBoundingClientRect();
  return {id: f.id, x: r.x, y: r.y, width: r.width, height: r.height};
});
const images = [...document.images].map(i => i.complete && i.naturalWidth > 0);
document.body.insertAdjacentHTML("beforeend", "<pre id='figures'>" +
  JSON.stringify({boxes, images, height: document.documentElement.scrollHeight}) + "</pre>");
</script>"""


@pytest.fixture(scope="module")
def report(recorded_session: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The report of a copy of the recorded session (QA writes into the copy)."""
    root = tmp_path_factory.mktemp("report")
    session = root / "sessions" / recorded_session.name
    shutil.copytree(recorded_session, session)
    result = run_rig("report", str(session), "--out", str(root / "out"), "--workers", "1",
                     timeout=300)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"report: {root / 'out' / 'index.html'}"
    assert read_qa(session)  # measured on the way
    return root / "out" / "index.html"


def test_report_is_one_self_contained_page(report: Path) -> None:
    html = report.read_text()
    assert not re.search(r"<(script|link|iframe)\b", html)
    sources = re.findall(r'src="([^"]*)"', html)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    assert not re.findall(r"https?://(?!www\.w3\.org/2000/svg)", html)  # only the SVG namespace
    ids = set(re.findall(r'<figure class="plot" id="([^"]+)"', html))
    assert {"plot-anchor", "plot-error", "plot-error-motion", "plot-motion", "plot-timeline",
            "plot-jitter"} <= ids  # fmt: skip
    assert any(i.startswith("plot-rows-") for i in ids)
    assert {"plot-imu", "plot-imu-rates"} <= ids  # the session recorded the board's IMU
    assert len(re.findall(r'<figure class="sample"', html)) >= 2


def _table_rows(html: str, table_id: str) -> list[list[str]]:
    """The cells of each body row of the table ``table_id``."""
    table = re.search(rf'<table class="accuracy" id="{table_id}">(.*?)</table>', html).group(1)
    return [re.findall(r"<td>(.*?)</td>", row) for row in re.findall(r"<tr>(.*?)</tr>", table)[1:]]


def test_report_tables_the_anchor_error_by_motion_and_confidence(report: Path) -> None:
    """Both tables count the session's measured pairs, and their compared pairs agree with
    the qa table (confidence ``MIN_CONFIDENCE`` or more, within ``ANCHOR_TOLERANCE``)."""
    html = report.read_text()
    (session,) = (report.parent.parent / "sessions").iterdir()
    rows = list(read_qa(session).values())
    height = next(open_session(session).pairs())["height"]
    by_motion = _table_rows(html, "table-error-motion")
    by_confidence = _table_rows(html, "table-error-confidence")
    assert by_motion[-1][0] == "all" and int(by_motion[-1][1]) == len(rows)
    assert sum(int(r[1]) for r in by_motion[:-1]) == len(rows)
    assert sum(int(r[1]) for r in by_confidence[:-1]) == len(rows)
    compared = [r for r in rows if r["anchor_error_rows"] is not None
                and r["anchor_confidence"] >= MIN_CONFIDENCE]  # fmt: skip
    within = sum(abs(r["anchor_error_rows"]) <= ANCHOR_TOLERANCE * height for r in compared)
    assert by_confidence[-1][1] == str(len(compared))
    assert by_confidence[-1][2].startswith(f"{within} (")


def _chromium(*args: str, profile: Path) -> subprocess.CompletedProcess[str]:
    flags = [
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
        f"--window-size={WINDOW[0]},{WINDOW[1]}", "--hide-scrollbars",
    ]  # fmt: skip
    return subprocess.run(
        [str(CHROMIUM), *flags, *args], capture_output=True, text=True, timeout=120, check=False
    )


def test_report_renders_in_headless_chromium(report: Path, tmp_path: Path) -> None:
    if not CHROMIUM.is_file():
        pytest.skip(f"no {CHROMIUM}: install Debian's chromium (.ci/run does) to run this test")
    # where the plots are: the page plus a script that writes their boxes into the DOM
    probe = tmp_path / "probe.html"
    probe.write_text(report.read_text().replace("</body>", FIGURES_SCRIPT + "</body>"))
    dumped = _chromium("--dump-dom", probe.as_uri(), profile=tmp_path / "profile-dom")
    assert dumped.returncode == 0, dumped.stderr
    layout = json.loads(re.search(r"<pre id=\"figures\">(.*?)</pre>", dumped.stdout).group(1))
    assert layout["images"] and all(layout["images"])  # every inline image decoded
    assert layout["height"] <= WINDOW[1], "the page is longer than the screenshot"

    shot = tmp_path / "report.png"
    shown = _chromium(f"--screenshot={shot}", report.as_uri(), profile=tmp_path / "profile-shot")
    assert shown.returncode == 0, shown.stderr
    console = [line for line in shown.stderr.splitlines() if ":CONSOLE" in line]
    console += [line for line in dumped.stderr.splitlines() if ":CONSOLE" in line]
    assert not console, console  # the page logs nothing: no errors, no warnings

    image = cv2.imread(str(shot), cv2.IMREAD_GRAYSCALE)
    assert image is not None and image.shape == (WINDOW[1], WINDOW[0])
    assert len(layout["boxes"]) >= 8
    for box in layout["boxes"]:
        x, y = round(box["x"]), round(box["y"])
        region = image[y : y + round(box["height"]), x : x + round(box["width"])]
        assert region.size > 1000, box
        drawn = np.count_nonzero(region < 200) / region.size  # axes, text, data
        assert region.std() > 20 and drawn > 0.01, (box, region.std(), drawn)


def test_trigger_periods_span_dropped_triggers() -> None:
    records = [
        {"rs_trigger_index": i, "rs_trigger_time_us": 1000.0 + i * 33_333.0 + jitter}
        for i, jitter in ((0, 0.0), (1, 2.0), (4, -1.0), (5, 0.0))
    ] + [{"rs_trigger_index": None, "rs_trigger_time_us": 5.0}]
    periods = trigger_periods_us(records)
    # 0 -> 1, 1 -> 4 (three periods across the dropped triggers), 4 -> 5
    np.testing.assert_allclose(periods, [33_335.0, 33_333.0 - 1.0, 33_334.0])


def test_nice_ticks_are_round_and_cover_the_range() -> None:
    assert nice_ticks(0.0, 299.0) == [0.0, 100.0, 200.0]
    assert nice_ticks(-7.3, 3.1) == [-5.0, -2.5, 0.0, 2.5]  # inside the range only


def test_report_lists_every_flagged_pair_and_the_drops_by_reason(report: Path) -> None:
    from collections import Counter

    from capture_sessions.store import open_session

    html = report.read_text()
    (session,) = (report.parent.parent / "sessions").iterdir()
    qa = read_qa(session)
    flagged = sorted(index for index, row in qa.items() if row["flags"])
    match = re.search(r'<table class="flagged">(.*?)</table>', html)
    if not flagged:
        assert match is None and "QA flagged no pair." in html
    else:
        listed = [int(i) for i in re.findall(r"<tr><td>(\d+)</td>", match.group(1))]
        assert sorted(listed) == flagged
        shown = re.findall(r'alt="RS of pair (\d+)"', html.split('<table class="flagged">')[1])
        assert 0 < len(shown) <= min(8, len(flagged)) and set(map(int, shown)) <= set(flagged)
    drops = Counter(d["reason"] for d in open_session(session).drops())
    drops.pop("pairs_reached", None)
    table = re.search(r'<table class="drops">(.*?)</table>', html)
    if drops:
        rows = dict(re.findall(r"<tr><td>([a-z_]+)</td><td>(\d+)</td></tr>", table.group(1)))
        assert {k: int(v) for k, v in rows.items()} == dict(drops)
    else:
        assert table is None and "No trigger was dropped." in html


def test_drops_are_tabled_by_reason_and_slots_not_needed_apart() -> None:
    from types import SimpleNamespace

    from capture_sessions.report.page import _drops_table

    reasons = ["late", "host_behind", "late", "pairs_reached", "pairs_reached"]
    html = _drops_table(SimpleNamespace(drops=[{"reason": r} for r in reasons]))
    rows = re.findall(r"<tr><td>([a-z_]+)</td><td>(\d+)</td></tr>", html)
    assert rows == [("late", "2"), ("host_behind", "1")]  # most frequent first
    assert "Slots not needed after the pair target: 2." in html
