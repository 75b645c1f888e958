"""QA benchmark: CPU per pair against one DIS flow, and pairs per second of the pool.

The pairs are what `rig qa session` reads: a session recorded through the real daemon on
the simulated rig (300x300 pairs, hand-held motion, anchors 0..1, uncompressed TIFF: the
recorder's default). Machines differ, and a shared one's speed changes within minutes, so
the QA's cost is given against a baseline measured in the same run, the two alternating
every 10 pairs (so both see the same machine): `baseline_dis_ultrafast_ms` is one OpenCV
DIS flow (ultrafast preset, one thread) of a 300x300 pair of the session,
`qa_cpu_ms_per_pair` the CPU milliseconds one process spends per recorded pair (read both
files and check them against the manifest's size and crc32, anchor from the pixels,
motion, exposure, focus: ``capture_sessions.qa.session.measure_jobs``); the target is
`qa_cpu_ratio` <= 2.5.

The rates: each set's jobs cycled to ``--pairs``, measured once in this process and once
with ``--workers`` processes; besides the recorded session, one recorded with
``capture.compress_pairs = true`` (deflated TIFF) and PNG pairs from `rig sim render` (the
layout of public datasets and of `rig export`), whose decoding costs more. The bar: 40 000
pairs in under 2 minutes on 2 cores, i.e. >= 333 pairs/s. Prints `name: value unit` lines.

    python benchmarks/bench_qa.py [--pairs N] [--workers N] [--distinct N] [--rounds N]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import cv2
import numpy as np

from capture_sessions import RecordedFile, open_session
from capture_sessions.qa.anchor import to_luma
from capture_sessions.qa.images import read_pair_images
from capture_sessions.qa.session import PairJob, measure_jobs, session_jobs
from rig.testing.sim_rig import start_sim_rig

REPO = Path(__file__).resolve().parent.parent
TARGET_PAIRS_PER_S = 40_000 / 120
TARGET_CPU_RATIO = 2.5
ANCHORS = "0,0.25,0.5,0.75,1"
ALTERNATION_PAIRS = 10  # QA of this many pairs, then their baseline flows, and so on


def pairs_per_s(jobs: list[PairJob], workers: int) -> tuple[float, float]:
    """Pairs measured per second over ``jobs`` with ``workers`` processes, and this
    process's CPU milliseconds per pair (meaningful with one worker: this process)."""
    start, cpu_start = time.perf_counter(), time.process_time()
    measured = sum(1 for _ in measure_jobs(jobs, workers))
    cpu_ms = (time.process_time() - cpu_start) / measured * 1e3
    return measured / (time.perf_counter() - start), cpu_ms


def baseline_dis_s(lumas: list[tuple[np.ndarray, np.ndarray]]) -> float:
    """CPU seconds of one DIS flow (ultrafast preset) of each pair."""
    start = time.process_time()
    for rs, gs in lumas:
        cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST).calc(rs, gs, None)
    return time.process_time() - start


def qa_s(jobs: list[PairJob]) -> float:
    """CPU seconds of one-process QA (``measure_jobs``) of ``jobs``."""
    start = time.process_time()
    for _ in measure_jobs(jobs, 1):
        pass
    return time.process_time() - start


def cpu_against_baseline(jobs: list[PairJob], rounds: int) -> None:
    """Alternate the QA of ``ALTERNATION_PAIRS`` jobs with the baseline flow of the same
    pairs over all ``jobs``, ``rounds`` times (so both see the same machine, whose speed
    changes within seconds when it is shared); print the means per pair and their ratio."""
    lumas = [
        tuple(to_luma(image) for image in
              read_pair_images(Path(job.session_dir), job.rs, job.gs, job.size_px))
        for job in jobs
    ]  # fmt: skip
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # both on one OpenCV thread (as QA processes run), set once
    try:
        qa_s(jobs[:3])  # warm up: imports, caches
        baseline_dis_s(lumas[:3])
        qa_total = base_total = 0.0
        for _ in range(rounds):
            for i in range(0, len(jobs), ALTERNATION_PAIRS):
                qa_total += qa_s(jobs[i : i + ALTERNATION_PAIRS])
                base_total += baseline_dis_s(lumas[i : i + ALTERNATION_PAIRS])
    finally:
        cv2.setNumThreads(threads)
    pairs = rounds * len(jobs)
    qa, base = qa_total / pairs * 1e3, base_total / pairs * 1e3
    print(f"qa_cpu_ms_per_pair: {qa:.2f} ms (one process, {len(jobs)} recorded pairs "
          f"x {rounds} rounds)")  # fmt: skip
    print(f"baseline_dis_ultrafast_ms: {base:.2f} ms (one DIS flow, 300x300, one thread)")
    print(f"qa_cpu_ratio: {qa / base:.2f} x (target <= {TARGET_CPU_RATIO})")


def recorded_jobs(directory: Path, pairs: int, *overrides: str) -> list[PairJob]:
    """The QA jobs of a session of ``pairs`` recorded through the daemon on the simulated rig."""
    with start_sim_rig(directory, *overrides) as rig:
        session_dir = rig.record("--scene", "bench-qa", "--anchors", ANCHORS, "--pairs", str(pairs))
    reader = open_session(session_dir)
    return session_jobs(reader, reader.pairs())


def rendered_jobs(directory: Path, pairs: int) -> list[PairJob]:
    """The QA jobs of ``pairs`` PNG pairs rendered by `rig sim render`."""
    subprocess.run(
        [sys.executable, "-m", "rig.cli", "sim", "render", "--out", str(directory),
         "--anchors", ANCHORS, "--pairs", str(pairs)],
        check=True, capture_output=True, cwd=REPO,
    )  # fmt: skip
    records = [json.loads(line) for line in (directory / "pairs.jsonl").read_text().splitlines()]

    def recorded(record: dict, role: str) -> RecordedFile:  # as a manifest would record it
        data = (directory / record[f"{role}_path"]).read_bytes()
        return RecordedFile(record["pair_index"], role, record[f"{role}_path"], len(data),
                            zlib.crc32(data))  # fmt: skip

    return [
        PairJob(str(directory), recorded(r, "rs"), recorded(r, "gs"), (r["width"], r["height"]),
                r["anchor_row_output"])
        for r in records
    ]  # fmt: skip


def measure(name: str, distinct: list[PairJob], pairs: int, workers: int) -> None:
    """Measure ``pairs`` jobs cycled from ``distinct`` in one process and in the pool; print."""
    jobs = [distinct[i % len(distinct)] for i in range(pairs)]
    baseline, cpu_ms = pairs_per_s(jobs[: max(1, pairs // workers)], 1)
    pooled, _ = pairs_per_s(jobs, workers)
    suffix = "" if name == "session" else f"_{name}"
    print(f"qa_cpu_ms_per_pair_cycled{suffix}: {cpu_ms:.2f} ms (one process)")
    print(f"qa_pairs_per_s_one_process{suffix}: {baseline:.0f} pairs/s (the baseline)")
    print(f"qa_pairs_per_s{suffix}: {pooled:.0f} pairs/s ({workers} workers, 300x300)")
    print(f"qa_speedup{suffix}: {pooled / baseline:.2f} x")
    print(
        f"qa_40000_pairs_s{suffix}: {40_000 / pooled:.0f} s "
        f"(target 120 s, {TARGET_PAIRS_PER_S:.0f} pairs/s)"
    )


def main() -> None:
    """Record and render the pairs, measure the CPU against the baseline, then the rates."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=4000, help="pairs measured per rate run")
    parser.add_argument("--distinct", type=int, default=60, help="pairs recorded (cycled)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--rounds", type=int, default=5, help="alternating CPU rounds")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        session = recorded_jobs(root / "session", args.distinct)
        cpu_against_baseline(session, args.rounds)
        sets = {
            "session": session,
            "compressed": recorded_jobs(
                root / "compressed", args.distinct, "capture.compress_pairs=true"
            ),
            "png": rendered_jobs(root / "render", args.distinct),
        }
        for name, distinct in sets.items():
            measure(name, distinct, args.pairs, args.workers)


if __name__ == "__main__":
    main()
