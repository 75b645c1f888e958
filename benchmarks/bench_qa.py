"""QA benchmark: pairs measured per second by `rig qa session`'s pool against one process.

The pairs are what `rig qa session` reads: a session recorded through the real daemon on
the simulated rig (300x300 pairs, hand-held motion, anchors 0..1, uncompressed TIFF: the
recorder's default), its jobs cycled to ``--pairs``. Each set is measured (read both
files and check them against the manifest's size and crc32, anchor from the pixels,
motion, exposure, focus:
``capture_sessions.qa.session.measure_jobs``) once in this process, the baseline, and once
with ``--workers`` processes. Two more sets are measured the same way: a session recorded
with ``capture.compress_pairs = true`` (deflated TIFF) and PNG pairs from `rig sim render`
(the layout of public datasets and of `rig export`): their decoding costs more.

The wall-clock rates depend on what else the machine runs; the CPU milliseconds per pair
(measured in the one-process run) much less. The bar: 40 000 pairs in under 2 minutes on
2 cores, i.e. >= 333 pairs/s. Prints `name: value unit` lines.

    python benchmarks/bench_qa.py [--pairs N] [--workers N] [--distinct N]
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

from capture_sessions import RecordedFile, open_session
from capture_sessions.qa.session import PairJob, measure_jobs, session_jobs
from rig.testing.sim_rig import start_sim_rig

REPO = Path(__file__).resolve().parent.parent
TARGET_PAIRS_PER_S = 40_000 / 120
ANCHORS = "0,0.25,0.5,0.75,1"


def pairs_per_s(jobs: list[PairJob], workers: int) -> tuple[float, float]:
    """Pairs measured per second over ``jobs`` with ``workers`` processes, and this
    process's CPU milliseconds per pair (meaningful with one worker: this process)."""
    start, cpu_start = time.perf_counter(), time.process_time()
    measured = sum(1 for _ in measure_jobs(jobs, workers))
    cpu_ms = (time.process_time() - cpu_start) / measured * 1e3
    return measured / (time.perf_counter() - start), cpu_ms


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
    print(f"qa_cpu_ms_per_pair{suffix}: {cpu_ms:.2f} ms (one process)")
    print(f"qa_pairs_per_s_one_process{suffix}: {baseline:.0f} pairs/s (the baseline)")
    print(f"qa_pairs_per_s{suffix}: {pooled:.0f} pairs/s ({workers} workers, 300x300)")
    print(f"qa_speedup{suffix}: {pooled / baseline:.2f} x")
    print(
        f"qa_40000_pairs_s{suffix}: {40_000 / pooled:.0f} s "
        f"(target 120 s, {TARGET_PAIRS_PER_S:.0f} pairs/s)"
    )


def main() -> None:
    """Record and render the pairs, measure each set with one process and the pool."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=4000, help="pairs measured per run")
    parser.add_argument("--distinct", type=int, default=60, help="pairs recorded (cycled)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        sets = {
            "session": recorded_jobs(root / "session", args.distinct),
            "compressed": recorded_jobs(
                root / "compressed", args.distinct, "capture.compress_pairs=true"
            ),
            "png": rendered_jobs(root / "render", args.distinct),
        }
        for name, distinct in sets.items():
            measure(name, distinct, args.pairs, args.workers)


if __name__ == "__main__":
    main()
