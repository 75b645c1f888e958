"""The reader side of recorded sessions: list, open, iterate pairs, verify, repair.

Everything here works from the files alone, with or without a daemon running. The
manifest is opened read-only; only ``repair`` changes anything, and it only ever moves
files that no manifest row references into ``orphans/``.

A session may come from another machine, so nothing in it is trusted: session.json and the
manifest are checked when a session is opened (``SessionFormatError`` names the file, the
value and the fix), every path a session names goes through ``capture_sessions.paths``
(inside the session, no symbolic link followed), and ``read_recorded`` hands out a pair's
file only as the manifest recorded it (size and crc32).
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import sqlite3
import stat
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
    PairRecord,
    crc32_column,
    data_columns,
    path_key,
    size_column,
)
from .names import BadNameError, shown, validate_name
from .paths import (
    SessionFileError,
    UnsafePathError,
    check_beneath,
    move_beneath,
    read_beneath,
    walk_beneath,
)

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
_MANIFEST_FILES = tuple(name for name in _KNOWN_TOP_LEVEL if name.startswith(MANIFEST_FILE))
_NOTICE_KINDS = {"orphan", "no stop record", "running", "stop record"}
MAX_SESSION_JSON_BYTES = 16 << 20  # the recorder's are a few kB (a calibration snapshot)
RESTORE = "restore it from the session's original copy"
MAX_ABS_FLOAT = 1e15  # a pair record's numbers (us: 31 years); beyond, no recorder wrote it
MAX_IMAGE_SIDE_PX = 65_535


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
    """Open the manifest read-only; ``SessionFormatError`` if it is absent or unreadable.

    The manifest and its ``-wal``/``-shm``/``-journal`` files must be regular files: SQLite
    opens them by name, and would read and write through a symbolic link.
    """
    path = session_dir / MANIFEST_FILE
    for name in _MANIFEST_FILES:
        try:
            mode = os.lstat(session_dir / name).st_mode
        except OSError:
            continue
        if not stat.S_ISREG(mode):
            kind = "a symbolic link" if stat.S_ISLNK(mode) else "not a regular file"
            raise SessionFormatError(
                f"{session_dir / name} is {kind}: SQLite would read and write through it; "
                "replace it with the file it stands for"
            )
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


def _load_session_json(session_dir: Path) -> dict[str, Any]:
    """session.json as a dict of a readable schema version; ``SessionFormatError`` if not."""
    path = session_dir / SESSION_FILE
    try:
        data = read_beneath(session_dir, SESSION_FILE, SESSION_FILE, MAX_SESSION_JSON_BYTES)
        record = json.loads(data.decode())
    except (ValueError, RecursionError) as exc:  # SessionFileError, UnicodeError, JSON errors
        raise SessionFormatError(f"cannot read {path}: {exc}; {RESTORE}") from None
    if not isinstance(record, dict) or record.get("schema_version") not in READABLE_SCHEMA_VERSIONS:
        version = record.get("schema_version") if isinstance(record, dict) else None
        raise SessionFormatError(
            f"{path} has schema version {shown(version)}; this software reads versions "
            f"{', '.join(map(str, READABLE_SCHEMA_VERSIONS))}"
        )
    return record


def _stop_problem(stop: object) -> str | None:
    """What makes a stop record unusable, or None (``null`` is fine: no stop record)."""
    if stop is None:
        return None
    if (
        isinstance(stop, dict)
        and isinstance(stop.get("end_reason"), str)
        and isinstance(stop.get("ended_normally"), bool)
        and type(stop.get("pairs_recorded")) is int
        and stop["pairs_recorded"] >= 0
    ):
        return None
    return (
        f"is {shown(stop)}, not null or an object with end_reason (text), ended_normally "
        "(true/false) and pairs_recorded (a count)"
    )


def _record_problems(record: dict[str, Any], dir_name: str) -> list[str]:
    """What in a session.json document readers cannot use, each with its fix."""
    problems = []
    try:
        validate_name(dir_name, "session id")
        id_fix = f"the session id is the directory name: set it to {dir_name!r}"
    except BadNameError:
        id_fix = RESTORE
    fixes = {"session_id": id_fix, "scene": "set it to the scene name the session was recorded as"}
    for key, fix in fixes.items():
        try:
            validate_name(record.get(key), key.replace("_", " "))
        except BadNameError as exc:
            problems.append(f'"{key}": {exc}; {fix}')
    start = record.get("start")
    if not isinstance(start, dict) or not isinstance(start.get("time_utc"), str):
        problems.append(
            f'"start" is {shown(start)}, not an object with the text "time_utc"; {RESTORE}'
        )
    stop_problem = _stop_problem(record.get("stop"))
    if stop_problem:
        problems.append(
            f'"stop" {stop_problem}; {RESTORE}, or set it to null (the manifest\'s stop event '
            "is read then)"
        )
    return problems


def _read_session_json(session_dir: Path) -> dict[str, Any]:
    """Load and check session.json; ``SessionFormatError`` naming the file, value and fix."""
    record = _load_session_json(session_dir)
    problems = _record_problems(record, session_dir.name)
    if problems:
        raise SessionFormatError(f"{session_dir / SESSION_FILE}: {problems[0]}")
    return record


def _schema_problems(db: sqlite3.Connection) -> list[str]:
    """Differences between the manifest's tables and the schema this software writes
    (columns, their types and NOT NULL, and STRICT, which makes SQLite enforce the types)."""
    reference = sqlite3.connect(":memory:")
    reference.executescript(MANIFEST_SCHEMA)
    strict = {row[1]: row[5] for row in db.execute("PRAGMA table_list")}
    problems = []
    for (table,) in reference.execute("SELECT name FROM sqlite_master WHERE type='table'"):
        want = [row[1:4] for row in reference.execute(f"PRAGMA table_info({table})")]
        have = [row[1:4] for row in db.execute(f"PRAGMA table_info({table})")]
        if not have:
            problems.append(f"manifest: table {table!r} is missing")
        elif have != want:
            problems.append(f"manifest: table {table!r} has columns {have}, expected {want}")
        elif not strict.get(table):
            problems.append(f"manifest: table {table!r} is not STRICT (its types are unchecked)")
    reference.close()
    return problems


def _row_problem(record: dict[str, Any]) -> str | None:
    """What makes a ``pairs`` row's values unusable (a non-finite or absurd number, an image
    size no camera has), or None."""
    try:
        PairRecord(**record)
    except (TypeError, ValueError) as exc:
        return str(exc)
    for key, value in record.items():
        if isinstance(value, float) and abs(value) > MAX_ABS_FLOAT:
            return f"{key} is {value}, beyond +-{MAX_ABS_FLOAT:g}"
    if not (0 < record["width"] <= MAX_IMAGE_SIDE_PX and 0 < record["height"] <= MAX_IMAGE_SIDE_PX):
        return f"the image size is {record['width']}x{record['height']} px"
    return None


@dataclass(frozen=True)
class RecordedFile:
    """A file of a pair as its manifest row names it: path, size and crc32 (None: not set)."""

    pair_index: int
    role: str
    rel_path: str
    size_bytes: int | None
    crc32: int | None

    @property
    def what(self) -> str:
        """How messages name the path: ``pair 3 rs_path``."""
        return f"pair {self.pair_index} {path_key(self.role)}"


def read_recorded(session_dir: Path, recorded: RecordedFile) -> bytes:
    """The file's bytes, if it is inside the session (no link followed) and still the size
    and crc32 the manifest recorded; else ``SessionFileError`` saying which and why."""
    data = read_beneath(session_dir, recorded.rel_path, recorded.what, recorded.size_bytes)
    name = f"{recorded.what} {shown(recorded.rel_path)}"
    if len(data) != recorded.size_bytes:
        raise SessionFileError(
            f"{name} is {len(data)} bytes, the manifest says {recorded.size_bytes} "
            "(truncated or overwritten)"
        )
    if zlib.crc32(data) != recorded.crc32:
        raise SessionFileError(f"{name}: its crc32 differs from the manifest's (altered since)")
    return data


class SessionReader:
    """Read access to one session directory (session.json plus the manifest)."""

    def __init__(self, session_dir: Path) -> None:
        """Open ``session_dir``; raises ``SessionFormatError`` if it is not a usable session."""
        self.session_dir = session_dir
        self.record: dict[str, Any] = _read_session_json(session_dir)
        self.session_id: str = self.record["session_id"]
        self._manifest = session_dir / MANIFEST_FILE
        db = _connect_read_only(session_dir)
        try:
            problems = _schema_problems(db)
        except sqlite3.Error as exc:
            problems = [f"cannot read it: {exc}"]
        finally:
            db.close()
        if problems:
            raise SessionFormatError(f"{self._manifest}: {problems[0]}; {RESTORE}")

    def _bad_manifest(self, problem: str) -> SessionFormatError:
        """The error for a manifest this software cannot use."""
        return SessionFormatError(f"{self._manifest}: {problem}; {RESTORE}")

    def pairs(self) -> Iterator[dict[str, Any]]:
        """The pair records (same keys as ``PairRecord.as_json()``), ordered by pair_index.

        A row whose values no recorder writes (a non-finite time) raises
        ``SessionFormatError``. Paths are as recorded: open files with ``read_recorded``.
        """
        query = f"SELECT {', '.join(PAIR_RECORD_KEYS)} FROM pairs ORDER BY pair_index"
        for row in self._query(query):
            record = dict(zip(PAIR_RECORD_KEYS, row, strict=True))
            problem = _row_problem(record)
            if problem:
                raise self._bad_manifest(f"pair {record['pair_index']}: {problem}")
            yield record

    def files(self) -> dict[int, dict[str, RecordedFile]]:
        """Each pair's files as its row records them, by pair index and role (no raw: absent)."""
        columns = ["pair_index"] + [
            column(role) for role in FILE_ROLES for column in (path_key, size_column, crc32_column)
        ]
        out: dict[int, dict[str, RecordedFile]] = {}
        for values in self._query(f"SELECT {', '.join(columns)} FROM pairs"):
            row = dict(zip(columns, values, strict=True))
            out[row["pair_index"]] = {
                role: RecordedFile(
                    row["pair_index"],
                    role,
                    row[path_key(role)],
                    row[size_column(role)],
                    row[crc32_column(role)],
                )
                for role in FILE_ROLES
                if row[path_key(role)] is not None
            }
        return out

    def pair_count(self) -> int:
        """Number of committed pairs."""
        return self._rows("SELECT COUNT(*) AS n FROM pairs")[0]["n"]

    def drops(self) -> list[dict[str, Any]]:
        """Dropped triggers: rs_trigger_index, anchor_slot, reason, detail, host_time_ns."""
        return self._rows(f"SELECT {', '.join(data_columns('drops'))} FROM drops ORDER BY id")

    def events(self) -> list[dict[str, Any]]:
        """Session events: host_time_ns, kind and detail (decoded JSON), in order."""
        events = []
        for row in self._rows("SELECT id, host_time_ns, kind, detail_json FROM events ORDER BY id"):
            detail = _json_object(row["detail_json"])
            if detail is None:
                raise self._bad_manifest(
                    f"event {row['id']} ({shown(row['kind'])}) has detail_json "
                    f"{shown(row['detail_json'])}, not a JSON object"
                )
            events.append(
                {"host_time_ns": row["host_time_ns"], "kind": row["kind"], "detail": detail}
            )
        return events

    def stop_record(self) -> dict[str, Any] | None:
        """The stop record from session.json, else the last ``stop`` event of the manifest."""
        if self.record.get("stop"):
            return self.record["stop"]
        stops = [e["detail"] for e in self.events() if e["kind"] == "stop"]
        if stops and _stop_problem(stops[-1]):
            raise self._bad_manifest(f"the stop event {_stop_problem(stops[-1])}")
        return stops[-1] if stops else None

    def status(self) -> str:
        """The end reason, ``running`` or ``crashed (no stop record)``."""
        stop = self.stop_record()
        if stop is not None:
            return stop["end_reason"]
        return RUNNING if is_running(self.session_dir) else CRASHED

    def _query(self, sql: str) -> Iterator[tuple[Any, ...]]:
        """The rows of a read-only query; ``SessionFormatError`` if SQLite cannot read them."""
        db = _connect_read_only(self.session_dir)
        try:
            yield from db.execute(sql)
        except sqlite3.Error as exc:
            raise self._bad_manifest(f"cannot read it: {exc}") from None
        finally:
            db.close()

    def _rows(self, sql: str) -> list[dict[str, Any]]:
        """Run a read-only query and return rows as dicts."""
        db = _connect_read_only(self.session_dir)
        try:
            cursor = db.execute(sql)
            names = [d[0] for d in cursor.description]
            return [dict(zip(names, row, strict=True)) for row in cursor]
        except sqlite3.Error as exc:
            raise self._bad_manifest(f"cannot read it: {exc}") from None
        finally:
            db.close()


def _json_object(text: object) -> dict[str, Any] | None:
    """``text`` decoded if it is a JSON object, else None."""
    try:
        value = json.loads(text) if isinstance(text, str) else None
    except (ValueError, RecursionError):
        return None
    return value if isinstance(value, dict) else None


def _is_session_dir(path: Path) -> bool:
    """Whether ``path`` holds a session.json (False for names the OS refuses: NUL, too long)."""
    try:
        return (path / SESSION_FILE).is_file()
    except (OSError, ValueError):
        return False


def find_session(
    ref: str | os.PathLike[str], data_root: str | os.PathLike[str] | None = None
) -> Path:
    """The directory of a session given by directory path, or by id under ``data_root``."""
    path = Path(ref)
    if _is_session_dir(path):
        return path
    text = os.fspath(ref)
    if data_root is not None and "/" not in text and "\\" not in text:
        candidate = Path(data_root) / validate_name(text, "session id")
        if _is_session_dir(candidate):
            return candidate
    where = f"no session with that id under {data_root}" if data_root else "no data root given"
    raise SessionNotFoundError(
        f"session {shown(text)} not found: it is not a session directory (no {SESSION_FILE}) "
        f"and {where}. `rig session list --config CONFIG` shows the sessions under the rig's "
        "data root; give a session directory, or an id with --data-root DIR."
    )


def open_session(
    ref: str | os.PathLike[str], data_root: str | os.PathLike[str] | None = None
) -> SessionReader:
    """Open a session by directory path, or by session id under ``data_root``."""
    return SessionReader(find_session(ref, data_root))


def list_sessions(data_root: str | os.PathLike[str]) -> list[SessionSummary]:
    """Every session directory under ``data_root``, oldest first (ids sort by start time)."""
    root = Path(data_root)
    if not root.is_dir():
        raise SessionNotFoundError(f"data root {root} does not exist or is not a directory")
    summaries = []
    for path in sorted(p for p in root.iterdir() if _is_session_dir(p)):
        try:
            reader = SessionReader(path)
            summaries.append(
                SessionSummary(
                    reader.session_id,
                    reader.record["scene"],
                    reader.record["start"]["time_utc"],
                    reader.pair_count(),
                    reader.status(),
                    path,
                )
            )
        except SessionFormatError as exc:
            summaries.append(SessionSummary(path.name, "", "", 0, f"unreadable: {exc}", path))
    return summaries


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


def _file_problem(
    session_dir: Path, recorded: RecordedFile, expected: tuple[int, int, tuple[int, ...]] | None,
    checksums: bool, decode: bool,
) -> str | None:  # fmt: skip
    """``kind: detail`` of what is wrong with one recorded file (its path already checked)."""
    rel_path = recorded.rel_path
    label = f"{rel_path} (pair {recorded.pair_index} {recorded.role})"
    try:
        info = os.lstat(session_dir / rel_path)
    except FileNotFoundError:
        return f"missing: {label}"
    except OSError as exc:
        return f"unreadable: {label}: {exc.strerror}"
    if not stat.S_ISREG(info.st_mode):
        return f"unreadable: {label} is not a regular file"
    if info.st_size != recorded.size_bytes:
        return (
            f"size: {rel_path} is {info.st_size} bytes, the manifest says "
            f"{recorded.size_bytes} (truncated or overwritten)"
        )
    if checksums:
        try:
            data = read_beneath(session_dir, rel_path, recorded.what)
        except SessionFileError as exc:
            return f"unreadable: {label}: {exc}"
        if zlib.crc32(data) != recorded.crc32:
            return f"checksum: {rel_path} crc32 differs from the manifest"
    image_problem = _check_image(session_dir / rel_path, expected, decode)
    return f"unreadable: {rel_path} {image_problem}" if image_problem else None


def _check_pairs(
    session_dir: Path, db: sqlite3.Connection, session_id: str, checksums: bool, decode: bool
) -> tuple[int, list[str], set[str]]:
    """Check every manifest row's values and files; return (rows, problems, referenced paths).

    A file several rows share (the raw RS frame of one trigger, schema version 2) is read
    once; every row must give it the same size and crc32.
    """
    file_columns = [
        column(role) for role in FILE_ROLES for column in (path_key, size_column, crc32_column)
    ]
    extra = [c for c in file_columns if c not in PAIR_RECORD_KEYS]
    columns = [*PAIR_RECORD_KEYS, *extra]
    problems: list[str] = []
    referenced: set[str] = set()
    checked: dict[str, tuple[int, int]] = {}  # relative path: (size, crc32) already checked
    n_rows = 0
    query = f"SELECT {', '.join(columns)} FROM pairs ORDER BY pair_index"
    for values in db.execute(query):
        row = dict(zip(columns, values, strict=True))
        index = row["pair_index"]
        if index != n_rows:
            problems.append(f"manifest: pair_index jumps from {n_rows - 1} to {index}")
        n_rows = index + 1
        row_problem = _row_problem({key: row[key] for key in PAIR_RECORD_KEYS})
        if row_problem:
            problems.append(f"manifest: pair {index}: {row_problem}")
        if row["session_id"] != session_id:
            problems.append(f"manifest: pair {index} belongs to session {shown(row['session_id'])}")
        for role in FILE_ROLES:
            rel_path = row[path_key(role)]
            if rel_path is None:
                if role not in RAW_ROLES:
                    problems.append(f"manifest: pair {index} has no {role}_path")
                continue
            try:
                check_beneath(session_dir, rel_path, f"pair {index} {path_key(role)}")
            except UnsafePathError as exc:
                problems.append(f"manifest: {exc}")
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
            expected = None
            if role not in RAW_ROLES:  # raw frames have their own size, not in the record
                expected = (row["width"], row["height"], ROLE_CHANNELS[role])
            problem = _file_problem(
                session_dir, RecordedFile(index, role, rel_path, *recorded), expected,
                checksums, decode,
            )  # fmt: skip
            if problem:
                problems.append(problem)
    return n_rows, problems, referenced


def _event_problems(db: sqlite3.Connection) -> list[str]:
    """Events whose ``detail_json`` is not a JSON object."""
    return [
        f"manifest: event {event_id} ({shown(kind)}) has detail_json {shown(text)}, not a "
        "JSON object"
        for event_id, kind, text in db.execute("SELECT id, kind, detail_json FROM events")
        if _json_object(text) is None
    ]


def _scan(session_dir: Path, referenced: set[str]) -> tuple[list[str], list[str]]:
    """(orphans, links): files no manifest row references (temp files, uncommitted pairs,
    strays), and the symbolic links in the session (none is ever followed)."""
    orphans, links = [], []
    for entry in sorted(os.scandir(session_dir), key=lambda e: e.name):
        if entry.is_symlink():
            links.append(entry.name)
        elif entry.name not in _KNOWN_TOP_LEVEL:
            orphans.append(entry.name)
    for sub in (PAIRS_DIR, RAW_DIR):
        for rel_path, is_link in walk_beneath(session_dir, sub):
            if is_link:
                links.append(rel_path)
            elif rel_path not in referenced:
                orphans.append(rel_path)
    return orphans, links


def _link_problem(session_dir: Path, rel_path: str) -> str:
    """The ``symlink:`` problem of a link in the session."""
    target = os.readlink(session_dir / rel_path)
    return (
        f"symlink: {shown(rel_path)} -> {shown(target)} (a session holds no symbolic links "
        "and nothing reads through one; replace it with what it points to, or remove it)"
    )


def verify(
    session_dir: str | os.PathLike[str], *, checksums: bool = True, decode_images: bool = False
) -> VerifyReport:
    """Check a session without changing it: session.json, the manifest (schema, values,
    events), every pair's files, orphans and symbolic links.

    ``checksums`` re-reads every file to compare its crc32; ``decode_images`` also decodes
    every image (slow on big sessions). A crashed session (no stop record) is reported but
    still ok if all recorded pairs are intact.
    """
    session_dir = Path(session_dir)
    problems: list[str] = []
    try:
        record = _load_session_json(session_dir)
    except SessionFormatError as exc:
        problems.append(f"session.json: {exc}")
        record = {}
    record_problems = _record_problems(record, session_dir.name) if record else []
    if record_problems:
        problems += [f"session.json: {problem}" for problem in record_problems]
        record = {}
    session_id = record.get("session_id", session_dir.name)
    if record and session_id != session_dir.name:
        problems.append(
            f"session.json: session_id {session_id!r} but the directory is "
            f"{shown(session_dir.name)}"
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
                problems += pair_problems + _event_problems(db)
                orphans, links = _scan(session_dir, referenced)
                problems += [_link_problem(session_dir, link) for link in links]
                if running:
                    problems.append("running: a recorder is writing; orphan check skipped")
                    orphans = []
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
    if stop and stop["pairs_recorded"] != n_pairs:
        kind = "manifest" if stop["pairs_recorded"] > n_pairs else "stop record"
        problems.append(
            f"{kind}: the stop record says {stop['pairs_recorded']} pairs, the manifest has "
            f"{n_pairs}"
        )
    ok = not any(p.split(":", 1)[0] not in _NOTICE_KINDS for p in problems)
    return VerifyReport(session_dir, ok, n_pairs, status, problems, orphans)


def repair(session_dir: str | os.PathLike[str]) -> list[str]:
    """Move every orphan file into ``orphans/`` (same relative path); return what moved.

    Never touches a file the manifest references, and never a symbolic link or anything
    through one (verify lists links; a person decides). Refuses while a recorder is
    writing, and moves nothing if the manifest cannot be read (it would not know what is
    recorded) or ``orphans`` is a link.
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
    except sqlite3.Error as exc:
        raise SessionFormatError(f"nothing moved: cannot read the manifest: {exc}") from exc
    finally:
        db.close()
    orphans_dir = session_dir / ORPHANS_DIR
    if orphans_dir.is_symlink():
        raise SessionFormatError(
            f"nothing moved: {orphans_dir} is a symbolic link to {shown(os.readlink(orphans_dir))};"
            " repair moves files into the session's own folder only: replace the link with one"
        )
    orphans, _ = _scan(session_dir, referenced)
    moved = []
    for rel_path in orphans:
        try:
            move_beneath(session_dir, rel_path, f"{ORPHANS_DIR}/{rel_path}", "orphan")
        except UnsafePathError:
            continue  # a name with control characters: verify lists it, a person moves it
        moved.append(rel_path)
    return moved
