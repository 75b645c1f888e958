"""Export recorded sessions to the folder layouts RS-correction training code reads unchanged.

Layouts (docs/qa-and-export.md has the trees):

- ``fastec``: the Fastec-RS layout of the DeepUnrollNet family. A sequence folder holds a
  ``meta.log`` (what marks it as a sequence) and frames ``NNN_rolling.png`` with
  ``NNN_global_first.png`` (anchor 0, the first scanline) or ``NNN_global_middle.png``
  (anchor 0.5, the middle scanline), numbered from 000 without gaps, at most
  ``FASTEC_MAX_FRAMES`` per folder (the loaders scan indices 0..32).
- ``bsrsc``: the BS-RSC layout. ``<seq>/RS/NNNNN.png`` and ``<seq>/GS/NNNNN.png``, from
  00000 without gaps, at most ``BSRSC_MAX_FRAMES`` per sequence; the loaders find a
  sequence by its ``00000.png`` and derive the GS path by replacing ``/RS`` in the path,
  so no folder name below the export root starts with ``RS``.
- ``index``: no images; ``index.jsonl`` and ``index.csv`` with every pair record.

Every layout writes ``index.jsonl`` and ``index.csv`` (pair record, readout ratio gamma,
split, QA results, exported paths) and ``export-manifest.json`` (options, sources, the
sha256 of every file written). The images of ``fastec`` and ``bsrsc`` are 8-bit 3-channel
PNG (the loaders read three channels): a mono image is replicated, with a warning and
``gs_mono_replicated`` / ``rs_mono_replicated`` in the index. Each anchor gets its own
tree ``anchor_<fraction>/<split>/<sequence>/`` (a loader reads one GS per RS). Sequences
hold consecutive pairs of one anchor of one session; a gap in the RS trigger indices
starts a new one.

Splits are deterministic: each scene (or session) goes to the split its sha256 falls in,
so adding sessions never moves existing ones. Sessions are only read.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from capture_sessions.qa.images import as_rgb8, read_image, write_png_rgb
from capture_sessions.qa.results import QA_VERSION, read_qa
from capture_sessions.store import SessionInUseError, is_running, open_session

LAYOUTS = ("fastec", "bsrsc", "index")
FASTEC_MAX_FRAMES = 33
BSRSC_MAX_FRAMES = 50
FASTEC_GS_NAMES = {0.0: "global_first", 0.5: "global_middle"}
MANIFEST_NAME = "export-manifest.json"
REJECTING_FLAGS = ("anchor_mismatch", "textureless", "saturated", "underexposed")
ANCHOR_MATCH = 1e-6
EXPORT_FORMAT_VERSION = 1


class ExportError(ValueError):
    """The export cannot be made as asked (bad option, existing export, missing QA)."""


@dataclass(frozen=True)
class ExportReport:
    """What an export wrote."""

    out_dir: Path
    pairs: int
    sequences: int
    splits: dict[str, int]
    warnings: list[str] = field(default_factory=list)


def parse_split(text: str) -> tuple[int, int, int]:
    """``80/10/10`` -> (80, 10, 10): train/val/test percentages summing to 100."""
    try:
        parts = tuple(int(p) for p in text.split("/"))
    except ValueError:
        raise ExportError(f"--split {text!r}: expected three percentages like 80/10/10") from None
    if len(parts) != 3 or sum(parts) != 100 or min(parts) < 0:
        raise ExportError(f"--split {text!r}: three percentages summing to 100")
    return parts  # type: ignore[return-value]


def split_of(key: str, split: tuple[int, int, int]) -> str:
    """``train``, ``val`` or ``test`` for a scene or session name, by its sha256."""
    value = int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big") / 2**64 * 100
    if value < split[0]:
        return "train"
    return "val" if value < split[0] + split[1] else "test"


def readout_ratio(session_record: dict[str, Any], line_time_us: float) -> float:
    """Gamma: RS readout time (line time x rows read out) over the frame interval."""
    rows = session_record["calibration"]["timing"]["rows_read_out"]
    fps = session_record["plan"]["timing"]["fps"]
    return line_time_us * rows * fps / 1e6


def _sha256(path: Path) -> str:
    """Hex sha256 of a file."""
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def _prepare_out_dir(out_dir: Path, force: bool) -> None:
    """Refuse a non-empty folder; with ``force`` replace a previous export (only that)."""
    if out_dir.exists() and any(out_dir.iterdir()):
        if not force:
            raise ExportError(f"{out_dir} is not empty; --force replaces a previous export")
        if not (out_dir / MANIFEST_NAME).is_file():
            raise ExportError(f"{out_dir} is not empty and holds no export ({MANIFEST_NAME})")
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)


def _anchor_tag(fraction: float) -> str:
    """The folder of one anchor's tree: ``anchor_0.50``."""
    return f"anchor_{fraction:.2f}"


def _fastec_gs_name(fraction: float) -> str:
    """``global_first`` or ``global_middle`` for anchor 0 or 0.5."""
    return FASTEC_GS_NAMES[min(FASTEC_GS_NAMES, key=lambda f: abs(f - fraction))]


def _sequences(records: list[dict[str, Any]], max_frames: int) -> list[list[dict[str, Any]]]:
    """Runs of consecutive pairs (regular RS trigger stride), at most ``max_frames`` each."""
    if not records:
        return []
    indices = [r["rs_trigger_index"] for r in records]
    steps = sorted(b - a for a, b in zip(indices, indices[1:], strict=False) if None not in (a, b))
    stride = steps[len(steps) // 2] if steps else None
    runs: list[list[dict[str, Any]]] = [[records[0]]]
    for before, record in zip(records, records[1:], strict=False):
        regular = (
            stride is None or record["rs_trigger_index"] - before["rs_trigger_index"] == stride
        )
        if not regular or len(runs[-1]) >= max_frames:
            runs.append([])
        runs[-1].append(record)
    return runs


def export_sessions(
    session_refs: Iterable[str | os.PathLike[str]],
    layout: str,
    out_dir: Path,
    anchors: tuple[float, ...] | None = None,
    split: tuple[int, int, int] = (80, 10, 10),
    split_by: str = "scene",
    require_qa: bool = False,
    force: bool = False,
    warn: Callable[[str], None] = lambda _: None,
) -> ExportReport:
    """Export the sessions' pairs at ``anchors`` (default: all; fastec: 0 and 0.5).

    ``require_qa``: every session needs QA results of this QA version, and pairs with a
    rejecting flag (``REJECTING_FLAGS``) are left out.
    """
    if layout not in LAYOUTS:
        raise ExportError(f"unknown layout {layout!r} (one of {', '.join(LAYOUTS)})")
    if split_by not in ("scene", "session"):
        raise ExportError(f"--by {split_by!r}: scene or session")
    if layout == "fastec":
        anchors = anchors or tuple(FASTEC_GS_NAMES)
        for a in anchors:
            if not any(abs(a - f) < ANCHOR_MATCH for f in FASTEC_GS_NAMES):
                raise ExportError(f"fastec names GS frames at anchors 0 and 0.5 only, not {a}")
    readers = [open_session(ref) for ref in session_refs]
    for reader in readers:
        if is_running(reader.session_dir):
            raise SessionInUseError(f"{reader.session_dir} is still being recorded")
    qa_by_session = {r.session_id: read_qa(r.session_dir) for r in readers}
    if require_qa:
        for reader in readers:
            rows = qa_by_session[reader.session_id]
            if not rows or any(row["qa_version"] != QA_VERSION for row in rows.values()):
                raise ExportError(
                    f"{reader.session_dir} has no QA of version {QA_VERSION}: run `rig qa session`"
                )
    _prepare_out_dir(out_dir, force)
    warnings: list[str] = []

    def note(message: str) -> None:
        warnings.append(message)
        warn(message)

    if layout == "bsrsc" and "/RS" in out_dir.resolve().as_posix():
        note(f"{out_dir}: the BS-RSC loaders replace '/RS' in paths; keep it out of the root")

    index_rows: list[dict[str, Any]] = []
    written: list[Path] = []
    sequences = 0
    warned_mono: set[tuple[str, str]] = set()
    for reader in readers:
        qa_rows = qa_by_session[reader.session_id]
        records = list(reader.pairs())
        for fraction in sorted({r["anchor_fraction"] for r in records}):
            if anchors is not None and not any(abs(fraction - a) < ANCHOR_MATCH for a in anchors):
                continue
            chosen = [r for r in records if r["anchor_fraction"] == fraction]
            if require_qa:
                chosen = [
                    r
                    for r in chosen
                    if r["pair_index"] in qa_rows
                    and not set(qa_rows[r["pair_index"]]["flags"]) & set(REJECTING_FLAGS)
                ]
            max_frames = FASTEC_MAX_FRAMES if layout == "fastec" else BSRSC_MAX_FRAMES
            for number, run in enumerate(_sequences(chosen, max_frames)):
                group = reader.record["scene"] if split_by == "scene" else reader.session_id
                split_name = split_of(group, split)
                sequence = f"{reader.session_id}_{fraction:.2f}_{number:03d}"
                seq_dir = out_dir / _anchor_tag(fraction) / split_name / sequence
                sequences += 1
                if layout == "fastec":
                    seq_dir.mkdir(parents=True)
                    meta = seq_dir / "meta.log"
                    meta.write_text(
                        f"session {reader.session_id}\nscene {reader.record['scene']}\n"
                        f"anchor_fraction {fraction}\nframes {len(run)}\n"
                    )
                    written.append(meta)
                elif layout == "bsrsc":
                    (seq_dir / "RS").mkdir(parents=True)
                    (seq_dir / "GS").mkdir()
                for frame, record in enumerate(run):
                    row = _index_row(reader, record, qa_rows.get(record["pair_index"]))
                    row.update(split=split_name, sequence=sequence, frame=frame)
                    if layout != "index":
                        if layout == "fastec":
                            gs_name = _fastec_gs_name(fraction)
                            targets = {
                                "rs": seq_dir / f"{frame:03d}_rolling.png",
                                "gs": seq_dir / f"{frame:03d}_{gs_name}.png",
                            }
                        else:
                            targets = {
                                "rs": seq_dir / "RS" / f"{frame:05d}.png",
                                "gs": seq_dir / "GS" / f"{frame:05d}.png",
                            }
                        for role, target in targets.items():
                            rgb, was_mono = as_rgb8(
                                read_image(reader.session_dir / record[f"{role}_path"])
                            )
                            write_png_rgb(target, rgb)
                            written.append(target)
                            row[f"{role}_mono_replicated"] = was_mono
                            row[f"export_{role}_path"] = str(target.relative_to(out_dir))
                            if was_mono and (reader.session_id, role) not in warned_mono:
                                warned_mono.add((reader.session_id, role))
                                note(
                                    f"{reader.session_id}: {role.upper()} images are mono; "
                                    "replicated to three channels (flagged in the index)"
                                )
                    index_rows.append(row)
    written += _write_index(out_dir, index_rows)
    splits = {
        name: sum(1 for r in index_rows if r["split"] == name) for name in ("train", "val", "test")
    }
    manifest = {
        "export_format_version": EXPORT_FORMAT_VERSION,
        "layout": layout,
        "anchors": list(anchors) if anchors is not None else None,
        "split": list(split),
        "split_by": split_by,
        "require_qa": require_qa,
        "qa_version": QA_VERSION,
        "sessions": [
            {"session_id": r.session_id, "path": str(r.session_dir.resolve())} for r in readers
        ],
        "pairs": len(index_rows),
        "splits": splits,
        "warnings": warnings,
        "files": {
            str(p.relative_to(out_dir)): {"bytes": p.stat().st_size, "sha256": _sha256(p)}
            for p in written
        },
    }
    (out_dir / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1) + "\n")
    return ExportReport(out_dir, len(index_rows), sequences, splits, warnings)


def _index_row(reader: Any, record: dict[str, Any], qa: dict[str, Any] | None) -> dict[str, Any]:
    """One index row: the pair record, its source files, gamma and the QA results."""
    row = dict(record)
    row["rs_source"] = str((reader.session_dir / record["rs_path"]).resolve())
    row["gs_source"] = str((reader.session_dir / record["gs_path"]).resolve())
    row["readout_ratio_gamma"] = readout_ratio(reader.record, record["line_time_us"])
    for key, value in (qa or {}).items():
        if key != "pair_index":
            row[f"qa_{key}"] = value
    return row


def _write_index(out_dir: Path, rows: list[dict[str, Any]]) -> list[Path]:
    """index.jsonl and index.csv (columns: the union of the rows' keys, first-seen order)."""
    jsonl, table = out_dir / "index.jsonl", out_dir / "index.csv"
    with jsonl.open("w") as f:
        for row in rows:
            f.write(json.dumps(row) + "\n")
    columns: dict[str, None] = {}
    for row in rows:
        columns.update(dict.fromkeys(row))
    with table.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(columns))
        writer.writeheader()
        for row in rows:
            writer.writerow(
                {k: json.dumps(v) if isinstance(v, list | dict) else v for k, v in row.items()}
            )
    return [jsonl, table]
