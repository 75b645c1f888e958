"""Preview benchmark: the daemon's capture rate with the rerun preview off and on, in one run.

Starts `rig daemon` on the simulated rig (configs/sim.toml, its own calibration and data
root in a temporary directory), records a fixed-duration session with no preview, then
the same session with a preview recording to an .rrd file (`rig preview --save`), and
prints `name: value unit` lines. The issue's bar: on >= 95 % of off.

    python benchmarks/bench_preview.py [--seconds S] [--rate HZ]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rig.daemon.control import request

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "configs" / "sim.toml"
RIG = [sys.executable, "-m", "rig.cli"]
WARM_UP_S = 1.5


def start_daemon(root: Path) -> tuple[subprocess.Popen, Path]:
    """`rig daemon` on the simulated rig with everything under ``root``; (process, socket)."""
    calibration, socket_path = root / "calibration.json", root / "rig.sock"
    subprocess.run(
        [*RIG, "sim", "calibration", "--config", str(CONFIG), "--out", str(calibration)],
        check=True,
        capture_output=True,
        cwd=REPO,
    )
    sets = [f'rig.data_root="{root / "sessions"}"', f'rig.calibration="{calibration}"']
    daemon = subprocess.Popen(
        [*RIG, "daemon", "--config", str(CONFIG), "--socket", str(socket_path)]
        + [arg for item in sets for arg in ("--set", item)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    for line in daemon.stdout:
        if line.startswith("socket: "):
            return daemon, socket_path
    raise SystemExit("bench_preview: the daemon did not start")


def capture_pairs_per_s(socket_path: Path, seconds: float, preview_id: str | None) -> float:
    """Steady-state pairs recorded per second over ``seconds`` of a running session.

    The rate is measured between two status samples taken after ``WARM_UP_S`` (clock
    convergence and arming excluded), then the session is stopped and waited for.
    """
    request(socket_path, "session_start", scene="bench-preview", duration_s=seconds + 2 * WARM_UP_S)
    time.sleep(WARM_UP_S)
    first, first_s = request(socket_path, "status")["session"]["pairs"], time.monotonic()
    deadline = first_s + seconds
    while time.monotonic() < deadline:
        if preview_id is not None:
            request(socket_path, "preview_status", preview_id=preview_id)  # keep the lease
        time.sleep(min(0.5, max(0.0, deadline - time.monotonic())))
    last, last_s = request(socket_path, "status")["session"]["pairs"], time.monotonic()
    request(socket_path, "session_stop")
    while request(socket_path, "status")["session"] is not None:
        time.sleep(0.1)
    return (last - first) / (last_s - first_s)


def main() -> None:
    """Measure capture with the preview off, then on; print `name: value unit` lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--rate", type=float, default=5.0, help="preview pairs per second")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        daemon, socket_path = start_daemon(root)
        try:
            off = capture_pairs_per_s(socket_path, args.seconds, None)
            started = request(
                socket_path,
                "preview_start",
                save_path=str(root / "preview.rrd"),
                rate_hz=args.rate,
            )
            on = capture_pairs_per_s(socket_path, args.seconds, started["preview_id"])
            stopped = request(socket_path, "preview_stop", preview_id=started["preview_id"])
        finally:
            request(socket_path, "shutdown")
            daemon.wait(timeout=30)
    print(f"capture_pairs_per_s_preview_off: {off:.3g} pairs/s")
    print(f"capture_pairs_per_s_preview_on: {on:.3g} pairs/s")
    print(f"capture_preview_on_over_off: {on / off:.3g} ratio")
    print(f"preview_images_logged: {stopped['images']} images")
    print(f"preview_queue_drops: {stopped['queue_drops']} pairs")


if __name__ == "__main__":
    main()
