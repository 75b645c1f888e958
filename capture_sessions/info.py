"""``rig session info``: one summary of a recorded session, like ``rosbag info``.

:func:`session_info` reads session.json and the manifest (never the images) and returns
plain data: when and how long, pairs per anchor, size on disk, drops by reason and the
slots not needed, pauses, the calibration and the rig it was recorded with, and what
``rig qa`` last stored about its pairs.
"""

from __future__ import annotations

import datetime
import os
from collections import Counter
from pathlib import Path
from typing import Any

from capture_sessions.qa.results import read_qa
from capture_sessions.store import open_session


def _seconds_between(start_utc: str | None, stop_utc: str | None) -> float | None:
    if not start_utc or not stop_utc:
        return None
    start = datetime.datetime.fromisoformat(start_utc.replace("Z", "+00:00"))
    stop = datetime.datetime.fromisoformat(stop_utc.replace("Z", "+00:00"))
    return round((stop - start).total_seconds(), 3)


def _size_bytes(session_dir: Path) -> int:
    """Bytes of the session's regular files (symlinks not followed)."""
    total = 0
    for root, _dirs, files in os.walk(session_dir):
        for name in files:
            path = Path(root) / name
            if not path.is_symlink():
                total += path.stat().st_size
    return total


def _qa_state(session_dir: Path) -> dict[str, Any] | None:
    """What ``rig qa`` last stored in the manifest (None: it never ran on this session)."""
    rows = read_qa(session_dir)
    if not rows:
        return None
    flags = Counter(flag for row in rows.values() for flag in row["flags"])
    return {
        "pairs_measured": len(rows),
        "measured_utc": max(row["measured_utc"] for row in rows.values()),
        "pairs_flagged": sum(1 for row in rows.values() if row["flags"]),
        "flags": dict(flags.most_common()),
    }


def session_info(session_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """The summary of the session at ``session_dir`` (SessionFormatError if it is none)."""
    session = open_session(session_dir)
    record = session.record
    stop = session.stop_record() or {}
    pairs_by_anchor = Counter(str(p["anchor_fraction"]) for p in session.pairs())
    drop_reasons = Counter(d["reason"] for d in session.drops())
    not_needed = drop_reasons.pop("pairs_reached", 0)
    events = session.events()
    rig_config = record.get("rig_config") or {}
    cameras = rig_config.get("cameras") or {}
    plan = record.get("plan") or {}
    start = record.get("start") or {}
    return {
        "session_id": session.session_id,
        "directory": str(session.session_dir),
        "scene": record.get("scene", ""),
        "tags": record.get("tags") or {},
        "status": session.status(),
        "ended_normally": stop.get("ended_normally"),
        "start_utc": start.get("time_utc"),
        "duration_s": _seconds_between(start.get("time_utc"), stop.get("time_utc")),
        "pairs": sum(pairs_by_anchor.values()),
        "pairs_by_anchor": dict(sorted(pairs_by_anchor.items(), key=lambda kv: float(kv[0]))),
        "drops_by_reason": dict(drop_reasons.most_common()),
        "slots_not_needed": not_needed,
        "pauses": sum(1 for e in events if e["kind"] == "pause"),
        "size_bytes": _size_bytes(session.session_dir),
        "raw_frames": bool(record.get("raw")),
        "calibration_id": record.get("calibration_id", ""),
        "timing_mode": plan.get("mode", ""),
        "frame_period_us": plan.get("frame_period_us"),
        "cameras": {
            name: {key: cameras[name].get(key) for key in ("exposure_us", "iso_gain")}
            for name in ("rs", "gs")
            if isinstance(cameras.get(name), dict)
        },
        "software_version": record.get("software_version", ""),
        "qa": _qa_state(session.session_dir),
    }


def _qa_text(qa: dict[str, Any] | None) -> str:
    if qa is None:
        return "not measured: rig qa SESSION measures every pair and names the flagged ones"
    flags = ", ".join(f"{flag} {n}" for flag, n in qa["flags"].items()) or "no flags"
    return (
        f"{qa['pairs_measured']} pairs measured {qa['measured_utc']}, "
        f"{qa['pairs_flagged']} flagged ({flags})"
    )


def _timing_text(info: dict[str, Any]) -> str:
    if not info["timing_mode"]:
        return "not recorded"
    return f"{info['timing_mode']}, frame period {info['frame_period_us']} us"


def info_lines(info: dict[str, Any]) -> list[str]:
    """The summary as aligned ``name: value`` lines for the terminal."""
    anchors = ", ".join(f"{a}: {n}" for a, n in info["pairs_by_anchor"].items()) or "none"
    drops = ", ".join(f"{r} {n}" for r, n in info["drops_by_reason"].items()) or "none"
    duration = "unknown" if info["duration_s"] is None else f"{info['duration_s']:.1f} s"
    cameras = "; ".join(
        f"{name} exposure {c['exposure_us']} us, gain {c['iso_gain']}"
        for name, c in info["cameras"].items()
    )
    rows = [
        ("session", f"{info['session_id']} ({info['scene']})"),
        ("directory", info["directory"]),
        (
            "status",
            f"{info['status']}"
            + ("" if info["ended_normally"] is not False else " (abnormal end)"),
        ),
        ("started", f"{info['start_utc']}, {duration}"),
        ("pairs", f"{info['pairs']} (per anchor: {anchors})"),
        ("drops", f"{drops}; {info['slots_not_needed']} slots not needed after the target"),
        ("pauses", str(info["pauses"])),
        (
            "size",
            f"{info['size_bytes'] / 1e6:.1f} MB" + (", raw frames" if info["raw_frames"] else ""),
        ),
        ("calibration", info["calibration_id"] or "none"),
        ("timing", _timing_text(info)),
        ("cameras", cameras or "not recorded"),
        ("tags", ", ".join(f"{k}={v}" for k, v in info["tags"].items()) or "none"),
        ("software", info["software_version"]),
        ("qa", _qa_text(info["qa"])),
    ]
    width = max(len(name) for name, _ in rows)
    return [f"{name + ':':<{width + 1}} {value}" for name, value in rows]
