"""QA of recorded sessions: every pair measured from its pixels, flagged, and summarised.

Per pair (``measure_pair``): the anchor row from the pixels (``capture_sessions.qa.anchor``)
against the recorded ``anchor_row_output``, the motion statistics RS-correction papers
report (share of textured pixels whose RS-to-GS displacement exceeds 2 %, 6 % and 10 % of
the width), and exposure and focus measures. Flags:

- ``anchor_mismatch``: the pixels put the anchor more than ``ANCHOR_TOLERANCE`` of the
  height from the recorded row, with confidence at least ``MIN_CONFIDENCE``;
- ``anchor_uncertain``: an estimate below that confidence (not compared);
- ``still``: too little motion to see the anchor (nothing wrong with the pair itself);
- ``textureless``: too little texture to measure flow;
- ``saturated`` / ``underexposed``: more than ``CLIPPED_SHARE`` of RS or GS pixels at the
  top / bottom of the range;
- ``blurred``: the RS or GS sharpness (variance of the Laplacian) below ``MIN_SHARPNESS``.

``run_qa`` measures the sessions' pairs in this process, a local process pool, or on a
dask.distributed cluster (``measure_jobs``), and writes each session's ``qa`` table
(``capture_sessions.qa.results``); the recorded records are only read, through the store.
Each file is read as the manifest recorded it (``read_pair_images``: inside the session,
size and crc32); a pair whose file fails is skipped with the reason, and has no QA row.
"""

from __future__ import annotations

import ctypes
import itertools
import multiprocessing
import os
import sys
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from capture_sessions.paths import SessionFileError
from capture_sessions.qa.anchor import (
    TOO_LITTLE_MOTION,
    TOO_LITTLE_TEXTURE,
    analyse_pair,
    to_luma,
)
from capture_sessions.qa.images import read_pair_images
from capture_sessions.qa.results import QA_VERSION, write_qa
from capture_sessions.store import (
    RecordedFile,
    SessionInUseError,
    SessionReader,
    is_running,
    open_session,
)

ANCHOR_TOLERANCE = 0.03  # of the height
MIN_CONFIDENCE = 0.25  # estimates below are reported, not compared (see docs/qa-and-export.md)
MOTION_THRESHOLDS = (0.02, 0.06, 0.10)  # of the width
SATURATED_LEVEL = 250
DARK_LEVEL = 5
CLIPPED_SHARE = 0.05
DASK_CHUNK_PAIRS = 32  # pairs per dask task (one task per pair costs more than it measures)
DASK_CONNECT_TIMEOUT_S = 10
MALLOC_MMAP_FROM_BYTES = 64 << 20  # glibc: allocations below this come from the heap
MALLOC_KEEP_FREED_BYTES = 256 << 20  # glibc: freed heap memory kept for reuse up to this
MIN_SHARPNESS = 10.0  # variance of the Laplacian of the luma (grey levels squared)
LAPLACIAN_KERNEL = np.array([[0, 1, 0], [1, -4, 1], [0, 1, 0]], np.float32)
FLAGS = (
    "anchor_mismatch",
    "anchor_uncertain",
    "still",
    "textureless",
    "saturated",
    "underexposed",
    "blurred",
)


def sharpness(luma: np.ndarray) -> float:
    """Variance of the Laplacian of a uint8 luma image (higher is sharper)."""
    # OpenCV's Laplacian kernel (ksize 1) on float32: the same values as cv2.Laplacian into
    # int16, in two thirds of its time; its variance from one pass over them (meanStdDev,
    # sums in double: the two sums' value to float rounding, in three fifths of their time).
    laplacian = cv2.filter2D(luma.astype(np.float32), cv2.CV_32F, LAPLACIAN_KERNEL)
    return float(cv2.meanStdDev(laplacian)[1][0, 0]) ** 2


def measure_pair(rs: np.ndarray, gs: np.ndarray, recorded_anchor_row: float) -> dict[str, Any]:
    """QA measurements and flags of one registered pair (keys of the ``qa`` table)."""
    lumas = [to_luma(rs), to_luma(gs)]
    analysis = analyse_pair(*lumas)
    estimate = analysis.estimate
    height, width = rs.shape[:2]
    flags = []
    error = None
    if estimate.anchor_row is not None:
        error = estimate.anchor_row - recorded_anchor_row
        if estimate.confidence < MIN_CONFIDENCE:
            flags.append("anchor_uncertain")
        elif abs(error) > ANCHOR_TOLERANCE * height:
            flags.append("anchor_mismatch")
    elif estimate.reason == TOO_LITTLE_MOTION:
        flags.append("still")
    elif estimate.reason == TOO_LITTLE_TEXTURE:
        flags.append("textureless")
    shares: list[float | None] = [None] * len(MOTION_THRESHOLDS)
    magnitude = analysis.motion_samples_px
    if magnitude.size:
        shares = [
            np.count_nonzero(magnitude > t * width) / magnitude.size for t in MOTION_THRESHOLDS
        ]
    samples = [y[::2, ::2] for y in lumas]
    saturated = max(np.count_nonzero(y >= SATURATED_LEVEL) / y.size for y in samples)
    dark = max(np.count_nonzero(y <= DARK_LEVEL) / y.size for y in samples)
    sharp_rs, sharp_gs = (sharpness(y) for y in lumas)
    if saturated > CLIPPED_SHARE:
        flags.append("saturated")
    if dark > CLIPPED_SHARE:
        flags.append("underexposed")
    if min(sharp_rs, sharp_gs) < MIN_SHARPNESS:
        flags.append("blurred")
    return {
        "anchor_row_pixels": estimate.anchor_row,
        "anchor_fraction_pixels": estimate.anchor_fraction,
        "anchor_confidence": estimate.confidence,
        "anchor_reason": estimate.reason,
        "anchor_error_rows": error,
        "motion_px": estimate.motion_px,
        "motion_share_2pct": shares[0],
        "motion_share_6pct": shares[1],
        "motion_share_10pct": shares[2],
        "saturated_share": saturated,
        "dark_share": dark,
        "sharpness_rs": sharp_rs,
        "sharpness_gs": sharp_gs,
        "flags": flags,
    }


@dataclass(frozen=True)
class PairJob:
    """What a QA process needs to measure one pair: its files as recorded, the record's
    image size and anchor row."""

    session_dir: str
    rs: RecordedFile
    gs: RecordedFile
    size_px: tuple[int, int]  # width, height
    recorded_anchor_row: float


def session_jobs(reader: SessionReader, records: Iterable[dict[str, Any]]) -> list[PairJob]:
    """The QA job of each of a session's pair ``records``."""
    files = reader.files()
    return [
        PairJob(
            str(reader.session_dir),
            files[r["pair_index"]]["rs"],
            files[r["pair_index"]]["gs"],
            (r["width"], r["height"]),
            r["anchor_row_output"],
        )
        for r in records
    ]


def measure_files(job: PairJob) -> dict[str, Any]:
    """Read one pair's files and measure it (``measure_pair`` plus ``pair_index``); a pair
    whose files fail their checks gives ``{"pair_index": ..., "skipped": reason}``."""
    try:
        rs, gs = read_pair_images(Path(job.session_dir), job.rs, job.gs, job.size_px)
    except SessionFileError as error:
        return {"pair_index": job.rs.pair_index, "skipped": str(error)}
    row = measure_pair(rs, gs, job.recorded_anchor_row)
    row["pair_index"] = job.rs.pair_index
    return row


def _keep_freed_memory() -> None:
    """Have glibc serve a pair's arrays (0.1 to 1 MB each) from the memory the last pair
    freed, not from fresh mappings: a fresh mapping costs a page fault per 4 KiB, about
    1 100 per 300x300 pair, a fifth of its time. Nothing happens without glibc."""
    if not sys.platform.startswith("linux"):
        return
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return
    m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's mallopt parameters
    mallopt(m_mmap_threshold, MALLOC_MMAP_FROM_BYTES)
    mallopt(m_trim_threshold, MALLOC_KEEP_FREED_BYTES)


def _prepare_qa_process() -> None:
    """A QA process's set-up: one OpenCV thread (the pool is the parallelism; in one
    process OpenCV's threads cost more than they gain) and freed memory kept for reuse."""
    cv2.setNumThreads(1)
    _keep_freed_memory()


class ClusterUnavailableError(OSError):
    """The dask cluster cannot be used (not installed, scheduler unreachable)."""


def _measure_chunk(jobs: list[PairJob]) -> list[dict[str, Any]]:
    """``measure_files`` of each job (one dask task, on a worker set up for QA)."""
    _prepare_qa_process()
    return [measure_files(job) for job in jobs]


def _dask_measure(jobs: list[PairJob], address: str) -> Iterator[dict[str, Any]]:
    """``measure_files`` of every job, in order, on the dask scheduler at ``address``."""
    try:
        from distributed import Client
    except ImportError:
        raise ClusterUnavailableError(
            "--dask needs dask.distributed: pip install 'rsgs-rig[cluster]'"
        ) from None
    try:
        client = Client(address, timeout=f"{DASK_CONNECT_TIMEOUT_S}s")
    except (OSError, TimeoutError) as error:
        raise ClusterUnavailableError(
            f"cannot reach the dask scheduler at {address}: {error} (is it running, and is "
            "the address host:port of its scheduler, e.g. tcp://10.0.0.5:8786?)"
        ) from None
    with client:
        chunks = [jobs[i : i + DASK_CHUNK_PAIRS] for i in range(0, len(jobs), DASK_CHUNK_PAIRS)]
        for future in client.map(_measure_chunk, chunks, pure=False):
            yield from future.result()


def measure_jobs(
    jobs: list[PairJob], workers: int, dask_address: str | None = None
) -> Iterator[dict[str, Any]]:
    """``measure_files`` of every job, in order: on the dask cluster at ``dask_address``
    if given, else in ``workers`` local processes (1: this one). Each process measuring is
    set up for QA (``_prepare_qa_process``: this one keeps glibc's new setting)."""
    if dask_address is not None:
        yield from _dask_measure(jobs, dask_address)
        return
    if workers <= 1:
        threads = cv2.getNumThreads()
        _prepare_qa_process()
        try:
            yield from map(measure_files, jobs)
        finally:
            cv2.setNumThreads(threads)
        return
    chunk = max(1, min(64, len(jobs) // (4 * workers)))
    context = multiprocessing.get_context("forkserver")  # a fork after OpenCV ran can hang
    with ProcessPoolExecutor(workers, context, initializer=_prepare_qa_process) as pool:
        yield from pool.map(measure_files, jobs, chunksize=chunk)


@dataclass(frozen=True)
class SessionQA:
    """One session's QA: its rows (as written to the ``qa`` table) and their summary."""

    session_dir: Path
    session_id: str
    height_px: int | None
    rows: list[dict[str, Any]]
    skipped: dict[int, str] = field(default_factory=dict)  # pair index: why it was not measured

    def summary(self) -> dict[str, Any]:
        """Counts and statistics over the session's pairs (see ``summarise``)."""
        return {
            "session_id": self.session_id,
            **summarise(self.rows, self.height_px),
            "skipped": len(self.skipped),
        }


def flagged_pairs(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The pairs QA flagged: index, flags, recorded and estimated anchor row, confidence."""
    flagged = []
    for r in rows:
        if not r["flags"]:
            continue
        estimated, error = r["anchor_row_pixels"], r["anchor_error_rows"]
        flagged.append(
            {
                "pair_index": r["pair_index"],
                "flags": list(r["flags"]),
                "anchor_row_recorded": None if error is None else estimated - error,
                "anchor_row_pixels": estimated,
                "anchor_error_rows": error,
                "anchor_confidence": r["anchor_confidence"],
            }
        )
    return flagged


def summarise(rows: list[dict[str, Any]], height_px: int | None) -> dict[str, Any]:
    """Pairs, estimates, mismatches, anchor error (rows, share of height), motion, flags."""
    errors = [abs(r["anchor_error_rows"]) for r in rows if r["anchor_error_rows"] is not None]
    compared = [
        r
        for r in rows
        if r["anchor_error_rows"] is not None and "anchor_uncertain" not in r["flags"]
    ]
    flags = Counter(flag for r in rows for flag in r["flags"])
    out: dict[str, Any] = {
        "pairs": len(rows),
        "anchor_estimated": len(errors),
        "anchor_compared": len(compared),
        "anchor_mismatches": flags.get("anchor_mismatch", 0),
        "anchor_error_rows_median": float(np.median(errors)) if errors else None,
        "flags": {flag: flags.get(flag, 0) for flag in FLAGS},
        "qa_version": QA_VERSION,
    }
    if height_px:
        out["anchor_error_median_share_of_height"] = (
            out["anchor_error_rows_median"] / height_px if errors else None
        )
    for key in ("motion_share_2pct", "motion_share_6pct", "motion_share_10pct"):
        values = [r[key] for r in rows if r[key] is not None]
        out[f"{key}_mean"] = float(np.mean(values)) if values else None
    return out


def run_qa(
    session_refs: Iterable[str | os.PathLike[str]],
    workers: int,
    data_root: str | os.PathLike[str] | None = None,
    progress: Callable[[int], None] = lambda _: None,
    on_total: Callable[[int], None] = lambda _: None,
    dask_address: str | None = None,
) -> list[SessionQA]:
    """Measure every pair of every session, write each session's ``qa`` table, return all.

    Sessions are directories, or ids under ``data_root``. The pairs of all sessions go
    through one pool of ``workers`` processes (1: in this process), or to the dask
    scheduler at ``dask_address`` (its workers need this package and the session files at
    the same paths). ``on_total`` learns the number of pairs before the work starts;
    ``progress`` is called with 1 per pair measured. A pair whose files fail their checks
    is skipped (``SessionQA.skipped``: the reasons). A session a recorder is still writing
    raises ``SessionInUseError``, a cluster that cannot be used ``ClusterUnavailableError``,
    before anything is written.
    """
    readers = [open_session(ref, data_root) for ref in session_refs]
    for reader in readers:
        if is_running(reader.session_dir):
            raise SessionInUseError(f"{reader.session_dir} is still being recorded")
    plans = []
    for reader in readers:
        records = list(reader.pairs())
        plans.append((reader, records, session_jobs(reader, records)))
    on_total(sum(len(jobs) for _, _, jobs in plans))
    measured = measure_jobs([job for _, _, jobs in plans for job in jobs], workers, dask_address)
    results = []
    try:
        for reader, records, jobs in plans:
            measured_utc = datetime.now(UTC).isoformat(timespec="seconds")
            rows, skipped = [], {}
            for row in itertools.islice(measured, len(jobs)):
                if "skipped" in row:
                    skipped[row["pair_index"]] = row["skipped"]
                else:
                    rows.append({**row, "qa_version": QA_VERSION, "measured_utc": measured_utc})
                progress(1)
            write_qa(reader.session_dir, rows)
            height = records[0]["height"] if records else None
            results.append(SessionQA(reader.session_dir, reader.session_id, height, rows, skipped))
    finally:
        measured.close()
    return results
