"""QA benchmark: pairs measured per second by `rig qa session`'s pool against one process.

Renders 300x300 registered pairs on the simulated rig (`rig sim render`, hand-held motion,
anchors 0..1) into a temporary directory, then measures them (read both files, anchor
from the pixels, motion, exposure, focus: ``capture_sessions.qa.session.measure_jobs``)
once in this process and once with ``--workers`` processes, and prints `name: value unit`
lines. The wall-clock rates depend on what else the machine runs; the CPU milliseconds per
pair (measured in the one-process run) do much less, and ``qa_pairs_per_s_idle_cores`` is
the rate they imply with every worker on a core of its own. The bar: 40 000 pairs in under
2 minutes on 2 cores, i.e. >= 333 pairs/s.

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
from pathlib import Path

from capture_sessions.qa.session import measure_jobs

REPO = Path(__file__).resolve().parent.parent
TARGET_PAIRS_PER_S = 40_000 / 120


def pairs_per_s(jobs: list, workers: int) -> tuple[float, float]:
    """Pairs measured per second over ``jobs`` with ``workers`` processes, and this
    process's CPU milliseconds per pair (meaningful with one worker: this process)."""
    start, cpu_start = time.perf_counter(), time.process_time()
    measured = sum(1 for _ in measure_jobs(jobs, workers))
    cpu_ms = (time.process_time() - cpu_start) / measured * 1e3
    return measured / (time.perf_counter() - start), cpu_ms


def main() -> None:
    """Render pairs, measure them with one process and with the pool; print the rates."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=1200, help="pairs measured per run")
    parser.add_argument("--distinct", type=int, default=60, help="pairs rendered (cycled)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "render"
        subprocess.run(
            [sys.executable, "-m", "rig.cli", "sim", "render", "--out", str(out),
             "--anchors", "0,0.25,0.5,0.75,1", "--pairs", str(args.distinct)],
            check=True, capture_output=True, cwd=REPO,
        )  # fmt: skip
        records = [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]
        jobs = [
            (i, str(out / r["rs_path"]), str(out / r["gs_path"]), r["anchor_row_output"])
            for i, r in ((i, records[i % len(records)]) for i in range(args.pairs))
        ]
        baseline, cpu_ms = pairs_per_s(jobs[: max(1, args.pairs // args.workers)], 1)
        pooled, _ = pairs_per_s(jobs, args.workers)
    print(f"qa_cpu_ms_per_pair: {cpu_ms:.2f} ms (one process)")
    idle = args.workers * 1e3 / cpu_ms
    print(f"qa_pairs_per_s_idle_cores: {idle:.0f} pairs/s ({args.workers} cores, from CPU time)")
    print(f"qa_pairs_per_s_one_process: {baseline:.0f} pairs/s")
    print(f"qa_pairs_per_s: {pooled:.0f} pairs/s ({args.workers} workers, 300x300)")
    print(f"qa_speedup: {pooled / baseline:.2f} x")
    print(f"qa_40000_pairs_s: {40_000 / pooled:.0f} s (target 120 s, {TARGET_PAIRS_PER_S:.0f}/s)")


if __name__ == "__main__":
    main()
