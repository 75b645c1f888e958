"""The session recorder: registered RS/GS pairs to crash-safe files plus a SQLite manifest.

A session is a directory in the format of ``capture_sessions.format`` (documented in
docs/dataset.md). Every image is encoded in memory (``capture_sessions.tiff``), written to
``<name>.tmp`` in its final directory, fsync'ed and renamed (``capture_sessions.durable``);
the directory is fsync'ed; only then does the manifest row commit (SQLite WAL,
``synchronous=FULL``). So a crash at any instant can leave unreferenced files behind but
never a manifest row whose files are missing or truncated. Rows commit in ``pair_index``
order, so the manifest always holds pairs ``0..n-1`` without gaps.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import queue
import secrets
import shutil
import sqlite3
import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, wait
from dataclasses import dataclass, fields
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from .durable import (
    RESERVE_BYTES,
    TMP_SUFFIX,
    free_bytes,
    fsync_dir,
    is_disk_full,
    reserve_space,
    unlink_quietly,
    write_atomic,
    write_json_atomic,
)
from .format import (
    FILE_ROLES,
    MANIFEST_FILE,
    MANIFEST_SCHEMA,
    PAIR_FILE_COLUMNS,
    PAIR_RECORD_KEYS,
    PAIRS_DIR,
    RAW_DIR,
    RAW_ROLES,
    RESERVE_FILE,
    ROLE_CHANNELS,
    SESSION_FILE,
    PairRecord,
    PairTiming,
    data_columns,
    deflate_level,
    image_description,
    insert_statement,
    pair_file,
    path_key,
    raw_file,
    session_dir_name,
    session_document,
    stop_document,
)
from .names import validate_name, validate_tags, validate_text
from .tiff import encode_tiff

log = logging.getLogger(__name__)


class RecorderError(Exception):
    """The recorder cannot record (closed, stopped by an earlier error, write failure)."""


class DiskFullError(RecorderError):
    """The disk filled up; recording stopped and every committed pair is intact."""

    def __init__(self, message: str, needed_bytes: int | None, free_bytes: int | None) -> None:
        super().__init__(message)
        self.needed_bytes = needed_bytes
        self.free_bytes = free_bytes


_INSERT_PAIR = insert_statement("pairs", PAIR_RECORD_KEYS + PAIR_FILE_COLUMNS)
_INSERT_DROP = insert_statement("drops", data_columns("drops"))
_INSERT_EVENT = insert_statement("events", data_columns("events"))
_INSERT_IMU = insert_statement("imu", data_columns("imu"))


def _mb(n_bytes: int | None) -> str:
    """Human-readable megabytes for error messages."""
    return "an unknown amount" if n_bytes is None else f"{n_bytes / 1e6:.2f} MB"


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
    """One pair in flight: its final record, the images to write, the caller's future.

    ``shared`` names the files the pair references but an earlier pair writes (the raw RS
    frame of its trigger): role and relative path.
    """

    record: PairRecord
    images: list[tuple[str, str, np.ndarray, int | None]]  # role, relative path, image, level
    future: Future
    shared: list[tuple[str, str]]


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
        self._compress_pairs: bool = record["compress_pairs"]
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
        self._last_raw_trigger: int | None = None  # RS trigger of the newest raw RS file
        self._shared_files: dict[str, tuple[int, int]] = {}  # committed raw RS: size, crc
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
        writer_threads: int = 6,
        queue_depth: int = 8,
    ) -> SessionRecorder:
        """Create ``<data_root>/<session_id>/`` and start recording into it.

        Every name is validated before anything touches the disk (``BadNameError``).
        """
        scene = validate_name(scene, "scene name")
        tags = validate_tags(tags)
        calibration_id = validate_text(calibration_id, "calibration id")
        software_version = validate_text(software_version, "software version")
        rig_config = _check_json(rig_config, "rig_config")
        calibration = _check_json(calibration, "calibration")
        plan = _check_json(plan, "plan")
        if writer_threads < 1 or queue_depth < 1:
            raise ValueError("writer_threads and queue_depth must be at least 1")
        root = Path(data_root)
        root.mkdir(parents=True, exist_ok=True)
        session_dir = _make_session_dir(root, scene)
        record = session_document(
            session_id=session_dir.name,
            scene=scene,
            tags=tags,
            calibration_id=calibration_id,
            software_version=software_version,
            rig_config=rig_config,
            calibration=calibration,
            plan=plan,
            raw=bool(raw),
            compress_pairs=bool(compress_pairs),
        )
        lock_fd = os.open(session_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            fcntl.flock(lock_fd, fcntl.LOCK_EX)  # readers hold LOCK_SH for microseconds
            (session_dir / PAIRS_DIR).mkdir()
            if raw:
                (session_dir / RAW_DIR).mkdir()
            reserve_space(session_dir / RESERVE_FILE)
            _create_manifest(session_dir / MANIFEST_FILE)
            write_json_atomic(session_dir / SESSION_FILE, record)
        except (OSError, sqlite3.Error) as exc:
            os.close(lock_fd)
            shutil.rmtree(session_dir, ignore_errors=True)
            if is_disk_full(exc):
                raise DiskFullError(
                    f"disk full: creating session {session_dir.name} in {root}: "
                    f"{_mb(free_bytes(root))} free; free space or choose a data root on "
                    "a larger disk",
                    RESERVE_BYTES,
                    free_bytes(root),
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
        ``raw=True``; then ``timing`` names the trigger (``rs_trigger_index``, ``anchor_slot``)
        and the pairs of one RS trigger, submitted one after the other, share one raw RS
        file: the first pair's ``raw_rs`` is written, the later pairs reference it (their
        ``raw_rs`` is not used). Raises ``RecorderError``/``DiskFullError`` at once if the
        recorder is closed or stopped; write errors arrive through the future.
        """
        if not isinstance(timing, PairTiming) or isinstance(timing, PairRecord):
            raise TypeError(f"timing must be a PairTiming, got {type(timing).__name__}")
        rs = _as_hwc(rs_image, "rs_image", ROLE_CHANNELS["rs"])
        gs = _as_hwc(gs_image, "gs_image", ROLE_CHANNELS["gs"])
        if gs.shape[:2] != rs.shape[:2]:
            raise ValueError(f"gs_image is {gs.shape[:2]} but rs_image is {rs.shape[:2]} (H, W)")
        if self.raw != (raw_rs is not None) or self.raw != (raw_gs is not None):
            raise ValueError(
                f"session {self.session_id} was created with raw={self.raw}: pass both raw "
                "frames exactly when raw=True"
            )
        frames = {"rs": rs, "gs": gs}
        if self.raw:
            if timing.rs_trigger_index is None or timing.anchor_slot is None:
                raise ValueError(
                    "a raw session names its raw files by trigger: timing needs "
                    "rs_trigger_index and anchor_slot"
                )
            for role, image in zip(RAW_ROLES, (raw_rs, raw_gs), strict=True):
                frames[role] = _as_hwc(image, role, ROLE_CHANNELS[role])
        with self._submit_lock:
            if self._failure is not None:
                raise self._failure.with_traceback(None)
            if self._closing:
                raise RecorderError(f"session {self.session_id} is closed; start a new session")
            index = self._next_index
            shared = self._shared_raw_rs(timing)
            images = [
                (
                    role,
                    self._file(role, index, timing),
                    image,
                    deflate_level(role, self._compress_pairs),
                )
                for role, image in frames.items()
                if role not in shared
            ]
            paths = {path_key(role): None for role in RAW_ROLES}  # null without raw frames
            paths.update({path_key(role): rel_path for role, rel_path, _, _ in images})
            paths.update({path_key(role): rel_path for role, rel_path in shared.items()})
            record = PairRecord(
                **{f.name: getattr(timing, f.name) for f in fields(PairTiming)},
                **paths,
                session_id=self.session_id,
                pair_index=index,
                width=rs.shape[1],
                height=rs.shape[0],
                calibration_id=self._record["calibration_id"],
                scene=self._record["scene"],
            )
            future: Future[PairRecord] = Future()
            self._pending.add(future)
            future.add_done_callback(self._pending.discard)
            self._next_index += 1
            self._queue.put(_Job(record, images, future, list(shared.items())))
        return future

    @staticmethod
    def _file(role: str, pair_index: int, timing: PairTiming) -> str:
        """Where the image of ``role`` goes: output images by pair, raw frames by trigger."""
        if role in RAW_ROLES:
            return raw_file(role, timing.rs_trigger_index, timing.anchor_slot)
        return pair_file(role, pair_index)

    def _shared_raw_rs(self, timing: PairTiming) -> dict[str, str]:
        """``{"raw_rs": path}`` if an earlier pair writes this trigger's raw RS frame, else {}.

        Caller holds ``_submit_lock``. Trigger indices may not go back: a raw file once
        written is never written again.
        """
        if not self.raw:
            return {}
        trigger = timing.rs_trigger_index
        last = self._last_raw_trigger
        if last is not None and trigger < last:
            raise ValueError(
                f"rs_trigger_index {trigger} after {last}: the pairs of a raw session come in "
                "trigger order"
            )
        self._last_raw_trigger = trigger
        if trigger == last:
            return {"raw_rs": raw_file("raw_rs", trigger, timing.anchor_slot)}
        return {}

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
            _INSERT_DROP,
            (rs_trigger_index, anchor_slot, reason, str(detail), time.time_ns()),
        )

    def append_imu(self, rows: Sequence[tuple[Any, ...]]) -> None:
        """Commit IMU samples in one transaction (durable when it returns): rows of
        ``data_columns("imu")`` (sensor, report, board_time_ns, mcu_time_us,
        time_uncertainty_us, x, y, z)."""
        if rows:
            self._execute_many(_INSERT_IMU, rows)

    def log_event(self, kind: str, detail: Mapping[str, Any] | None = None) -> None:
        """Record a session event (``pause``, ``resume``, ``mcu_reset``, ``camera_lost``...)."""
        kind = validate_name(kind, "event kind")
        detail_json = json.dumps(_check_json(detail, "event detail"), sort_keys=True)
        self._execute(_INSERT_EVENT, (time.time_ns(), kind, detail_json))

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
            unlink_quietly(self.session_dir / RESERVE_FILE)
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = -1
            return self._stop

    # --- internals ------------------------------------------------------------------------

    def _execute(self, sql: str, params: Sequence[Any]) -> None:
        """Run one statement in its own transaction; map a full disk to ``DiskFullError``."""
        self._execute_many(sql, [params])

    def _execute_many(self, sql: str, rows: Sequence[Sequence[Any]]) -> None:
        """Run one statement per row in one transaction; a full disk is ``DiskFullError``."""
        with self._db_lock:
            if self._lock_fd < 0:
                raise RecorderError(f"session {self.session_id} is closed; start a new session")
            try:
                self._db.execute("BEGIN IMMEDIATE")
                self._db.executemany(sql, rows)
                self._db.execute("COMMIT")
            except sqlite3.Error as exc:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                if is_disk_full(exc):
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
            chunks, n_bytes = encode_tiff(image, image_description(record, role), software, level)
            encoded.append((role, rel_path, chunks, n_bytes))
        files: list[tuple[str, int, int]] = []
        try:
            for role, rel_path, chunks, _ in encoded:
                size, crc = write_atomic(self.session_dir / rel_path, chunks)
                files.append((role, size, crc))
        except BaseException as exc:
            for _, rel_path, _, _ in encoded[: len(files)]:
                unlink_quietly(self.session_dir / rel_path)
            if is_disk_full(exc):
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
                fsync_dir(self.session_dir / PAIRS_DIR)
                if self.raw:
                    fsync_dir(self.session_dir / RAW_DIR)
                with self._db_lock:
                    self._insert_pairs(batch)
            except Exception as exc:  # noqa: BLE001 - every failure must resolve the futures
                error = exc
                if is_disk_full(exc):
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
        """Insert the batch's rows in one transaction (caller holds ``_db_lock``).

        A shared raw RS file was written by an earlier pair of the same trigger, committed
        before (rows commit in order): its size and crc32 repeat in every row using it.
        """
        rows = []
        for job, files in batch:
            sizes = {role: (size, crc) for role, size, crc in files}
            for role, rel_path, _, _ in job.images:
                if role == "raw_rs":
                    self._shared_files = {rel_path: sizes[role]}
            for role, rel_path in job.shared:
                sizes[role] = self._shared_files[rel_path]
            file_values = [v for role in FILE_ROLES for v in sizes.get(role, (None, None))]
            record = job.record.as_json()
            rows.append([record[k] for k in PAIR_RECORD_KEYS] + file_values)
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
            unlink_quietly(self.session_dir / RESERVE_FILE)  # room for the stop record
            reason = str(error) if isinstance(error, DiskFullError) else f"write error: {error}"
            self._write_stop(reason, False)

    def _discard(self, job: _Job) -> None:
        """Remove the files of a pair that will never be committed (never a committed one)."""
        for _, rel_path, _, _ in job.images:
            unlink_quietly(self.session_dir / rel_path)
            unlink_quietly(self.session_dir / (rel_path + TMP_SUFFIX))

    def _disk_full_error(self, what: str, needed_bytes: int) -> DiskFullError:
        """A ``DiskFullError`` saying what was being written, space needed/free, what to do.

        ``needed_bytes`` 0 means a small manifest write (a few kB).
        """
        free = free_bytes(self.session_dir)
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
        self._stop = stop_document(end_reason, normal, self._pairs_committed, drops)
        self._record["stop"] = self._stop
        try:
            write_json_atomic(self.session_dir / SESSION_FILE, self._record)
        except OSError as exc:
            log.error("could not write the stop record to %s: %s", SESSION_FILE, exc)
        try:
            stop_json = json.dumps(self._stop, sort_keys=True)
            self._execute(_INSERT_EVENT, (time.time_ns(), "stop", stop_json))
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
    """Create a new session directory (4 random hex digits); the id is sortable and unique."""
    started = datetime.now(UTC)
    for _ in range(100):
        path = root / session_dir_name(started, scene, secrets.token_hex(2))
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    taken = session_dir_name(started, scene, "XXXX")
    raise RecorderError(f"could not find a free session id under {root} for {taken}")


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
