"""Sessions from elsewhere, fuzzed: session.json, manifest rows and image files changed at
random (hypothesis), then every dataset command run on the session.

Each command must end in success or a clear error of its own (exit status 0, 1 or 2, one
``Error:`` line for 2), never a traceback or a hang, and must write nothing outside the
places it owns: the export and report folders, the manifest (QA's table) and, for
``--repair``, the session itself. A snapshot of the sandbox before and after shows it.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from capture_sessions.format import PAIR_COLUMNS
from tests.dataset_support import assert_clear, record_session, rig, snapshot

EXAMPLES = int(os.environ.get("RIG_FUZZ_EXAMPLES", "40"))  # per property, 0.2 s each
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
Edit = Callable[[Path, Path], None]  # (session directory, sandbox) -> None
PAIRS = 10  # anchors 0, 0.25, 0.5 in turn: anchor 0's four pairs make a sequence


@pytest.fixture(scope="module")
def template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A recorded session (raw frames kept) that each example copies and changes."""
    return record_session(tmp_path_factory.mktemp("template"), pairs=PAIRS, raw=True)


SANDBOX = "/SANDBOX"  # stands for the example's sandbox folder in drawn paths


def hostile_paths() -> st.SearchStrategy[str]:
    """Paths a manifest might name: outside, through links, odd characters, too long."""
    return st.one_of(
        st.sampled_from([
            "../../outside/bait.tif", f"{SANDBOX}/outside/bait.tif", "pairs/../../x",
            "pairs/000001_rs.tif", "raw/t000001_rs.tif", "pairs", "", ".", "pairs//a",
            "pairs/a\0b", "a" * 5000, "pairs\\000000_rs.tif", "pairs/link/bait.tif", "\x1b[2J",
        ]),
        st.text(max_size=40),
    )  # fmt: skip


def json_values() -> st.SearchStrategy[Any]:
    """Any JSON value, small."""
    scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20)
    return st.recursive(
        scalars,
        lambda inner: (
            st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3)
        ),
        max_leaves=8,
    )


@st.composite
def session_json_edits(draw: st.DrawFn) -> Edit:
    """One change to session.json: a key set or removed (nested too), or the file replaced."""
    kind = draw(st.sampled_from(["set", "delete", "nested", "bytes", "link"]))
    keys = ["schema_version", "session_id", "scene", "start", "stop", "calibration", "plan", "raw"]
    key = draw(st.sampled_from(keys))
    value = draw(json_values() | hostile_paths())
    nested = draw(st.sampled_from([
        ("calibration", "timing", "rows_read_out"), ("plan", "timing", "fps"),
        ("stop", "end_reason"), ("stop", "pairs_recorded"), ("start", "time_utc"),
    ]))  # fmt: skip
    data = draw(st.binary(max_size=64) | st.just(b"[" * 100_000) | st.just(b""))

    def edit(session: Path, sandbox: Path) -> None:
        path = session / "session.json"
        if kind == "bytes":
            path.write_bytes(data)
            return
        if kind == "link":
            path.unlink()
            path.symlink_to(sandbox / "outside" / "session.json")
            return
        document = json.loads(path.read_text())
        if kind == "set":
            document[key] = value
        elif kind == "delete":
            document.pop(key, None)
        else:
            node = document
            for part in nested[:-1]:
                if not isinstance(node.get(part), dict):
                    node[part] = {}
                node = node[part]
            node[nested[-1]] = value
        path.write_text(json.dumps(document))

    return edit


SQL_VALUES = {
    "TEXT": st.text(max_size=30),
    "INTEGER": st.integers(-(2**63), 2**63 - 1),
    "REAL": st.floats(allow_nan=False),
}


@st.composite
def manifest_edits(draw: st.DrawFn) -> Edit:
    """One change to the manifest: a pair row's value, a row removed, an event or a qa table."""
    kind = draw(st.sampled_from(["value", "path", "delete", "event", "qa"]))
    column = draw(st.sampled_from([c for c in PAIR_COLUMNS if c.name != "pair_index"]))
    value = draw(SQL_VALUES[column.sql_type] | (st.none() if not column.not_null else st.nothing()))
    path_column = draw(st.sampled_from(["rs_path", "gs_path", "raw_rs_path", "raw_gs_path"]))
    path = draw(hostile_paths())
    index = draw(st.integers(0, PAIRS - 1))
    detail = draw(st.text(max_size=20) | json_values().map(json.dumps))

    def edit(session: Path, sandbox: Path) -> None:
        path_value = path.replace(SANDBOX, str(sandbox))
        statements = {
            "value": (f"UPDATE pairs SET {column.name}=? WHERE pair_index=?", (value, index)),
            "path": (f"UPDATE pairs SET {path_column}=? WHERE pair_index=?", (path_value, index)),
            "delete": ("DELETE FROM pairs WHERE pair_index = ?", (index,)),
            "event": ("INSERT INTO events (host_time_ns, kind, detail_json) VALUES (1, 'stop', ?)",
                      (detail,)),
            "qa": ("CREATE TABLE IF NOT EXISTS qa (pair_index INTEGER, flags_json TEXT)", ()),
        }  # fmt: skip
        db = sqlite3.connect(session / "manifest.sqlite")
        try:
            db.execute(*statements[kind])
            db.commit()
        except sqlite3.IntegrityError:
            pass  # a value the STRICT table refuses: no recorder could have written it
        finally:
            db.close()

    return edit


IMAGE_EDITS = ("truncate", "empty", "flip", "bytes", "dir", "fifo", "link", "dir-link", "delete")
IMAGES = ("pairs/000000_rs.tif", "pairs/000001_gs.tif", "raw/t000002_rs.tif", "pairs/000003_rs.tif")


@st.composite
def image_edits(draw: st.DrawFn) -> Edit:
    """Changes to recorded image files (one to three): cut, emptied, a byte changed,
    replaced by other bytes, a folder, a FIFO or a link (to the bait outside, or to a
    folder), removed; and maybe a stray link among the pairs."""
    changes = draw(
        st.dictionaries(
            st.sampled_from(IMAGES),
            st.tuples(st.sampled_from(IMAGE_EDITS), st.floats(0.0, 1.0),
                      st.binary(max_size=300) | st.just(b"II*\0" + bytes(200))),
            min_size=1, max_size=3,
        )
    )  # fmt: skip
    stray_link = draw(st.booleans())

    def edit(session: Path, sandbox: Path) -> None:
        for name, (kind, fraction, data) in changes.items():
            path = session / name
            original = path.read_bytes()
            at = min(len(original) - 1, int(fraction * len(original)))
            if kind in ("dir", "fifo", "link", "dir-link", "delete"):
                path.unlink()
            if kind == "truncate":
                path.write_bytes(original[:at])
            elif kind == "empty":
                path.write_bytes(b"")
            elif kind == "flip":
                path.write_bytes(original[:at] + bytes([original[at] ^ 0xFF]) + original[at + 1 :])
            elif kind == "bytes":
                path.write_bytes(data)
            elif kind == "dir":
                path.mkdir()
            elif kind == "fifo":
                os.mkfifo(path)
            elif kind in ("link", "dir-link"):
                path.symlink_to(sandbox / "outside" / ("bait.tif" if kind == "link" else ""))
        if stray_link:
            (session / "pairs" / "link").symlink_to(sandbox / "outside")

    return edit


def _sandbox(template: Path, root: Path) -> Path:
    """A copy of the template session under ``root/data``, and a folder ``outside`` with
    a valid image and a session.json of its own (bait a command must not touch)."""
    session = root / "data" / template.name
    shutil.copytree(template, session, symlinks=True)
    outside = root / "outside"
    outside.mkdir()
    shutil.copy(template / "pairs" / "000001_rs.tif", outside / "bait.tif")
    shutil.copy(template / "session.json", outside / "session.json")
    return session


def _run_every_command(session: Path, sandbox: Path) -> None:
    """Every dataset command on the session: each ends clearly, none writes outside."""
    rel = session.relative_to(sandbox).as_posix()
    owned = (
        "out",
        "report",
        *(f"{rel}/manifest.sqlite{s}" for s in ("", "-wal", "-shm", "-journal")),
    )
    before = snapshot(sandbox, *owned)
    commands = [
        ("session", "verify", session),
        ("session", "pairs", session, "--json"),
        ("session", "list", "--data-root", sandbox / "data"),
        ("qa", session, "--workers", "1"),
        ("report", session, "--out", sandbox / "report", "--workers", "1"),
        ("export", session, "--layout", "bsrsc", "--out", sandbox / "out"),
        ("export", session, "--layout", "index", "--out", sandbox / "out", "--force"),
    ]
    for args in commands:
        result = rig(*args)
        assert result.exit_code in (0, 1, 2), (args, result.output)
        assert_clear(result, result.exit_code)
    assert snapshot(sandbox, *owned) == before
    outside_the_session = snapshot(sandbox, rel, "out", "report")
    repaired = rig("session", "verify", session, "--repair")
    assert_clear(repaired, repaired.exit_code)
    assert snapshot(sandbox, rel, "out", "report") == outside_the_session


def _check(template: Path, edits: list[Edit]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        sandbox = Path(tmp)
        session = _sandbox(template, sandbox)
        for edit in edits:
            edit(session, sandbox)
        _run_every_command(session, sandbox)


@pytest.mark.timeout(180)
@FUZZ
@given(session_json_edits())
def test_any_session_json_ends_clearly(template: Path, edit: Edit) -> None:
    _check(template, [edit])


@pytest.mark.timeout(180)
@FUZZ
@given(st.lists(manifest_edits(), min_size=1, max_size=3))
def test_any_manifest_rows_end_clearly(template: Path, edits: list[Edit]) -> None:
    _check(template, edits)


@pytest.mark.timeout(180)
@FUZZ
@given(image_edits())
def test_any_image_files_end_clearly(template: Path, edit: Edit) -> None:
    _check(template, [edit])
