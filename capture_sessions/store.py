"""The reader side of recorded sessions: list, open, iterate pairs, verify, repair.

Everything here works from the files alone, with or without a daemon running. The
manifest is opened read-only; only ``repair`` changes anything, and it only ever moves
files that no manifest row references into ``orphans/``.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import sqlite3
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .format import (
    FILE_ROLES,
    MANIFEST_FILE,
    MANIFEST_SCHEMA,
    ORPHANS_DIR,
    PAIR_RECORD_KEYS,
    PAIRS_DIR,
    RAW_DIR,
    RAW_ROLES,
    READABLE_SCHEMA_VERSIONS,
    ROLE_CHANNELS,
    SESSION_FILE,
    crc32_column,
    data_columns,
    path_key,
    size_column,
)
from .names import validate_name

RUNNING = "running"
CRASHED = "crashed (no stop record)"
_KNOWN_TOP_LEVEL = {
    SESSION_FILE,
    MANIFEST_FILE,
    MANIFEST_FILE + "-wal",
    MANIFEST_FILE + "-shm",
    MANIFEST_FILE + "-journal",
    PAIRS_DIR,
    RAW_DIR,
    ORPHANS_DIR,
}
_NOTICE_KINDS = {"orphan", "no stop record", "running", "stop record"}
_CRC_CHUNK_BYTES = 1 << 20


class SessionNotFoundError(LookupError):
    """No session matches the given id or directory."""


class SessionFormatError(ValueError):
    """A session's session.json or manifest cannot be read as a session of this version."""


class SessionInUseError(RuntimeError):
    """A recorder is still writing the session (it holds the session lock)."""


@dataclass(frozen=True)
class SessionSummary:
    """One line of ``list_sessions``: what a session is and how it ended."""

    session_id: str
    scene: str
    start_time_utc: str
    pairs: int
    status: str  # the end reason, "running", "crashed (no stop record)" or "unreadable: ..."
    path: Path


@dataclass(frozen=True)
class VerifyReport:
    """Result of ``verify``.

    ``ok`` is True when the manifest is readable and every recorded pair's files are present
    and intact. ``problems`` lists every finding as ``"<kind>: <detail>"``, including ones
    that do not affect ``ok`` (orphan files, a missing stop record after a crash).
    """

    session_dir: Path
    ok: bool
    pairs_checked: int
    status: str
    problems: list[str] = field(default_factory=list)
    orphans: list[str] = field(default_factory=list)  # relative paths ``repair`` would move


def is_running(session_dir: Path) -> bool:
    """True while a recorder holds the session's lock (released even on SIGKILL)."""
    try:
        fd = os.open(session_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            return True
        raise
    finally:
        os.close(fd)
    return False


def _connect_read_only(session_dir: Path) -> sqlite3.Connection:
    """Open the manifest read-only; ``SessionFormatError`` if it is absent or unreadable."""
    path = session_dir / MANIFEST_FILE
    if not path.is_file():
        raise SessionFormatError(f"{path} is missing")
    try:
        db = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        version = db.execute("PRAGMA user_version").fetchone()[0]
    except sqlite3.Error as exc:
        raise SessionFormatError(f"cannot open the manifest {path}: {exc}") from exc
    if version not in READABLE_SCHEMA_VERSIONS:
        db.close()
        raise SessionFormatError(
            f"{path} has manifest schema version {version}; this software reads versions "
            f"{', '.join(map(str, READABLE_SCHEMA_VERSIONS))}"
        )
    return db


def _read_session_json(session_dir: Path) -> dict[str, Any]:
    """Load session.json; ``SessionFormatError`` naming the file if it is unusable."""
    path = session_dir / SESSION_FILE
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SessionFormatError(f"cannot read {path}: {exc}") from exc
    if not isinstance(record, dict) or record.get("schema_version") not in READABLE_SCHEMA_VERSIONS:
        version = record.get("schema_version") if isinstance(record, dict) else None
        raise SessionFormatError(
            f"{path} has schema version {version!r}; this software reads versions "
            f"{', '.join(map(str, READABLE_SCHEMA_VERSIONS))}"
        )
    return record


class SessionReader:
    """Read access to one session directory (session.json plus the manifest)."""

    def __init__(self, session_dir: Path) -> None:
        """Open ``session_dir``; raises ``SessionFormatError`` if it is not a session."""
        self.session_dir = session_dir
        self.record: dict[str, Any] = _read_session_json(session_dir)
        self.session_id: str = self.record["session_id"]
        _connect_read_only(session_dir).close()

    def pairs(self) -> Iterator[dict[str, Any]]:
        """The pair records (same keys as ``PairRecord.as_json()``), ordered by pair_index."""
        db = _connect_read_only(self.session_dir)
        try:
            query = f"SELECT {', '.join(PAIR_RECORD_KEYS)} FROM pairs ORDER BY pair_index"
            for row in db.execute(query):
                yield dict(zip(PAIR_RECORD_KEYS, row, strict=True))
        finally:
            db.close()

    def pair_count(self) -> int:
        """Number of committed pairs."""
        db = _connect_read_only(self.session_dir)
        try:
            return db.execute("SELECT COUNT(*) FROM pairs").fetchone()[0]
        finally:
            db.close()

    def drops(self) -> list[dict[str, Any]]:
        """Dropped triggers: rs_trigger_index, anchor_slot, reason, detail, host_time_ns."""
        return self._rows(f"SELECT {', '.join(data_columns('drops'))} FROM drops ORDER BY id")

    def events(self) -> list[dict[str, Any]]:
        """Session events: host_time_ns, kind and detail (decoded JSON), in order."""
        rows = self._rows("SELECT host_time_ns, kind, detail_json FROM events ORDER BY id")
        return [
            {
                "host_time_ns": r["host_time_ns"],
                "kind": r["kind"],
                "detail": json.loads(r["detail_json"]),
            }
            for r in rows
        ]

    def stop_record(self) -> dict[str, Any] | None:
        """The stop record from session.json, else the last ``stop`` event of the manifest."""
        if self.record.get("stop"):
            return self.record["stop"]
        stops = [e["detail"] for e in self.events() if e["kind"] == "stop"]
        return stops[-1] if stops else None

    def status(self) -> str:
        """The end reason, ``running`` or ``crashed (no stop record)``."""
        stop = self.stop_record()
        if stop is not None:
            return stop["end_reason"]
        return RUNNING if is_running(self.session_dir) else CRASHED

    def _rows(self, sql: str) -> list[dict[str, Any]]:
        """Run a read-only query and return rows as dicts."""
        db = _connect_read_only(self.session_dir)
        try:
            cursor = db.execute(sql)
            names = [d[0] for d in cursor.description]
            return [dict(zip(names, row, strict=True)) for row in cursor]
        finally:
            db.close()


def open_session(
    ref: str | os.PathLike[str], data_root: str | os.PathLike[str] | None = None
) -> SessionReader:
    """Open a session by directory path, or by session id under ``data_root``."""
    path = Path(ref)
    if (path / SESSION_FILE).is_file():
        return SessionReader(path)
    text = os.fspath(ref)
    if data_root is not None and "/" not in text and "\\" not in text:
        candidate = Path(data_root) / validate_name(text, "session id")
        if (candidate / SESSION_FILE).is_file():
            return SessionReader(candidate)
    where = f"no session with that id under {data_root}" if data_root else "no data root given"
    raise SessionNotFoundError(
        f"session {text!r} not found: it is not a session directory (no {SESSION_FILE}) and "
        f"{where}. `rig session list --config CONFIG` shows the sessions under the rig's data "
        "root; give a session directory, or an id with --data-root DIR."
    )


def list_sessions(data_root: str | os.PathLike[str]) -> list[SessionSummary]:
    """Every session directory under ``data_root``, oldest first (ids sort by start time)."""
    root = Path(data_root)
    if not root.is_dir():
        raise SessionNotFoundError(f"data root {root} does not exist or is not a directory")
    summaries = []
    for path in sorted(p for p in root.iterdir() if (p / SESSION_FILE).is_file()):
        try:
            reader = SessionReader(path)
            start = reader.record.get("start") or {}
            summaries.append(
                SessionSummary(
                    reader.session_id,
                    reader.record.get("scene", ""),
                    start.get("time_utc", ""),
                    reader.pair_count(),
                    reader.status(),
                    path,
                )
            )
        except (SessionFormatError, sqlite3.Error) as exc:
            summaries.append(SessionSummary(path.name, "", "", 0, f"unreadable: {exc}", path))
    return summaries


def _file_crc32(path: Path) -> int:
    """crc32 (zlib) of the whole file."""
    crc = 0
    with path.open("rb") as f:
        while chunk := f.read(_CRC_CHUNK_BYTES):
            crc = zlib.crc32(chunk, crc)
    return crc


def _check_image(
    path: Path, expected: tuple[int, int, tuple[int, ...]] | None, decode: bool
) -> str | None:
    """Open (and optionally decode) ``path`` with OpenImageIO; return a problem or None."""
    import OpenImageIO as oiio

    image_in = oiio.ImageInput.open(str(path))
    if image_in is None:
        return f"cannot open as an image: {oiio.geterror()}"
    try:
        spec = image_in.spec()
        if expected is not None:
            width, height, channels = expected
            if (spec.width, spec.height) != (width, height) or spec.nchannels not in channels:
                return (
                    f"is {spec.width}x{spec.height}x{spec.nchannels}, the record says "
                    f"{width}x{height}x{'|'.join(map(str, channels))}"
                )
        if decode and image_in.read_image(oiio.UINT8) is None:
            return f"pixels unreadable: {image_in.geterror()}"
    finally:
        image_in.close()
    return None


def _schema_problems(db: sqlite3.Connection) -> list[str]:
    """Differences between the manifest's tables and the schema this software writes."""
    reference = sqlite3.connect(":memory:")
    reference.executescript(MANIFEST_SCHEMA)
    problems = []
    for (table,) in reference.execute("SELECT name FROM sqlite_master WHERE type='table'"):
        want = [row[1:4] for row in reference.execute(f"PRAGMA table_info({table})")]
        have = [row[1:4] for row in db.execute(f"PRAGMA table_info({table})")]
        if not have:
            problems.append(f"manifest: table {table!r} is missing")
        elif have != want:
            problems.append(f"manifest: table {table!r} has columns {have}, expected {want}")
    reference.close()
    return problems


def _check_pairs(
    session_dir: Path, db: sqlite3.Connection, session_id: str, checksums: bool, decode: bool
) -> tuple[int, list[str], set[str]]:
    """Check every manifest row's files; return (rows, problems, referenced paths).

    A file several rows share (the raw RS frame of one trigger, schema version 2) is read
    once; every row must give it the same size and crc32.
    """
    columns = ["pair_index", "session_id", "width", "height"] + [
        column(role) for role in FILE_ROLES for column in (path_key, size_column, crc32_column)
    ]
    problems: list[str] = []
    referenced: set[str] = set()
    checked: dict[str, tuple[int, int]] = {}  # relative path: (size, crc32) already checked
    root = session_dir.resolve()
    n_rows = 0
    query = f"SELECT {', '.join(columns)} FROM pairs ORDER BY pair_index"
    for values in db.execute(query):
        row = dict(zip(columns, values, strict=True))
        index = row["pair_index"]
        if index != n_rows:
            problems.append(f"manifest: pair_index jumps from {n_rows - 1} to {index}")
        n_rows = index + 1
        if row["session_id"] != session_id:
            problems.append(f"manifest: pair {index} belongs to session {row['session_id']!r}")
        for role in FILE_ROLES:
            rel_path = row[path_key(role)]
            if rel_path is None:
                if role not in RAW_ROLES:
                    problems.append(f"manifest: pair {index} has no {role}_path")
                continue
            referenced.add(rel_path)
            recorded = (row[size_column(role)], row[crc32_column(role)])
            if rel_path in checked:
                if checked[rel_path] != recorded:
                    problems.append(
                        f"manifest: pair {index} gives {rel_path} size/crc32 {recorded}, an "
                        f"earlier row {checked[rel_path]}"
                    )
                continue
            checked[rel_path] = recorded
            path = session_dir / rel_path
            if root not in path.resolve().parents:
                problems.append(f"manifest: pair {index} {role}_path {rel_path!r} is outside")
                continue
            if not path.is_file():
                problems.append(f"missing: {rel_path} (pair {index} {role})")
                continue
            size = path.stat().st_size
            if size != row[size_column(role)]:
                problems.append(
                    f"size: {rel_path} is {size} bytes, the manifest says "
                    f"{row[size_column(role)]} (truncated or overwritten)"
                )
                continue
            if checksums and _file_crc32(path) != row[crc32_column(role)]:
                problems.append(f"checksum: {rel_path} crc32 differs from the manifest")
                continue
            expected = None
            if role not in RAW_ROLES:  # raw frames have their own size, not in the record
                expected = (row["width"], row["height"], ROLE_CHANNELS[role])
            image_problem = _check_image(path, expected, decode)
            if image_problem:
                problems.append(f"unreadable: {rel_path} {image_problem}")
    return n_rows, problems, referenced


def _find_orphans(session_dir: Path, referenced: set[str]) -> list[str]:
    """Files no manifest row references (temp files, uncommitted pairs, strays)."""
    orphans = []
    for entry in sorted(session_dir.iterdir()):
        if entry.name not in _KNOWN_TOP_LEVEL:
            orphans.append(entry.name)
    for sub in (PAIRS_DIR, RAW_DIR):
        base = session_dir / sub
        if not base.is_dir():
            continue
        for dirpath, _, filenames in os.walk(base):
            for name in sorted(filenames):
                rel_path = (Path(dirpath) / name).relative_to(session_dir).as_posix()
                if rel_path not in referenced:
                    orphans.append(rel_path)
    return orphans


def verify(
    session_dir: str | os.PathLike[str], *, checksums: bool = True, decode_images: bool = False
) -> VerifyReport:
    """Check a session without changing it: manifest schema, every pair's files, orphans.

    ``checksums`` re-reads every file to compare its crc32; ``decode_images`` also decodes
    every image (slow on big sessions). A crashed session (no stop record) is reported but
    still ok if all recorded pairs are intact.
    """
    session_dir = Path(session_dir)
    problems: list[str] = []
    try:
        record = _read_session_json(session_dir)
    except SessionFormatError as exc:
        problems.append(f"session.json: {exc}")
        record = {}
    session_id = record.get("session_id", session_dir.name)
    if record and session_id != session_dir.name:
        problems.append(
            f"session.json: session_id {session_id!r} but the directory is {session_dir.name!r}"
        )
    running = is_running(session_dir)
    n_pairs = 0
    orphans: list[str] = []
    try:
        db = _connect_read_only(session_dir)
    except SessionFormatError as exc:
        problems.append(f"manifest: {exc}")
        db = None
    if db is not None:
        try:
            schema_problems = _schema_problems(db)
            problems += schema_problems
            if not schema_problems:
                n_pairs, pair_problems, referenced = _check_pairs(
                    session_dir, db, session_id, checksums, decode_images
                )
                problems += pair_problems
                if running:
                    problems.append("running: a recorder is writing; orphan check skipped")
                else:
                    orphans = _find_orphans(session_dir, referenced)
                    problems += [
                        f"orphan: {p} (not in the manifest; repair moves it to {ORPHANS_DIR}/)"
                        for p in orphans
                    ]
        except sqlite3.Error as exc:
            problems.append(f"manifest: cannot read: {exc}")
        finally:
            db.close()
    stop = record.get("stop")
    status = stop["end_reason"] if stop else (RUNNING if running else CRASHED)
    if record and not stop and not running:
        problems.append(
            f"no stop record: the recorder did not close (crash or power loss); "
            f"{n_pairs} pairs are recorded"
        )
    if stop and stop.get("pairs_recorded") != n_pairs:
        kind = "manifest" if stop.get("pairs_recorded", 0) > n_pairs else "stop record"
        problems.append(
            f"{kind}: the stop record says {stop.get('pairs_recorded')} pairs, the "
            f"manifest has {n_pairs}"
        )
    ok = not any(p.split(":", 1)[0] not in _NOTICE_KINDS for p in problems)
    return VerifyReport(session_dir, ok, n_pairs, status, problems, orphans)


def repair(session_dir: str | os.PathLike[str]) -> list[str]:
    """Move every orphan file into ``orphans/`` (same relative path); return what moved.

    Never touches a file the manifest references. Refuses while a recorder is writing, and
    moves nothing if the manifest cannot be read (it would not know what is recorded).
    """
    session_dir = Path(session_dir)
    if is_running(session_dir):
        raise SessionInUseError(
            f"{session_dir} is being recorded right now; stop the recorder before repair"
        )
    try:
        db = _connect_read_only(session_dir)
    except SessionFormatError as exc:
        raise SessionFormatError(f"nothing moved: {exc}") from exc
    try:
        schema_problems = _schema_problems(db)
        if schema_problems:
            raise SessionFormatError(f"nothing moved: {schema_problems[0]}")
        columns = ", ".join(path_key(role) for role in FILE_ROLES)
        referenced = {p for row in db.execute(f"SELECT {columns} FROM pairs") for p in row if p}
    finally:
        db.close()
    moved = []
    for rel_path in _find_orphans(session_dir, referenced):
        target = session_dir / ORPHANS_DIR / rel_path
        target.parent.mkdir(parents=True, exist_ok=True)
        suffix = 0
        while target.exists():
            suffix += 1
            target = target.with_name(f"{Path(rel_path).name}.{suffix}")
        os.rename(session_dir / rel_path, target)
        moved.append(rel_path)
    return moved
