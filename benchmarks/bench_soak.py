"""Soak: the daemon's memory over a long session on the simulated rig, with preview
clients attaching and leaving.

Starts ``rig daemon`` on the simulated rig (its own process, as in the lab), records a
session of ``--seconds`` (default 120 s) at three anchors, attaches ``rig preview --save``
twice (from 25 % to 40 % and from 55 % to 70 % of it), and samples the daemon's resident
memory (``/proc/PID/status``) and the session's pair count every second. Prints
`name: value unit` lines:

- ``daemon_rss_idle_mb`` before the session (the baseline, same run), ``..._warm_mb`` at
  15 % of it, ``..._end_mb`` when it ends, ``..._after_mb`` 5 s later;
- ``daemon_rss_growth_kb_per_1000_pairs``: the slope of RSS against pairs over the
  stretches with no client (from 15 % of the run on), one line with an intercept per
  stretch fitted through every sample, so neither a client nor one allocator step decides
  it; flat means within noise of 0;
- ``daemon_rss_first_client_kept_mb`` / ``..._second_client_kept_mb``: RSS 5 s after a
  client left minus just before it came (the first one also starts rerun in the daemon).

    python benchmarks/bench_soak.py [--seconds S]
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from rig.daemon.control import request
from rig.testing.cli import RIG, rig_env
from rig.testing.sim_rig import start_sim_rig

SAMPLE_S = 1.0


def rss_mb(pid: int) -> float:
    """Resident set size of process ``pid`` in MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


class Sampler:
    """(seconds since start, RSS MB, session pairs) every SAMPLE_S, in a thread."""

    def __init__(self, pid: int, socket_path: Path) -> None:
        self.samples: list[tuple[float, float, int]] = []
        self._pid, self._socket = pid, socket_path
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._started = time.monotonic()

    def start(self) -> None:
        """Begin sampling."""
        self._thread.start()

    def stop(self) -> None:
        """Stop sampling."""
        self._done.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._done.wait(SAMPLE_S):
            session = request(self._socket, "status").get("session") or {}
            self.samples.append(
                (time.monotonic() - self._started, rss_mb(self._pid), int(session.get("pairs", 0)))
            )

    def elapsed_s(self) -> float:
        """Seconds since the sampler was made."""
        return time.monotonic() - self._started

    def at(self, t_s: float) -> tuple[float, float, int]:
        """The sample nearest to ``t_s``."""
        return min(self.samples, key=lambda s: abs(s[0] - t_s))


def growth_kb_per_1000_pairs(
    samples: list[tuple[float, float, int]], from_s: float, windows: list[list[float]]
) -> float:
    """Common slope of RSS over pairs in the stretches between client windows (kB/1000)."""
    stretch_of = []
    for t_s, _, pairs in samples:
        if t_s < from_s or pairs == 0 or any(a <= t_s <= b for a, b in windows):
            stretch_of.append(None)
        else:
            stretch_of.append(sum(t_s > b for _, b in windows))
    used = [(s, k) for s, k in zip(samples, stretch_of, strict=True) if k is not None]
    stretches = sorted({k for _, k in used})
    design = np.array([[s[2]] + [float(k == j) for j in stretches] for s, k in used], dtype=float)
    rss = np.array([s[1] for s, _ in used])
    if len(used) < len(stretches) + 2:
        return float("nan")
    slope_mb_per_pair = np.linalg.lstsq(design, rss, rcond=None)[0][0]
    return slope_mb_per_pair * 1024 * 1000


def main() -> None:
    """Run the soak and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=120.0, help="session length")
    args = parser.parse_args()
    seconds = args.seconds
    with tempfile.TemporaryDirectory() as tmp, start_sim_rig(Path(tmp) / "rig") as rig:
        pid, socket_path = rig.process.pid, rig.socket_path
        deadline = time.monotonic() + 30
        while not request(socket_path, "status")["clock"].get("converged"):
            if time.monotonic() > deadline:
                raise SystemExit("the clock model did not converge")
            time.sleep(0.5)
        idle = rss_mb(pid)
        sampler = Sampler(pid, socket_path)
        started = rig.rig(
            "session", "start", "--scene", "soak", "--anchors", "0,0.25,0.5",
            "--duration", str(seconds),
        )  # fmt: skip
        assert started.returncode == 0, started.stderr
        sampler.start()
        kept, windows = [], []
        for start_fraction in (0.25, 0.55):
            time.sleep(max(0.0, start_fraction * seconds - sampler.elapsed_s()))
            before = rss_mb(pid)
            windows.append([sampler.elapsed_s(), 0.0])
            client = subprocess.Popen(
                [*RIG, "preview", "--save", str(Path(tmp) / "preview.rrd"),
                 "--duration", str(0.15 * seconds), "--socket", str(socket_path)],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=rig_env(),
            )  # fmt: skip
            client.wait(timeout=0.15 * seconds + 60)
            time.sleep(5)
            windows[-1][1] = sampler.elapsed_s()
            kept.append(rss_mb(pid) - before)
        while (request(socket_path, "status").get("session") or {}).get("running"):
            time.sleep(0.5)
        end = rss_mb(pid)
        time.sleep(5)
        after = rss_mb(pid)
        sampler.stop()
    growth_kb = growth_kb_per_1000_pairs(sampler.samples, 0.15 * seconds, windows)
    print(f"daemon_rss_idle_mb: {idle:.0f} MB (before the session)")
    print(f"daemon_rss_warm_mb: {sampler.at(0.15 * seconds)[1]:.0f} MB (at 15 % of the session)")
    print(f"daemon_rss_end_mb: {end:.0f} MB")
    print(f"daemon_rss_after_mb: {after:.0f} MB (5 s after the session, no client)")
    print(f"daemon_rss_growth_kb_per_1000_pairs: {growth_kb:.0f} kB (no client attached)")
    print(f"daemon_rss_first_client_kept_mb: {kept[0]:.0f} MB (5 s after it left)")
    print(f"daemon_rss_second_client_kept_mb: {kept[1]:.0f} MB (5 s after it left)")
    print(f"soak_pairs: {max(s[2] for s in sampler.samples)} pairs in {seconds:.0f} s")


if __name__ == "__main__":
    main()
