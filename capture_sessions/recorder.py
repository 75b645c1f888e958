"""The session recorder: registered RS/GS pairs to crash-safe files plus a SQLite manifest.

A session is a directory (layout in docs/dataset.md). Every image is encoded in memory,
written to ``<name>.tmp`` in its final directory, fsync'ed and renamed; the directory is
fsync'ed; only then does the manifest row commit (SQLite WAL, ``synchronous=FULL``). So a
crash at any instant can leave unreferenced files behind but never a manifest row whose
files are missing or truncated. Rows commit in ``pair_index`` order, so the manifest always
holds pairs ``0..n-1`` without gaps.

Images are baseline TIFF written by this module (see docs/decisions/0005): the metadata
travels in the standard ImageDescription tag as JSON, pixels are written from memory so
that a full disk raises ``ENOSPC`` here instead of inside an image library that reports
it unreliably.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import math
import numbers
import os
import queue
import secrets
import shutil
import sqlite3
import struct
import threading
import time
import zlib
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, wait
from dataclasses import dataclass, fields
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from .names import validate_name, validate_tags, validate_text

log = logging.getLogger(__name__)

SESSION_SCHEMA_VERSION = 1
MANIFEST_SCHEMA_VERSION = 1
IMAGE_METADATA_VERSION = 1
SESSION_FILE = "session.json"
MANIFEST_FILE = "manifest.sqlite"
PAIRS_DIR = "pairs"
RAW_DIR = "raw"
ORPHANS_DIR = "orphans"
RESERVE_FILE = "space.reserve"
TMP_SUFFIX = ".tmp"
IMAGE_EXT = "tif"
COMPRESSED_PAIR_DEFLATE_LEVEL = 1  # compress_pairs=True: deflate + predictor (0005: -27 %)
RAW_DEFLATE_LEVEL = None  # raw frames: uncompressed (0005: deflate cannot keep 60 pairs/s)
RESERVE_BYTES = 256 * 1024  # freed on disk full so the stop record can still be written
FILE_ROLES = ("rs", "gs", "raw_rs", "raw_gs")
_DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


class RecorderError(Exception):
    """The recorder cannot record (closed, stopped by an earlier error, write failure)."""


class DiskFullError(RecorderError):
    """The disk filled up; recording stopped and every committed pair is intact."""

    def __init__(self, message: str, needed_bytes: int | None, free_bytes: int | None) -> None:
        super().__init__(message)
        self.needed_bytes = needed_bytes
        self.free_bytes = free_bytes


@dataclass(frozen=True, kw_only=True)
class PairTiming:
    """What the daemon measured for one pair (everything except where and in which session).

    Times on the MCU clock are microseconds (float); ``host_time_ns`` is the host's
    ``time.time_ns()`` when the pair was assembled. Units per field: docs/dataset.md.
    """

    anchor_fraction: float
    anchor_row_output: float
    anchor_row_sensor: float
    gs_delay_us_commanded: float
    gs_delay_us_achieved: float
    rs_trigger_time_us: float
    gs_trigger_time_us: float
    rs_exposure_us: float
    gs_exposure_us: float
    line_time_us: float
    rs_frame_seq: int
    gs_frame_seq: int
    host_time_ns: int
    rs_trigger_index: int | None = None
    anchor_slot: int | None = None

    def __post_init__(self) -> None:
        for f in fields(PairTiming):
            value = getattr(self, f.name)
            if f.type == "float":
                if isinstance(value, bool) or not isinstance(value, numbers.Real):
                    raise TypeError(f"{f.name} must be a number, got {value!r}")
                if not math.isfinite(value):
                    raise ValueError(f"{f.name} must be finite, got {value!r}")
                object.__setattr__(self, f.name, float(value))
            elif f.type == "int" or value is not None:
                if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                    raise TypeError(f"{f.name} must be an int, got {value!r}")
                object.__setattr__(self, f.name, int(value))
        if not 0.0 <= self.anchor_fraction <= 1.0:
            raise ValueError(f"anchor_fraction must be in [0, 1], got {self.anchor_fraction}")


@dataclass(frozen=True, kw_only=True)
class PairRecord(PairTiming):
    """One recorded pair: the dataset's contract (same shape as ``pairs.jsonl`` lines)."""

    session_id: str
    pair_index: int
    rs_path: str
    gs_path: str
    width: int
    height: int
    calibration_id: str
    scene: str
    raw_rs_path: str | None = None
    raw_gs_path: str | None = None

    def as_json(self) -> dict[str, Any]:
        """The record as a JSON-ready dict: the contract keys in order, then the extras."""
        return {key: getattr(self, key) for key in PAIR_RECORD_KEYS + PAIR_RECORD_EXTRAS}


PAIR_RECORD_KEYS = (
    "session_id",
    "pair_index",
    "rs_path",
    "gs_path",
    "width",
    "height",
    "anchor_fraction",
    "anchor_row_output",
    "anchor_row_sensor",
    "gs_delay_us_commanded",
    "gs_delay_us_achieved",
    "rs_trigger_time_us",
    "gs_trigger_time_us",
    "rs_exposure_us",
    "gs_exposure_us",
    "line_time_us",
    "rs_frame_seq",
    "gs_frame_seq",
    "host_time_ns",
    "calibration_id",
    "scene",
)
PAIR_RECORD_EXTRAS = ("rs_trigger_index", "anchor_slot", "raw_rs_path", "raw_gs_path")

MANIFEST_SCHEMA = f"""
CREATE TABLE pairs (
    pair_index INTEGER PRIMARY KEY,
    session_id TEXT NOT NULL,
    rs_path TEXT NOT NULL,
    gs_path TEXT NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    anchor_fraction REAL NOT NULL,
    anchor_row_output REAL NOT NULL,
    anchor_row_sensor REAL NOT NULL,
    gs_delay_us_commanded REAL NOT NULL,
    gs_delay_us_achieved REAL NOT NULL,
    rs_trigger_time_us REAL NOT NULL,
    gs_trigger_time_us REAL NOT NULL,
    rs_exposure_us REAL NOT NULL,
    gs_exposure_us REAL NOT NULL,
    line_time_us REAL NOT NULL,
    rs_frame_seq INTEGER NOT NULL,
    gs_frame_seq INTEGER NOT NULL,
    host_time_ns INTEGER NOT NULL,
    calibration_id TEXT NOT NULL,
    scene TEXT NOT NULL,
    rs_trigger_index INTEGER,
    anchor_slot INTEGER,
    raw_rs_path TEXT,
    raw_gs_path TEXT,
    rs_bytes INTEGER NOT NULL,
    rs_crc32 INTEGER NOT NULL,
    gs_bytes INTEGER NOT NULL,
    gs_crc32 INTEGER NOT NULL,
    raw_rs_bytes INTEGER,
    raw_rs_crc32 INTEGER,
    raw_gs_bytes INTEGER,
    raw_gs_crc32 INTEGER
) STRICT;
CREATE TABLE drops (
    id INTEGER PRIMARY KEY,
    rs_trigger_index INTEGER,
    anchor_slot INTEGER,
    reason TEXT NOT NULL,
    detail TEXT NOT NULL,
    host_time_ns INTEGER NOT NULL
) STRICT;
CREATE TABLE events (
    id INTEGER PRIMARY KEY,
    host_time_ns INTEGER NOT NULL,
    kind TEXT NOT NULL,
    detail_json TEXT NOT NULL
) STRICT;
PRAGMA user_version = {MANIFEST_SCHEMA_VERSION};
"""
_PAIR_COLUMNS = (
    PAIR_RECORD_KEYS
    + PAIR_RECORD_EXTRAS
    + tuple(f"{role}_{what}" for role in FILE_ROLES for what in ("bytes", "crc32"))
)
_INSERT_PAIR = (
    f"INSERT INTO pairs ({', '.join(_PAIR_COLUMNS)}) VALUES ({', '.join('?' * len(_PAIR_COLUMNS))})"
)


# --- TIFF encoding -------------------------------------------------------------------------

_SHORT, _LONG, _ASCII = 3, 4, 2


def encode_tiff(
    image: np.ndarray, description: str, software: str, deflate_level: int | None
) -> tuple[list[Any], int]:
    """Baseline little-endian TIFF of an (H, W, 1|3) uint8 image in one strip.

    Returns the byte chunks to write (header+IFD, pixel strip) and their total length.
    ``deflate_level`` None writes uncompressed; otherwise Adobe deflate with the horizontal
    differencing predictor. ``description`` (ASCII) goes into ImageDescription.
    """
    height, width, channels = image.shape
    if deflate_level is None:
        strip: Any = memoryview(image).cast("B")
        compression = 1
    else:
        diff = image.copy()
        np.subtract(image[:, 1:], image[:, :-1], out=diff[:, 1:])  # wraps modulo 256
        strip = zlib.compress(diff, deflate_level)
        compression = 8
    entries: list[tuple[int, int, bytes]] = [
        (256, _LONG, struct.pack("<I", width)),
        (257, _LONG, struct.pack("<I", height)),
        (258, _SHORT, struct.pack(f"<{channels}H", *([8] * channels))),
        (259, _SHORT, struct.pack("<H", compression)),
        (262, _SHORT, struct.pack("<H", 2 if channels == 3 else 1)),  # RGB / BlackIsZero
        (270, _ASCII, description.encode("ascii") + b"\0"),
        (273, _LONG, b""),  # StripOffsets: filled in below
        (277, _SHORT, struct.pack("<H", channels)),
        (278, _LONG, struct.pack("<I", height)),
        (279, _LONG, struct.pack("<I", len(strip))),
        (284, _SHORT, struct.pack("<H", 1)),
        (305, _ASCII, software.encode("ascii", "replace") + b"\0"),
    ]
    if compression == 8:
        entries.append((317, _SHORT, struct.pack("<H", 2)))
    ifd_end = 8 + 2 + 12 * len(entries) + 4
    out_of_line = sum(len(p) + len(p) % 2 for _, _, p in entries if len(p) > 4)
    strip_offset = ifd_end + out_of_line
    header = bytearray(b"II*\0" + struct.pack("<IH", 8, len(entries)))
    extra = bytearray()
    for tag, type_, payload in entries:
        if tag == 273:
            payload = struct.pack("<I", strip_offset)
        count = len(payload) // {_SHORT: 2, _LONG: 4, _ASCII: 1}[type_]
        if len(payload) <= 4:
            header += struct.pack("<HHI", tag, type_, count) + payload.ljust(4, b"\0")
        else:
            header += struct.pack("<HHII", tag, type_, count, ifd_end + len(extra))
            extra += payload + b"\0" * (len(payload) % 2)
    header += struct.pack("<I", 0) + extra
    return [bytes(header), strip], len(header) + len(strip)


# --- small file helpers --------------------------------------------------------------------


def _write_atomic(path: Path, chunks: Sequence[Any]) -> tuple[int, int]:
    """Write ``chunks`` to ``path`` via ``path.tmp`` + fsync + rename; return (bytes, crc32).

    On any error the temporary file is removed and the error re-raised; the caller fsyncs
    the directory to make the rename durable.
    """
    tmp = path.with_name(path.name + TMP_SUFFIX)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
    size = crc = 0
    try:
        for chunk in chunks:
            view = memoryview(chunk).cast("B")
            crc = zlib.crc32(view, crc)
            while view:
                written = os.write(fd, view)
                view = view[written:]
                size += written
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        _unlink_quietly(tmp)
        raise
    os.close(fd)
    os.rename(tmp, path)
    return size, crc


def _unlink_quietly(path: Path) -> None:
    """Remove ``path`` if it exists, ignoring errors (cleanup after a failure)."""
    with contextlib.suppress(OSError):
        os.unlink(path)


def _fsync_dir(path: Path) -> None:
    """fsync a directory so renames and creations inside it are durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json_atomic(path: Path, document: Mapping[str, Any]) -> None:
    """Write ``document`` as JSON to ``path`` atomically (temp file, fsync, rename, dir fsync)."""
    text = json.dumps(document, indent=2, allow_nan=False) + "\n"
    tmp = path.with_name(path.name + TMP_SUFFIX)
    _unlink_quietly(tmp)
    _write_atomic(path, [text.encode()])
    _fsync_dir(path.parent)


def _free_bytes(path: Path) -> int | None:
    """Bytes available to this user on the file system holding ``path``."""
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def _mb(n_bytes: int | None) -> str:
    """Human-readable megabytes for error messages."""
    return "an unknown amount" if n_bytes is None else f"{n_bytes / 1e6:.2f} MB"


def _is_disk_full(exc: BaseException) -> bool:
    """True for ENOSPC/EDQUOT from the OS and SQLITE_FULL from SQLite."""
    if isinstance(exc, OSError):
        return exc.errno in _DISK_FULL_ERRNOS
    return isinstance(exc, sqlite3.Error) and getattr(exc, "sqlite_errorcode", None) == 13


def _utc_now_iso() -> str:
    """Current UTC time as ISO 8601 with microseconds and a Z suffix."""
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _check_json(value: Mapping[str, Any] | None, what: str) -> dict[str, Any]:
    """Return a JSON round-tripped copy of ``value``; refuse what JSON cannot hold."""
    if value is None:
        return {}
    try:
        return json.loads(json.dumps(dict(value), allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be JSON-serialisable (str/number/list/dict): {exc}") from exc


def _as_hwc(image: Any, what: str, channels: tuple[int, ...]) -> np.ndarray:
    """Check an image is uint8 (H, W[, C]) with C in ``channels``; return it as (H, W, C)."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        kind = getattr(image, "dtype", type(image).__name__)
        raise ValueError(f"{what} must be a uint8 numpy array, got {kind}")
    if image.ndim == 2 and 1 in channels:
        image = image[:, :, None]
    if image.ndim != 3 or image.shape[2] not in channels or 0 in image.shape:
        raise ValueError(f"{what} must be (H, W, C) with C in {channels}, got {image.shape}")
    return np.ascontiguousarray(image)


# --- the recorder --------------------------------------------------------------------------


@dataclass
class _Job:
    """One pair in flight: its final record, the images to write, the caller's future."""

    record: PairRecord
    images: list[tuple[str, str, np.ndarray, int | None]]  # role, relative path, image, level
    future: Future


class SessionRecorder:
    """Records one capture session; ``create`` it, ``submit``/``append`` pairs, ``close``.

    Pairs are encoded and written by ``writer_threads`` threads fed through a bounded queue
    (``submit`` blocks when ``queue_depth`` pairs are waiting: back-pressure, not loss); one
    committer thread makes the renames durable and commits the manifest rows in pair order,
    batching whatever is ready. Arrays passed to ``submit`` must not be modified until its
    future is done. All methods are thread-safe.
    """

    def __init__(
        self,
        session_dir: Path,
        record: dict[str, Any],
        lock_fd: int,
        writer_threads: int,
        queue_depth: int,
    ) -> None:
        """Internal: use ``SessionRecorder.create``."""
        self.session_dir = session_dir
        self.session_id: str = record["session_id"]
        self.raw: bool = record["raw"]
        self._pair_deflate_level = (
            COMPRESSED_PAIR_DEFLATE_LEVEL if record["compress_pairs"] else None
        )
        self._record = record
        self._lock_fd = lock_fd
        self._db = _open_manifest(session_dir / MANIFEST_FILE)
        self._db_lock = threading.Lock()
        self._submit_lock = threading.Lock()
        self._commit_lock = threading.Lock()
        self._written_cv = threading.Condition(self._commit_lock)  # a pair was written
        self._writers_done = False
        self._close_lock = threading.Lock()
        self._next_index = 0
        self._next_commit = 0
        self._written: dict[int, tuple[_Job, list[tuple[str, int, int]]]] = {}
        self._pending: set[Future] = set()
        self._pairs_committed = 0
        self._closing = False
        self._failure: RecorderError | None = None
        self._failed_index: int | None = None  # pairs from here on are never committed
        self._stop: dict[str, Any] | None = None
        self._queue: queue.Queue[_Job | None] = queue.Queue(maxsize=queue_depth)
        self._threads = [
            threading.Thread(target=self._writer_loop, name=f"recorder-writer-{i}", daemon=True)
            for i in range(writer_threads)
        ]
        self._committer = threading.Thread(
            target=self._committer_loop, name="recorder-committer", daemon=True
        )
        for thread in [*self._threads, self._committer]:
            thread.start()

    @classmethod
    def create(
        cls,
        data_root: str | os.PathLike[str],
        *,
        scene: str,
        calibration_id: str,
        software_version: str,
        tags: Mapping[str, str] | None = None,
        rig_config: Mapping[str, Any] | None = None,
        calibration: Mapping[str, Any] | None = None,
        plan: Mapping[str, Any] | None = None,
        raw: bool = False,
        compress_pairs: bool = False,
        writer_threads: int = 4,
        queue_depth: int = 8,
    ) -> SessionRecorder:
        """Create ``<data_root>/<session_id>/`` and start recording into it.

        Every name is validated before anything touches the disk (``BadNameError``).
        """
        record: dict[str, Any] = {
            "schema_version": SESSION_SCHEMA_VERSION,
            "session_id": None,
            "scene": validate_name(scene, "scene name"),
            "tags": validate_tags(tags),
            "calibration_id": validate_text(calibration_id, "calibration id"),
            "software_version": validate_text(software_version, "software version"),
            "rig_config": _check_json(rig_config, "rig_config"),
            "calibration": _check_json(calibration, "calibration"),
            "plan": _check_json(plan, "plan"),
            "raw": bool(raw),
            "compress_pairs": bool(compress_pairs),
            "files": {
                "container": "TIFF (baseline, one strip, 8-bit, RGB or BlackIsZero)",
                "metadata": "ImageDescription tag: the pair record as JSON plus image_role",
                "pairs_compression": (
                    "deflate level 1 with horizontal predictor" if compress_pairs else "none"
                ),
                "raw_compression": "none",
                "checksum": "crc32 (zlib) of the whole file",
            },
            "start": None,
            "stop": None,
        }
        if writer_threads < 1 or queue_depth < 1:
            raise ValueError("writer_threads and queue_depth must be at least 1")
        root = Path(data_root)
        root.mkdir(parents=True, exist_ok=True)
        session_dir = _make_session_dir(root, record["scene"])
        record["session_id"] = session_dir.name
        record["start"] = {"time_utc": _utc_now_iso(), "host_time_ns": str(time.time_ns())}
        lock_fd = os.open(session_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            fcntl.flock(lock_fd, fcntl.LOCK_EX)  # readers hold LOCK_SH for microseconds
            (session_dir / PAIRS_DIR).mkdir()
            if raw:
                (session_dir / RAW_DIR).mkdir()
            _reserve_space(session_dir / RESERVE_FILE)
            _create_manifest(session_dir / MANIFEST_FILE)
            _write_json_atomic(session_dir / SESSION_FILE, record)
        except (OSError, sqlite3.Error) as exc:
            os.close(lock_fd)
            shutil.rmtree(session_dir, ignore_errors=True)
            if _is_disk_full(exc):
                raise DiskFullError(
                    f"disk full: creating session {session_dir.name} in {root}: "
                    f"{_mb(_free_bytes(root))} free; free space or choose a data root on "
                    "a larger disk",
                    RESERVE_BYTES,
                    _free_bytes(root),
                ) from exc
            raise
        return cls(session_dir, record, lock_fd, writer_threads, queue_depth)

    # --- public API -----------------------------------------------------------------------

    @property
    def pairs_committed(self) -> int:
        """Number of pairs whose manifest row has committed."""
        return self._pairs_committed

    @property
    def failure(self) -> RecorderError | None:
        """The error that stopped the recorder (disk full, write error), if any."""
        return self._failure

    def submit(
        self,
        timing: PairTiming,
        rs_image: np.ndarray,
        gs_image: np.ndarray,
        raw_rs: np.ndarray | None = None,
        raw_gs: np.ndarray | None = None,
    ) -> Future[PairRecord]:
        """Queue one pair; the future gives its ``PairRecord`` once its manifest row committed.

        RS output is (H, W, 3) uint8 RGB; GS output (H, W), (H, W, 1) or (H, W, 3) uint8 of
        the same H, W. Raw frames are required exactly when the session was created with
        ``raw=True``. Raises ``RecorderError``/``DiskFullError`` at once if the recorder is
        closed or stopped; write errors arrive through the future.
        """
        if not isinstance(timing, PairTiming) or isinstance(timing, PairRecord):
            raise TypeError(f"timing must be a PairTiming, got {type(timing).__name__}")
        rs = _as_hwc(rs_image, "rs_image", (3,))
        gs = _as_hwc(gs_image, "gs_image", (1, 3))
        if gs.shape[:2] != rs.shape[:2]:
            raise ValueError(f"gs_image is {gs.shape[:2]} but rs_image is {rs.shape[:2]} (H, W)")
        if self.raw != (raw_rs is not None) or self.raw != (raw_gs is not None):
            raise ValueError(
                f"session {self.session_id} was created with raw={self.raw}: pass both raw "
                "frames exactly when raw=True"
            )
        raws = (
            [_as_hwc(raw_rs, "raw_rs", (3,)), _as_hwc(raw_gs, "raw_gs", (1, 3))] if self.raw else []
        )
        with self._submit_lock:
            if self._failure is not None:
                raise self._failure.with_traceback(None)
            if self._closing:
                raise RecorderError(f"session {self.session_id} is closed; start a new session")
            index = self._next_index
            stem = f"{index:06d}"
            images = [
                ("rs", f"{PAIRS_DIR}/{stem}_rs.{IMAGE_EXT}", rs, self._pair_deflate_level),
                ("gs", f"{PAIRS_DIR}/{stem}_gs.{IMAGE_EXT}", gs, self._pair_deflate_level),
            ]
            for role, image in zip(("raw_rs", "raw_gs"), raws, strict=False):
                rel_path = f"{RAW_DIR}/{stem}_{role[4:]}.{IMAGE_EXT}"
                images.append((role, rel_path, image, RAW_DEFLATE_LEVEL))
            record = PairRecord(
                **{f.name: getattr(timing, f.name) for f in fields(PairTiming)},
                session_id=self.session_id,
                pair_index=index,
                rs_path=images[0][1],
                gs_path=images[1][1],
                width=rs.shape[1],
                height=rs.shape[0],
                calibration_id=self._record["calibration_id"],
                scene=self._record["scene"],
                raw_rs_path=images[2][1] if self.raw else None,
                raw_gs_path=images[3][1] if self.raw else None,
            )
            future: Future[PairRecord] = Future()
            self._pending.add(future)
            future.add_done_callback(self._pending.discard)
            self._next_index += 1
            self._queue.put(_Job(record, images, future))
        return future

    def append(
        self,
        timing: PairTiming,
        rs_image: np.ndarray,
        gs_image: np.ndarray,
        raw_rs: np.ndarray | None = None,
        raw_gs: np.ndarray | None = None,
    ) -> PairRecord:
        """Record one pair and wait until it is committed; see ``submit`` for the arguments."""
        return self.submit(timing, rs_image, gs_image, raw_rs, raw_gs).result()

    def flush(self) -> None:
        """Wait until every submitted pair is committed or failed; raise the failure if any."""
        wait(self._pending.copy())
        if self._failure is not None:
            raise self._failure.with_traceback(None)

    def note_drop(
        self, rs_trigger_index: int | None, anchor_slot: int | None, reason: str, detail: str = ""
    ) -> None:
        """Record that a trigger produced no pair (``reason`` e.g. ``gs_frame_missing``)."""
        reason = validate_name(reason, "drop reason")
        self._execute(
            "INSERT INTO drops (rs_trigger_index, anchor_slot, reason, detail, host_time_ns) "
            "VALUES (?, ?, ?, ?, ?)",
            (rs_trigger_index, anchor_slot, reason, str(detail), time.time_ns()),
        )

    def log_event(self, kind: str, detail: Mapping[str, Any] | None = None) -> None:
        """Record a session event (``pause``, ``resume``, ``mcu_reset``, ``camera_lost``...)."""
        kind = validate_name(kind, "event kind")
        detail_json = json.dumps(_check_json(detail, "event detail"), sort_keys=True)
        self._execute(
            "INSERT INTO events (host_time_ns, kind, detail_json) VALUES (?, ?, ?)",
            (time.time_ns(), kind, detail_json),
        )

    def close(self, end_reason: str, normal: bool) -> dict[str, Any]:
        """Finish the session: wait for queued pairs, write the stop record, release files.

        ``end_reason`` is e.g. "duration reached", "stopped by user", "device lost: ...".
        If the recorder already stopped itself (disk full, write error) its reason is kept.
        Idempotent: later calls return the same stop record.
        """
        if not isinstance(end_reason, str) or not end_reason.strip():
            raise ValueError(f"end_reason must be a non-empty string, got {end_reason!r}")
        with self._close_lock:
            if self._stop is not None and self._lock_fd < 0:
                return self._stop
            with self._submit_lock:
                self._closing = True
                for _ in self._threads:
                    self._queue.put(None)
            for thread in self._threads:
                thread.join()
            with self._commit_lock:
                self._writers_done = True
                self._written_cv.notify()
            self._committer.join()
            with self._commit_lock:
                if self._failure is None:
                    self._write_stop(end_reason, normal)
                else:
                    self._write_stop(self._stop["end_reason"], False)
            self._finalize_manifest()
            _unlink_quietly(self.session_dir / RESERVE_FILE)
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = -1
            return self._stop

    # --- internals ------------------------------------------------------------------------

    def _execute(self, sql: str, params: Sequence[Any]) -> None:
        """Run one statement in its own transaction; map a full disk to ``DiskFullError``."""
        with self._db_lock:
            if self._lock_fd < 0:
                raise RecorderError(f"session {self.session_id} is closed; start a new session")
            try:
                self._db.execute("BEGIN IMMEDIATE")
                self._db.execute(sql, params)
                self._db.execute("COMMIT")
            except sqlite3.Error as exc:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                if _is_disk_full(exc):
                    raise self._disk_full_error("a manifest row", 0) from exc
                raise

    def _writer_loop(self) -> None:
        """Writer thread: encode and write queued pairs until the close sentinel arrives."""
        while (job := self._queue.get()) is not None:
            if self._is_after_failure(job.record.pair_index):
                self._fail(job, self._failure)
                continue
            try:
                self._write_pair(job)
            except Exception as exc:  # noqa: BLE001 - every failure must resolve the future
                self._fail(job, exc)

    def _is_after_failure(self, pair_index: int) -> bool:
        """True if the recorder failed at or before ``pair_index`` (that pair never commits)."""
        return self._failed_index is not None and pair_index >= self._failed_index

    def _write_pair(self, job: _Job) -> None:
        """Encode and atomically write one pair's files, then hand it to the committer."""
        record = job.record.as_json()
        software = f"rsgs-rig {self._record['software_version']}"
        encoded = []
        for role, rel_path, image, level in job.images:
            metadata = {"image_metadata_version": IMAGE_METADATA_VERSION, "image_role": role}
            description = json.dumps({**metadata, **record}, ensure_ascii=True)
            chunks, n_bytes = encode_tiff(image, description, software, level)
            encoded.append((role, rel_path, chunks, n_bytes))
        files: list[tuple[str, int, int]] = []
        try:
            for role, rel_path, chunks, _ in encoded:
                size, crc = _write_atomic(self.session_dir / rel_path, chunks)
                files.append((role, size, crc))
        except BaseException as exc:
            for _, rel_path, _, _ in encoded[: len(files)]:
                _unlink_quietly(self.session_dir / rel_path)
            if _is_disk_full(exc):
                what = f"{encoded[len(files)][1]} (pair {job.record.pair_index})"
                raise self._disk_full_error(what, sum(n for *_, n in encoded)) from exc
            raise
        with self._written_cv:
            if self._is_after_failure(job.record.pair_index):
                self._discard(job)
                job.future.set_exception(self._failure)
                return
            self._written[job.record.pair_index] = (job, files)
            self._written_cv.notify()

    def _next_batch(self) -> list[tuple[_Job, list[tuple[str, int, int]]]] | None:
        """Wait for the next pair in order; return it and every ready successor (None: done)."""
        with self._written_cv:
            while not self._committable(self._next_commit):
                if self._writers_done:
                    return None
                self._written_cv.wait()
            batch = []
            while self._committable(self._next_commit):
                batch.append(self._written.pop(self._next_commit))
                self._next_commit += 1
            return batch

    def _committable(self, pair_index: int) -> bool:
        """Written and not at or after a failed pair (caller holds ``_commit_lock``)."""
        return pair_index in self._written and not self._is_after_failure(pair_index)

    def _committer_loop(self) -> None:
        """Committer thread: fsync the directories, then commit ready pairs in one transaction."""
        while (batch := self._next_batch()) is not None:
            first, last = batch[0][0].record.pair_index, batch[-1][0].record.pair_index
            try:
                _fsync_dir(self.session_dir / PAIRS_DIR)
                if self.raw:
                    _fsync_dir(self.session_dir / RAW_DIR)
                with self._db_lock:
                    self._insert_pairs(batch)
            except Exception as exc:  # noqa: BLE001 - every failure must resolve the futures
                error = exc
                if _is_disk_full(exc):
                    error = self._disk_full_error(f"the manifest rows of pairs {first}-{last}", 0)
                    error.__cause__ = exc
                with self._commit_lock:
                    for failed_job, _ in batch:
                        self._discard(failed_job)
                    self._stop_on_failure(_as_recorder_error(error), first)
                    for failed_job, _ in batch:
                        failed_job.future.set_exception(self._failure)
                continue
            with self._commit_lock:
                self._pairs_committed += len(batch)
            for committed_job, _ in batch:
                committed_job.future.set_result(committed_job.record)

    def _insert_pairs(self, batch: list[tuple[_Job, list[tuple[str, int, int]]]]) -> None:
        """Insert the batch's rows in one transaction (caller holds ``_db_lock``)."""
        rows = []
        for job, files in batch:
            sizes = {role: (size, crc) for role, size, crc in files}
            file_values = [v for role in FILE_ROLES for v in sizes.get(role, (None, None))]
            record = job.record.as_json()
            rows.append([record[k] for k in PAIR_RECORD_KEYS + PAIR_RECORD_EXTRAS] + file_values)
        try:
            self._db.execute("BEGIN IMMEDIATE")
            self._db.executemany(_INSERT_PAIR, rows)
            self._db.execute("COMMIT")
        except BaseException:
            if self._db.in_transaction:
                self._db.execute("ROLLBACK")
            raise

    def _fail(self, job: _Job, exc: Exception) -> None:
        """A pair could not be written: stop the recorder and fail this and later pairs."""
        with self._commit_lock:
            self._stop_on_failure(_as_recorder_error(exc), job.record.pair_index)
            self._discard(job)
            job.future.set_exception(self._failure)

    def _stop_on_failure(self, error: RecorderError, pair_index: int) -> None:
        """First failure wins the reason; the lowest failed index bounds what commits.

        Pairs before the lowest failed index still commit when their files are complete;
        written pairs at or after it are discarded. Caller holds ``_commit_lock``.
        """
        first_failure = self._failure is None
        if first_failure:
            self._failure = error
            self._failed_index = pair_index
            log.error("recording stopped: %s", error)
        else:
            # An earlier pair failed too (writers run in parallel): nothing from it on commits.
            self._failed_index = min(self._failed_index, pair_index)
        for index in [i for i in self._written if i >= self._failed_index]:
            waiting_job, _ = self._written.pop(index)
            self._discard(waiting_job)
            waiting_job.future.set_exception(self._failure)
        self._written_cv.notify()  # the committer must stop waiting for a pair that failed
        if first_failure:
            _unlink_quietly(self.session_dir / RESERVE_FILE)  # room for the stop record
            reason = str(error) if isinstance(error, DiskFullError) else f"write error: {error}"
            self._write_stop(reason, False)

    def _discard(self, job: _Job) -> None:
        """Remove the files of a pair that will never be committed (never a committed one)."""
        for _, rel_path, _, _ in job.images:
            _unlink_quietly(self.session_dir / rel_path)
            _unlink_quietly(self.session_dir / (rel_path + TMP_SUFFIX))

    def _disk_full_error(self, what: str, needed_bytes: int) -> DiskFullError:
        """A ``DiskFullError`` saying what was being written, space needed/free, what to do.

        ``needed_bytes`` 0 means a small manifest write (a few kB).
        """
        free = _free_bytes(self.session_dir)
        total = shutil.disk_usage(self.session_dir).total if free is not None else None
        needs = f"needs {_mb(needed_bytes)}" if needed_bytes else "needs a few kB"
        return DiskFullError(
            f"disk full: writing {what} in {self.session_dir}: it {needs}, {_mb(free)} free "
            f"of {_mb(total)}. Recording stopped; the {self._pairs_committed} pairs already "
            "committed are intact (check with verify). Free space on that disk or choose a "
            "data root on a larger disk, then start a new session.",
            needed_bytes,
            free,
        )

    def _write_stop(self, end_reason: str, normal: bool) -> None:
        """(Re)write session.json with the stop record; log it as a manifest event too.

        Caller holds ``_commit_lock``. Failures are logged, not raised: the manifest stays
        the source of truth for what was recorded.
        """
        try:
            with self._db_lock:
                drops = dict(self._db.execute("SELECT reason, COUNT(*) FROM drops GROUP BY reason"))
        except sqlite3.Error:
            drops = {}
        self._stop = {
            "time_utc": _utc_now_iso(),
            "host_time_ns": str(time.time_ns()),
            "end_reason": end_reason,
            "ended_normally": bool(normal),
            "pairs_recorded": self._pairs_committed,
            "drops_total": sum(drops.values()),
            "drops_by_reason": drops,
        }
        self._record["stop"] = self._stop
        try:
            _write_json_atomic(self.session_dir / SESSION_FILE, self._record)
        except OSError as exc:
            log.error("could not write the stop record to %s: %s", SESSION_FILE, exc)
        try:
            self._execute(
                "INSERT INTO events (host_time_ns, kind, detail_json) VALUES (?, ?, ?)",
                (time.time_ns(), "stop", json.dumps(self._stop, sort_keys=True)),
            )
        except (RecorderError, sqlite3.Error) as exc:
            log.error("could not log the stop event in the manifest: %s", exc)

    def _finalize_manifest(self) -> None:
        """Checkpoint the WAL into the database file and leave a single-file manifest."""
        with self._db_lock:
            try:
                self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
                self._db.execute("PRAGMA journal_mode=DELETE")
            except sqlite3.Error as exc:
                log.warning("manifest left in WAL mode (still readable): %s", exc)
            self._db.close()


def _as_recorder_error(exc: BaseException) -> RecorderError:
    """Wrap an unexpected exception so callers see one error family."""
    if isinstance(exc, RecorderError):
        return exc
    error = RecorderError(f"{type(exc).__name__}: {exc}")
    error.__cause__ = exc
    return error


def _make_session_dir(root: Path, scene: str) -> Path:
    """Create a new ``<UTC time>-<scene>-<4 hex>`` directory; the id is sortable and unique."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    for _ in range(100):
        path = root / f"{stamp}-{scene}-{secrets.token_hex(2)}"
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise RecorderError(f"could not find a free session id under {root} for {stamp}-{scene}")


def _reserve_space(path: Path) -> None:
    """Pre-allocate a small file that is deleted on disk full to make room for the stop."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
    try:
        os.posix_fallocate(fd, 0, RESERVE_BYTES)
    finally:
        os.close(fd)


def _create_manifest(path: Path) -> None:
    """Create the manifest database with the current schema."""
    db = sqlite3.connect(path, isolation_level=None)
    try:
        db.execute("PRAGMA journal_mode=WAL")
        db.executescript(MANIFEST_SCHEMA)
    finally:
        db.close()


def _open_manifest(path: Path) -> sqlite3.Connection:
    """Open the manifest for writing: WAL, ``synchronous=FULL`` (durable at each commit)."""
    db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("PRAGMA synchronous=FULL")
    return db
