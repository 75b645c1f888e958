"""The ``qa`` table of a session's manifest: where ``rig qa session`` keeps its results.

The table lives beside the recorded tables in ``manifest.sqlite`` and is the only thing QA
writes: the recorded rows (``pairs``, ``drops``, ``events``) are never touched, and the
manifest's schema version stays the recorder's (``verify`` checks only its own tables). A
run replaces the previous run's rows in one transaction; every row carries the QA version
it was measured with.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import Any

from capture_sessions.format import MANIFEST_FILE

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


def read_qa(session_dir: Path) -> dict[int, dict[str, Any]]:
    """The session's QA rows by pair index (``flags`` decoded); empty if QA never ran."""
    path = session_dir / MANIFEST_FILE
    db = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    try:
        has_table = db.execute(
            "SELECT 1 FROM sqlite_master WHERE type='table' AND name='qa'"
        ).fetchone()
        if not has_table:
            return {}
        cursor = db.execute("SELECT * FROM qa ORDER BY pair_index")
        names = [d[0] for d in cursor.description]
        out = {}
        for values in cursor:
            row = dict(zip(names, values, strict=True))
            row["flags"] = json.loads(row.pop("flags_json"))
            out[row["pair_index"]] = row
        return out
    finally:
        db.close()
