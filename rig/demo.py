"""`make demo`: record a real session on the simulated rig, through the real CLI.

1. write the calibration the simulator's truth implies (stands in for `rig calibrate`);
2. start `rig daemon --config configs/sim.toml` (simulated MCU on a pty, simulated
   cameras, strong hand-held motion);
3. `rig session start --anchors 0,0.25,0.5 --pairs 60 --wait`;
4. `rig session verify`, and a contact sheet of one pair per anchor with the anchor row
   drawn (``data/demo/<session>_contact_sheet.png``);
5. `rig qa session` (summary in ``data/demo/<session>_qa.json``) and `rig report`
   (``data/demo/<session>_report/index.html``);
6. stop the daemon and print ``session: <directory>`` as the last line.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "configs" / "sim.toml"
RIG = [sys.executable, "-m", "rig.cli"]


def _rig(*args: str, ok_codes: tuple[int, ...] = (0,)) -> subprocess.CompletedProcess:
    result = subprocess.run([*RIG, *args], capture_output=True, text=True, cwd=REPO)
    if result.returncode not in ok_codes:
        sys.exit(f"demo: rig {' '.join(args)} failed:\n{result.stdout}{result.stderr}")
    return result


SHEET_PAD_PX = 12  # margin around each image: an anchor row at the edge stays visible
SHEET_HEADER_PX = 26
SHEET_COLUMNS = ("RS (output)", "GS registered onto RS", "|RS - GS| x3")


def _label(image: np.ndarray, text: str, origin: tuple[int, int]) -> None:
    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 255), 1, cv2.LINE_AA)


def contact_sheet(session_dir: Path, records: list[dict], out_dir: Path) -> Path:
    """One row per anchor: RS output, registered GS, |difference|, each with the anchor row
    (drawn across the image and marked in its margin), under a header naming the columns."""
    pad = SHEET_PAD_PX
    rows = []
    for fraction in sorted({r["anchor_fraction"] for r in records}):
        record = next(r for r in records if r["anchor_fraction"] == fraction)
        rs = cv2.imread(str(session_dir / record["rs_path"]), cv2.IMREAD_COLOR)
        gs = cv2.imread(str(session_dir / record["gs_path"]), cv2.IMREAD_COLOR)
        diff = cv2.absdiff(
            cv2.cvtColor(rs, cv2.COLOR_BGR2GRAY), cv2.cvtColor(gs, cv2.COLOR_BGR2GRAY)
        )
        diff = cv2.cvtColor(cv2.convertScaleAbs(diff, alpha=3.0), cv2.COLOR_GRAY2BGR)
        y = int(round(record["anchor_row_output"])) + pad
        cells = []
        for image in (rs, gs, diff):
            cell = cv2.copyMakeBorder(
                image, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=(40, 40, 40)
            )
            width = cell.shape[1]
            cv2.line(cell, (pad, y), (width - pad - 1, y), (0, 0, 255), 1)
            for x0, x1 in ((0, pad - 2), (width - pad + 1, width - 1)):  # ticks in the margins
                cv2.line(cell, (x0, y), (x1, y), (0, 0, 255), 3)
            cells.append(cell)
        row = np.hstack(cells)
        _label(
            row, f"anchor {fraction:g}: row {record['anchor_row_output']:.1f}", (pad + 4, pad + 16)
        )
        rows.append(row)
    sheet = np.vstack(rows)
    header = np.full((SHEET_HEADER_PX, sheet.shape[1], 3), 40, np.uint8)
    cell_width = sheet.shape[1] // len(SHEET_COLUMNS)
    for i, name in enumerate(SHEET_COLUMNS):
        _label(header, name, (i * cell_width + pad, SHEET_HEADER_PX - 8))
    out = out_dir / f"{session_dir.name}_contact_sheet.png"
    cv2.imwrite(str(out), np.vstack([header, sheet]))
    return out


def main() -> None:
    """Run the demo."""
    demo_dir = REPO / "data" / "demo"
    demo_dir.mkdir(parents=True, exist_ok=True)
    socket = demo_dir / "control" / "rig.sock"  # a directory the daemon makes 0700
    print(_rig("sim", "calibration", "--config", str(CONFIG)).stdout.strip())
    daemon = subprocess.Popen(
        [*RIG, "daemon", "--config", str(CONFIG), "--socket", str(socket)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        for line in daemon.stdout:
            print(line.rstrip())
            if line.startswith("socket: "):
                break
        else:
            sys.exit("demo: the daemon did not start (see the messages above)")
        started = _rig(
            "session",
            "start",
            "--scene",
            "demo-handheld",
            "--tag",
            "motion=handheld",
            "--anchors",
            "0,0.25,0.5",
            "--pairs",
            "60",
            "--wait",
            "--socket",
            str(socket),
        )
        print(started.stdout.strip())
        session_dir = Path(started.stdout.splitlines()[0].split(": ", 1)[1])
        print(_rig("status", "--socket", str(socket)).stdout.strip())
    finally:
        subprocess.run([*RIG, "session", "stop", "--socket", str(socket)], capture_output=True)
        daemon.terminate()
        daemon.wait(timeout=30)
    print(_rig("session", "verify", str(session_dir)).stdout.strip().splitlines()[-1])
    pairs = _rig("session", "pairs", str(session_dir), "--json").stdout.splitlines()
    records = [json.loads(line) for line in pairs]
    sheet = contact_sheet(session_dir, records, demo_dir)
    print(f"{len(records)} pairs; one per anchor with its anchor row drawn: {sheet}")
    qa = _rig("qa", "session", str(session_dir), "--json", ok_codes=(0, 1))  # 1: mismatches
    qa_path = REPO / "data" / "demo" / f"{session_dir.name}_qa.json"
    qa_path.write_text(json.dumps(json.loads(qa.stdout), indent=2) + "\n")
    total = json.loads(qa.stdout)["total"]
    print(
        f"QA: {total['anchor_compared']} of {total['pairs']} pairs compared with their pixels, "
        f"{total['anchor_mismatches']} mismatches; summary: {qa_path}"
    )
    report_dir = REPO / "data" / "demo" / f"{session_dir.name}_report"
    print(_rig("report", str(session_dir), "--out", str(report_dir)).stdout.strip())
    print(f"read the pairs: rig session pairs {session_dir} --json")
    print(
        "the rig command is .venv/bin/rig: `source .venv/bin/activate` puts it on the PATH in "
        "this shell, `make install` links it into ~/.local/bin for every shell"
    )
    print(f"session: {session_dir}")


if __name__ == "__main__":
    main()
