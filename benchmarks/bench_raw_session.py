"""End-to-end raw session at the rig's full rate: fake cameras through the whole session path.

A :class:`rig.testing.fake_rig.FakeRig` delivers 1920x1080 RGB RS and 1280x800 mono GS
frames at 30 fps, three GS triggers per RS frame (anchors 0, 0.3, 0.6, per_frame mode), to
the engine's schedule-run loop; the session pairs, registers and records them with raw
frames (one raw RS file per RS trigger). Prints `name: value unit` lines: the pairs/s the
session committed (over the whole run: arming and the final settle included; and
``raw_session_steady_pairs_per_s`` between the first and the last quarter of the run)
against the 90 pairs/s the rig makes, the share of the GS triggers fired that became
pairs, its drops by reason, the peak and growth of the process's RSS during the session
(``daemon_rss_growth_kb_per_1000_pairs``: from the second quarter of the run to the last,
once the pairing window and the queues are full), and, as the baseline in the same run,
the recorder alone at three anchors (``bench_recorder.recorder_pairs_per_s``).
``--seconds 120`` makes it a soak run.

    python benchmarks/bench_raw_session.py [--data-root DIR] [--seconds S]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from bench_recorder import RIG_ANCHORS, RIG_FPS, recorder_pairs_per_s

from capture_sessions import open_session
from rig.engine.session import SessionMode, SessionRequest, SessionRun
from rig.testing.fake_rig import fake_rig_ports

REPO = Path(__file__).resolve().parent.parent
ANCHORS = (0.0, 0.3, 0.6)
RSS_SAMPLE_S = 0.05


def rss_kb() -> int:
    """Resident set size of this process, kB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 1024


class RssSampler:
    """Samples the RSS (kB) and the pairs committed so far, in a thread."""

    def __init__(self, pairs: Callable[[], int]) -> None:
        self.samples: list[int] = []
        self.pairs: list[int] = []
        self.times_s: list[float] = []
        self._count_pairs = pairs
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._done.wait(RSS_SAMPLE_S):
            self.samples.append(rss_kb())
            self.pairs.append(self._count_pairs())
            self.times_s.append(time.perf_counter())

    def steady_pairs_per_s(self) -> float:
        """Pairs committed per second from the first quarter of the run to the last."""
        quarter = len(self.samples) // 4
        if quarter == 0:
            return float("nan")
        first, last = quarter, 3 * quarter
        return (self.pairs[last] - self.pairs[first]) / (self.times_s[last] - self.times_s[first])

    def growth_kb_per_1000_pairs(self) -> float:
        """Mean RSS of the last quarter minus that of the second, per 1000 pairs between."""
        quarter = len(self.samples) // 4
        if quarter == 0:
            return float("nan")
        second, last = slice(quarter, 2 * quarter), slice(3 * quarter, None)
        rss = statistics.mean(self.samples[last]) - statistics.mean(self.samples[second])
        pairs = statistics.mean(self.pairs[last]) - statistics.mean(self.pairs[second])
        return rss / pairs * 1000 if pairs > 0 else float("nan")


def raw_session(root: Path, seconds: float) -> list[tuple[str, float, str]]:
    """Record a raw session for ``seconds`` on the fake rig; its figures."""
    ports, rig = fake_rig_ports(root)
    request = SessionRequest(
        "bench", ANCHORS, duration_s=seconds, raw=True, mode=SessionMode.PER_FRAME
    )
    run = SessionRun(ports, request)
    before_kb = rss_kb()
    with RssSampler(lambda: run.pairs_recorded) as rss:
        started = time.perf_counter()
        run.start()
        run.ended.wait()
        elapsed = time.perf_counter() - started
    session = open_session(run.session_dir)
    pairs = session.pair_count()
    drops = Counter(d["reason"] for d in session.drops())
    raw_bytes = sum(f.stat().st_size for f in (run.session_dir / "raw").iterdir())
    shutil.rmtree(run.session_dir)
    figures = [
        ("raw_session_pairs_per_s", pairs / elapsed, "pairs/s"),
        ("raw_session_steady_pairs_per_s", rss.steady_pairs_per_s(), "pairs/s"),
        ("raw_session_rig_rate", RIG_FPS * RIG_ANCHORS, "pairs/s"),
        ("raw_session_recorded_of_gs_triggers", pairs / rig.frames_published["gs"], "x"),
        ("raw_session_triggers_per_s", rig.frames_published["rs"] / elapsed, "RS frames/s"),
        ("raw_session_raw_mb_per_s", raw_bytes / elapsed / 1e6, "MB/s"),
        ("raw_session_drops", sum(drops.values()), "drops"),
        ("raw_session_peak_rss_mb", max(rss.samples) / 1024, "MB"),
        ("raw_session_rss_above_start_mb", (max(rss.samples) - before_kb) / 1024, "MB"),
        ("daemon_rss_growth_kb_per_1000_pairs", rss.growth_kb_per_1000_pairs(), "kB"),
    ]
    figures += [(f"raw_session_drops_{reason}", n, "drops") for reason, n in sorted(drops.items())]
    return figures


def main() -> None:
    """Run the session, then the recorder alone; print `name: value unit` lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-root", type=Path, default=REPO / "data" / "bench")
    parser.add_argument("--seconds", type=float, default=6.0)
    args = parser.parse_args()
    args.data_root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=args.data_root) as tmp:
        root = Path(tmp)
        figures = raw_session(root, args.seconds)
        alone, alone_mb = recorder_pairs_per_s(
            root, True, args.seconds / 2, anchors_per_trigger=RIG_ANCHORS
        )
        figures.append(("baseline_recorder_pairs_per_s_raw_3_anchors", alone, "pairs/s"))
        figures.append(("baseline_recorder_mb_per_s_raw_3_anchors", alone_mb, "MB/s"))
    if not any(args.data_root.iterdir()):
        args.data_root.rmdir()
    for name, value, unit in figures:
        print(f"{name}: {value:.3g} {unit}")


if __name__ == "__main__":
    main()
