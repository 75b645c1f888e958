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
so adding sessions never moves existing ones.

Sessions are only read, and nothing is trusted: every file is read as the manifest recorded
it (inside the session, no link followed, size and crc32; ``read_pair_images``), so a pair
whose file fails is skipped with its reason (it ends its sequence) and counted. Writes stay
in the export folder (``capture_sessions.paths``: no link followed, no file replaced);
``force`` removes only the files the previous export's manifest lists, and an export folder
inside a source session, or holding one, is refused.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import stat
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from capture_sessions.export.imu import SessionImu
from capture_sessions.format import CLOCK_RESTART_US, FILE_ROLES, SESSION_FILE, path_key
from capture_sessions.names import shown
from capture_sessions.paths import (
    SessionFileError,
    UnsafePathError,
    check_beneath,
    create_beneath,
    read_beneath,
    remove_beneath,
)
from capture_sessions.qa.images import as_rgb8, png_rgb, read_pair_images
from capture_sessions.qa.results import QA_VERSION, read_qa
from capture_sessions.store import (
    RESTORE,
    RecordedFile,
    SessionFormatError,
    SessionInUseError,
    SessionReader,
    is_running,
    open_session,
    read_recorded,
)

LAYOUTS = ("fastec", "bsrsc", "index")
FASTEC_MAX_FRAMES = 33
BSRSC_MAX_FRAMES = 50
FASTEC_GS_NAMES = {0.0: "global_first", 0.5: "global_middle"}
MANIFEST_NAME = "export-manifest.json"
REJECTING_FLAGS = ("anchor_mismatch", "textureless", "saturated", "underexposed")
ANCHOR_MATCH = 1e-6
EXPORT_FORMAT_VERSION = 1
MAX_MANIFEST_BYTES = 1 << 30  # a previous export's manifest: 200 bytes per file written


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
    skipped: list[str] = field(default_factory=list)  # "session: reason" of each pair left out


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


def readout_per_line_us(reader: SessionReader) -> float:
    """Gamma per us of line time: rows read out x frame rate / 1e6 (from session.json)."""
    factor = 1e-6
    for keys in (("calibration", "timing", "rows_read_out"), ("plan", "timing", "fps")):
        value: Any = reader.record
        for key in keys:
            value = value.get(key) if isinstance(value, dict) else None
        if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
            raise SessionFormatError(
                f"{reader.session_dir / SESSION_FILE}: {'.'.join(keys)} is {shown(value)}, not "
                f"a positive number (the export's readout_ratio_gamma needs it); {RESTORE}"
            )
        factor *= value
    if not math.isfinite(factor):
        raise SessionFormatError(
            f"{reader.session_dir / SESSION_FILE}: the readout ratio is {factor}"
        )
    return factor


def _sha256(data: bytes) -> str:
    """Hex sha256 of bytes."""
    return hashlib.sha256(data).hexdigest()


def _check_out_dir(out_dir: Path, readers: list[SessionReader]) -> None:
    """Refuse an export folder inside a source session, or holding one."""
    out = out_dir.resolve()
    for reader in readers:
        session = reader.session_dir.resolve()
        if out == session or session in out.parents:
            raise ExportError(
                f"--out {out_dir} is inside the session {reader.session_dir}: sessions are only "
                "read; choose a folder outside it"
            )
        if out in session.parents:
            raise ExportError(
                f"--out {out_dir} holds the session {reader.session_dir} being exported; an "
                "export never replaces a folder with its source in it: choose another --out"
            )


def _previous_export_files(out_dir: Path) -> list[str]:
    """The files the export manifest in ``out_dir`` lists, each checked to be a file (or
    gone) beneath ``out_dir``; ``ExportError`` if the manifest cannot be trusted."""
    nothing = "nothing was removed; remove the folder yourself or choose another --out"
    try:
        manifest = json.loads(
            read_beneath(out_dir, MANIFEST_NAME, MANIFEST_NAME, MAX_MANIFEST_BYTES)
        )
    except (SessionFileError, ValueError, RecursionError) as error:
        raise ExportError(
            f"{out_dir}: cannot read the previous export's manifest: {error}; {nothing}"
        ) from None
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict):
        raise ExportError(f"{out_dir / MANIFEST_NAME} lists no files; {nothing}")
    for name in files:
        try:
            path = check_beneath(out_dir, name, "the listed file")
        except UnsafePathError as error:
            raise ExportError(f"{out_dir / MANIFEST_NAME}: {error}; {nothing}") from None
        if name == MANIFEST_NAME or (path.exists() and not stat.S_ISREG(os.lstat(path).st_mode)):
            raise ExportError(
                f"{out_dir / MANIFEST_NAME} lists {shown(name)}, which is not a file the export "
                f"wrote; {nothing}"
            )
    return list(files)


def _prepare_out_dir(out_dir: Path, force: bool) -> None:
    """Refuse a non-empty folder; with ``force`` remove a previous export: only the files
    its manifest lists (and the folders they leave empty), then the manifest."""
    if out_dir.exists() and any(out_dir.iterdir()):
        if not force:
            raise ExportError(f"{out_dir} is not empty; --force replaces a previous export")
        if not (out_dir / MANIFEST_NAME).is_file():
            raise ExportError(f"{out_dir} is not empty and holds no export ({MANIFEST_NAME})")
        for name in _previous_export_files(out_dir):
            remove_beneath(out_dir, name, "a previously exported file")
        remove_beneath(out_dir, MANIFEST_NAME, MANIFEST_NAME)
    out_dir.mkdir(parents=True, exist_ok=True)


def _anchor_tag(fraction: float) -> str:
    """The folder of one anchor's tree: ``anchor_0.50``."""
    return f"anchor_{fraction:.2f}"


def _fastec_gs_name(fraction: float) -> str:
    """``global_first`` or ``global_middle`` for anchor 0 or 0.5."""
    return FASTEC_GS_NAMES[min(FASTEC_GS_NAMES, key=lambda f: abs(f - fraction))]


def _sequences(records: list[dict[str, Any]], max_frames: int) -> list[list[dict[str, Any]]]:
    """Runs of consecutive pairs (regular RS trigger stride), at most ``max_frames`` each; a
    pair without a trigger index among pairs with one, or after an MCU reset (its trigger
    time steps back by ``CLOCK_RESTART_US``), starts a new run."""
    if not records:
        return []
    indices = [r["rs_trigger_index"] for r in records]
    steps = sorted(b - a for a, b in zip(indices, indices[1:], strict=False) if None not in (a, b))
    stride = steps[len(steps) // 2] if steps else None
    runs: list[list[dict[str, Any]]] = [[records[0]]]
    for before, record in zip(records, records[1:], strict=False):
        a, b = before["rs_trigger_index"], record["rs_trigger_index"]
        regular = stride is None or (None not in (a, b) and b - a == stride)
        reset = record["rs_trigger_time_us"] < before["rs_trigger_time_us"] - CLOCK_RESTART_US
        if not regular or reset or len(runs[-1]) >= max_frames:
            runs.append([])
        runs[-1].append(record)
    return runs


def _pair_images(
    reader: SessionReader, files: dict[str, RecordedFile], record: dict[str, Any], pixels: bool
) -> tuple[Any, Any] | None:
    """A pair's (RS, GS) images (None without ``pixels``), once every path it names is inside
    the session and its files are as recorded; ``SessionFileError`` says why not."""
    for role in FILE_ROLES:
        if record[path_key(role)] is not None:
            what = f"pair {record['pair_index']} {path_key(role)}"
            check_beneath(reader.session_dir, record[path_key(role)], what)
    if pixels:
        size_px = (record["width"], record["height"])
        return read_pair_images(reader.session_dir, files["rs"], files["gs"], size_px)
    for role in ("rs", "gs"):
        read_recorded(reader.session_dir, files[role])
    return None


@dataclass
class _Sequence:
    """One sequence being exported: consecutive pairs of one anchor of one session."""

    reader: SessionReader
    name: str
    folder: str  # relative to the export folder
    fraction: float
    split: str
    imu: SessionImu | None  # the session's IMU (None: it recorded none)
    rows: list[dict[str, Any]] = field(default_factory=list)  # index rows of its frames


class _Export:
    """An export being written beneath its folder: every file new (no link followed, none
    replaced) with its size and sha256, the index rows, the pairs skipped, the warnings."""

    def __init__(self, layout: str, out_dir: Path, warn: Callable[[str], None]) -> None:
        self.layout = layout
        self.out_dir = out_dir
        self._warn = warn
        self.files: dict[str, dict[str, Any]] = {}
        self.index_rows: list[dict[str, Any]] = []
        self.skipped: list[dict[str, Any]] = []
        self.sequences = 0
        self.warnings: list[str] = []
        self._warned_mono: set[tuple[str, str]] = set()

    def note(self, message: str) -> None:
        """A warning: kept for the manifest and passed on."""
        self.warnings.append(message)
        self._warn(message)

    def write(self, rel_path: str, data: bytes) -> None:
        """Write a new file; ``ExportError`` if something not of this export is in the way."""
        try:
            create_beneath(self.out_dir, rel_path, data)
        except (FileExistsError, UnsafePathError, NotADirectoryError) as error:
            raise ExportError(
                f"{self.out_dir / rel_path}: {error}: it is not part of a previous export "
                "(--force removes only what the previous export manifest lists); move it away"
            ) from None
        self.files[rel_path] = {"bytes": len(data), "sha256": _sha256(data)}

    def skip(self, reader: SessionReader, pair_index: int, reason: str) -> None:
        """Leave a pair out, with the reason."""
        entry = {"session_id": reader.session_id, "pair_index": pair_index}
        self.skipped.append({**entry, "reason": f"{reader.session_id}: {reason}"})

    def add(self, sequence: _Sequence, row: dict[str, Any], images: tuple[Any, Any] | None) -> None:
        """Add a pair (its index row, its images for the image layouts) as the next frame."""
        frame = len(sequence.rows)
        row.update(split=sequence.split, sequence=sequence.name, frame=frame)
        if images is not None:
            for role, image in zip(("rs", "gs"), images, strict=True):
                target = f"{sequence.folder}/{self._frame_name(role, frame, sequence.fraction)}"
                rgb, was_mono = as_rgb8(image)
                self.write(target, png_rgb(rgb))
                row[f"{role}_mono_replicated"] = was_mono
                row[f"export_{role}_path"] = target
                key = (sequence.reader.session_id, role)
                if was_mono and key not in self._warned_mono:
                    self._warned_mono.add(key)
                    self.note(
                        f"{key[0]}: {role.upper()} images are mono; replicated to three "
                        "channels (flagged in the index)"
                    )
        sequence.rows.append(row)

    def _frame_name(self, role: str, frame: int, fraction: float) -> str:
        """The file name of a frame's image in the layout."""
        if self.layout == "fastec":
            suffix = "rolling" if role == "rs" else _fastec_gs_name(fraction)
            return f"{frame:03d}_{suffix}.png"
        return f"{role.upper()}/{frame:05d}.png"

    def close(self, sequence: _Sequence | None) -> int:
        """End a sequence (fastec: write its meta.log; the image layouts: its IMU in the
        EuRoC layout); 1 if it had frames, else 0."""
        if sequence is None or not sequence.rows:
            return 0
        if sequence.imu is not None and self.layout != "index":
            for name, data in sequence.imu.euroc_files(sequence.rows).items():
                self.write(f"{sequence.folder}/{name}", data)
        if self.layout == "fastec":
            reader = sequence.reader
            meta = (
                f"session {reader.session_id}\nscene {reader.record['scene']}\n"
                f"anchor_fraction {sequence.fraction}\nframes {len(sequence.rows)}\n"
            )
            self.write(f"{sequence.folder}/meta.log", meta.encode())
        self.index_rows += sequence.rows
        self.sequences += 1
        return 1


def _by_anchor(
    records: list[dict[str, Any]], anchors: tuple[float, ...] | None
) -> dict[float, list[dict[str, Any]]]:
    """The records at each exported anchor fraction (all with ``anchors`` None), in order."""
    groups: dict[float, list[dict[str, Any]]] = {}
    for fraction in sorted({r["anchor_fraction"] for r in records}):
        if anchors is None or any(abs(fraction - a) < ANCHOR_MATCH for a in anchors):
            groups[fraction] = [r for r in records if r["anchor_fraction"] == fraction]
    return groups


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
    progress: Callable[[int, int], None] = lambda done, total: None,
) -> ExportReport:
    """Export the sessions' pairs at ``anchors`` (default: all; fastec: 0 and 0.5).

    ``require_qa``: every session needs QA results of this QA version, and pairs with a
    rejecting flag (``REJECTING_FLAGS``) are left out. A pair whose files fail their checks
    is skipped (``ExportReport.skipped``) and ends its sequence. ``progress(done, total)``
    follows the pairs at the exported anchors (written, left out or skipped).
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
    seen: dict[str, Path] = {}
    for reader in readers:
        if is_running(reader.session_dir):
            raise SessionInUseError(f"{reader.session_dir} is still being recorded")
        if seen.setdefault(reader.session_id, reader.session_dir) != reader.session_dir:
            raise ExportError(
                f"{seen[reader.session_id]} and {reader.session_dir} are both session "
                f"{reader.session_id} (a copy?): export one of them"
            )
    _check_out_dir(out_dir, readers)
    gamma_per_us = {r.session_id: readout_per_line_us(r) for r in readers}
    qa_by_session = {r.session_id: read_qa(r.session_dir) for r in readers}
    if require_qa:
        for reader in readers:
            rows = qa_by_session[reader.session_id]
            if not rows or any(row["qa_version"] != QA_VERSION for row in rows.values()):
                raise ExportError(
                    f"{reader.session_dir} has no QA of version {QA_VERSION}: run `rig qa session`"
                )
    _prepare_out_dir(out_dir, force)
    export = _Export(layout, out_dir, warn)
    if layout == "bsrsc" and "/RS" in out_dir.resolve().as_posix():
        export.note(
            f"{out_dir}: the BS-RSC loaders replace '/RS' in paths; keep it out of the root"
        )
    max_frames = FASTEC_MAX_FRAMES if layout == "fastec" else BSRSC_MAX_FRAMES
    exported = {  # the pairs of each session at the exported anchors, by anchor
        reader.session_id: _by_anchor(list(reader.pairs()), anchors) for reader in readers
    }
    total = sum(len(group) for groups in exported.values() for group in groups.values())
    done = 0
    progress(done, total)
    for reader in readers:
        qa_rows = qa_by_session[reader.session_id]
        files = reader.files()
        imu = SessionImu.of(reader)
        split_name = split_of(
            reader.record["scene"] if split_by == "scene" else reader.session_id, split
        )
        for fraction, group in exported[reader.session_id].items():
            chosen = group
            if require_qa:
                chosen = [
                    r
                    for r in group
                    if r["pair_index"] in qa_rows
                    and not set(qa_rows[r["pair_index"]]["flags"]) & set(REJECTING_FLAGS)
                ]
                done += len(group) - len(chosen)
            number = 0
            for run in _sequences(chosen, max_frames):
                sequence = None
                for record in run:
                    done += 1
                    progress(done, total)
                    index = record["pair_index"]
                    try:
                        images = _pair_images(reader, files[index], record, layout != "index")
                    except SessionFileError as error:
                        export.skip(reader, index, str(error))
                        number += export.close(sequence)  # frames stay consecutive
                        sequence = None
                        continue
                    if sequence is None:
                        name = f"{reader.session_id}_{fraction:.2f}_{number:03d}"
                        folder = f"{_anchor_tag(fraction)}/{split_name}/{name}"
                        sequence = _Sequence(reader, name, folder, fraction, split_name, imu)
                    row = _index_row(reader, record, qa_rows.get(index))
                    if imu is not None:
                        row.update(imu.pair_fields(record))
                    row["readout_ratio_gamma"] = (
                        record["line_time_us"] * gamma_per_us[reader.session_id]
                    )
                    export.add(sequence, row, images)
                number += export.close(sequence)
    for name, data in _index_files(export.index_rows).items():
        export.write(name, data)
    splits = {
        name: sum(1 for r in export.index_rows if r["split"] == name)
        for name in ("train", "val", "test")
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
        "pairs": len(export.index_rows),
        "splits": splits,
        "warnings": export.warnings,
        "skipped": export.skipped,
        "files": export.files,
    }
    export.write(MANIFEST_NAME, (json.dumps(manifest, indent=1) + "\n").encode())
    return ExportReport(
        out_dir, len(export.index_rows), export.sequences, splits, export.warnings,
        [entry["reason"] for entry in export.skipped],
    )  # fmt: skip


def _index_row(reader: Any, record: dict[str, Any], qa: dict[str, Any] | None) -> dict[str, Any]:
    """One index row: the pair record, its source files and the QA results."""
    row = dict(record)
    row["rs_source"] = str((reader.session_dir / record["rs_path"]).resolve())
    row["gs_source"] = str((reader.session_dir / record["gs_path"]).resolve())
    for key, value in (qa or {}).items():
        if key != "pair_index":
            row[f"qa_{key}"] = value
    return row


def _index_files(rows: list[dict[str, Any]]) -> dict[str, bytes]:
    """index.jsonl and index.csv (columns: the union of the rows' keys, first-seen order)."""
    jsonl = "".join(json.dumps(row) + "\n" for row in rows)
    columns: dict[str, None] = {}
    for row in rows:
        columns.update(dict.fromkeys(row))
    table = io.StringIO(newline="")
    writer = csv.DictWriter(table, fieldnames=list(columns))
    writer.writeheader()
    for row in rows:
        writer.writerow(
            {k: json.dumps(v) if isinstance(v, list | dict) else v for k, v in row.items()}
        )
    return {"index.jsonl": jsonl.encode(), "index.csv": table.getvalue().encode()}
