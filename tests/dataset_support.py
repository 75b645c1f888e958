"""Small recorded sessions for the dataset tools' tests, the rig command run in-process,
and snapshots of folders (to show a command wrote nowhere else)."""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import stat
from pathlib import Path
from typing import Any

import numpy as np
from click.testing import CliRunner, Result

from capture_sessions import SessionRecorder
from rig.cli import main
from tests.test_recorder import timing

SIZE_PX = (32, 24)  # width, height of the pairs


def record_session(root: Path, pairs: int = 4, raw: bool = False, scene: str = "lab") -> Path:
    """A finished session of ``pairs`` still pairs (GS = the RS's green channel: QA finds no
    motion and flags nothing to fail on), with what the export needs in session.json."""
    recorder = SessionRecorder.create(
        root,
        scene=scene,
        calibration_id="cal-1",
        software_version="0.1.0",
        calibration={"timing": {"rows_read_out": SIZE_PX[1]}},
        plan={"timing": {"fps": 30.0}, "anchors": [0.0, 0.25, 0.5]},
        raw=raw,
    )
    rng = np.random.default_rng(7)
    for i in range(pairs):
        rs = rng.integers(0, 256, (SIZE_PX[1], SIZE_PX[0], 3), dtype=np.uint8)
        gs = np.ascontiguousarray(rs[..., 1])
        raw_frames = (rs, gs) if raw else (None, None)
        recorder.append(timing(i), rs, gs, *raw_frames)
    recorder.close("pairs reached", normal=True)
    return recorder.session_dir


def edit_session_json(session_dir: Path, **changes: Any) -> None:
    """Set top-level keys of session.json."""
    path = session_dir / "session.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


def edit_manifest(session_dir: Path, sql: str, *params: Any) -> None:
    """Run one statement on the session's manifest (as someone editing it would)."""
    db = sqlite3.connect(session_dir / "manifest.sqlite")
    try:
        db.execute(sql, params)
        db.commit()
    finally:
        db.close()


def rig(*args: str | os.PathLike[str]) -> Result:
    """``rig ARGS`` in this process; an exception that escaped the command stays in
    ``result.exception`` (a traceback a user would have seen)."""
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)


def assert_clear(result: Result, exit_code: int) -> None:
    """The command ended with ``exit_code`` and, if it failed, said why without a traceback."""
    escaped = result.exception if not isinstance(result.exception, SystemExit) else None
    assert escaped is None, f"traceback: {escaped!r}\n{result.output}"
    assert result.exit_code == exit_code, result.output
    if exit_code == 2:
        errors = [line for line in result.stderr.splitlines() if line.startswith("Error:")]
        assert len(errors) == 1 and "Traceback" not in result.output, result.output


def snapshot(root: Path, *left_out: str) -> dict[str, tuple[Any, ...]]:
    """Everything below ``root`` but the relative paths ``left_out`` (and what is below
    them): kind, and size and sha256 or link target. Links are not followed."""
    out: dict[str, tuple[Any, ...]] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            path = Path(dirpath) / name
            rel = path.relative_to(root).as_posix()
            if any(rel == p or rel.startswith(p + "/") for p in left_out):
                continue
            mode = os.lstat(path).st_mode
            if stat.S_ISLNK(mode):
                out[rel] = ("link", os.readlink(path))
            elif stat.S_ISREG(mode):
                out[rel] = ("file", hashlib.sha256(path.read_bytes()).hexdigest())
            else:
                out[rel] = ("dir",)
    return out
