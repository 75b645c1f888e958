"""The ``qa`` table of a session's manifest: where ``rig qa session`` keeps its results.

The table lives beside the recorded tables in ``manifest.sqlite`` and is the only thing QA
writes: the recorded rows (``pairs``, ``drops``, ``events``) are never touched, and the
manifest's schema version stays the recorder's (``verify`` checks only its own tables). A
run replaces the previous run's rows in one transaction; every row carries the QA version
it was measured with.
"""

from __future__ import annotations

import json
import math
import sqlite3
from pathlib import Path
from typing import Any

from capture_sessions.format import MANIFEST_FILE
from capture_sessions.names import shown
from capture_sessions.store import SessionFormatError

QA_VERSION = "qa-1"  # bump when a measurement or a flag rule changes

QA_COLUMNS = (
    ("pair_index", "INTEGER PRIMARY KEY"),
    ("qa_version", "TEXT NOT NULL"),
    ("measured_utc", "TEXT NOT NULL"),
    ("anchor_row_pixels", "REAL"),
    ("anchor_fraction_pixels", "REAL"),
    ("anchor_confidence", "REAL NOT NULL"),
    ("anchor_reason", "TEXT"),
    ("anchor_error_rows", "REAL"),
    ("motion_px", "REAL NOT NULL"),
    ("motion_share_2pct", "REAL"),
    ("motion_share_6pct", "REAL"),
    ("motion_share_10pct", "REAL"),
    ("saturated_share", "REAL NOT NULL"),
    ("dark_share", "REAL NOT NULL"),
    ("sharpness_rs", "REAL NOT NULL"),
    ("sharpness_gs", "REAL NOT NULL"),
    ("flags_json", "TEXT NOT NULL"),
)
QA_SCHEMA = (
    "CREATE TABLE IF NOT EXISTS qa ("
    + ", ".join(f"{name} {kind}" for name, kind in QA_COLUMNS)
    + ") STRICT"
)


def write_qa(session_dir: Path, rows: list[dict[str, Any]]) -> None:
    """Replace the session's QA rows with ``rows`` (keys: ``QA_COLUMNS``, ``flags`` a list)."""
    names = [name for name, _ in QA_COLUMNS]
    values = [
        [json.dumps(row["flags"]) if n == "flags_json" else row[n] for n in names] for row in rows
    ]
    db = sqlite3.connect(session_dir / MANIFEST_FILE, isolation_level=None, timeout=30)
    try:
        db.execute("BEGIN IMMEDIATE")
        db.execute("DROP TABLE IF EXISTS qa")
        db.execute(QA_SCHEMA)
        db.executemany(
            f"INSERT INTO qa ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})", values
        )
        db.execute("COMMIT")
    except BaseException:
        if db.in_transaction:
            db.execute("ROLLBACK")
        raise
    finally:
        db.close()


def _row_problem(row: dict[str, Any]) -> str | None:
    """What no QA run writes in a ``qa`` row (a non-finite number, flags not a list of
    names), or None; decodes ``flags_json`` into ``flags`` on the way."""
    for name, kind in QA_COLUMNS:
        value = row[name]
        if kind.startswith("REAL") and value is not None and not math.isfinite(value):
            return f"{name} is {value}"
    try:
        flags = json.loads(row.pop("flags_json"))
    except (ValueError, RecursionError):
        flags = None
    if not isinstance(flags, list) or not all(isinstance(f, str) for f in flags):
        return f"flags_json is not a list of flags: {shown(flags)}"
    row["flags"] = flags
    return None


def read_qa(session_dir: Path) -> dict[int, dict[str, Any]]:
    """The session's QA rows by pair index (``flags`` decoded); empty if QA never ran.

    A ``qa`` table no QA run wrote (other columns, not STRICT, bad values) raises
    ``SessionFormatError``: a new ``rig qa session`` run replaces it.
    """
    path = session_dir / MANIFEST_FILE
    names = [name for name, _ in QA_COLUMNS]
    fix = f"run `rig qa session {session_dir}` again to replace it"
    try:
        db = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    except sqlite3.Error as error:
        raise SessionFormatError(f"cannot open the manifest {path}: {error}") from None
    try:
        tables = {row[1]: row[5] for row in db.execute("PRAGMA table_list")}
        if "qa" not in tables:
            return {}
        columns = [row[1] for row in db.execute("PRAGMA table_info(qa)")]
        if columns != names or not tables["qa"]:
            raise SessionFormatError(f"{path}: the qa table is not one QA writes; {fix}")
        out = {}
        for values in db.execute(f"SELECT {', '.join(names)} FROM qa ORDER BY pair_index"):
            row = dict(zip(names, values, strict=True))
            problem = _row_problem(row)
            if problem:
                raise SessionFormatError(f"{path}: qa row {row['pair_index']}: {problem}; {fix}")
            out[row["pair_index"]] = row
        return out
    except sqlite3.Error as error:
        raise SessionFormatError(f"{path}: cannot read the qa table: {error}; {fix}") from None
    finally:
        db.close()
