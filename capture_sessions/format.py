"""The recorded-session format, declared once: pair record, files, manifest, JSON documents.

Everything that fixes what a session looks like on disk is stated here and nowhere else:
the pair record's fields (``PAIR_RECORD_FIELDS``: name, type, unit, meaning), the
``PairTiming``/``PairRecord`` classes built from them, the schema versions, the file and
directory names of a session, the manifest tables (the ``pairs`` columns and their SQL types
derived from the record fields), and the JSON documents (``session.json``, its stop record,
the images' ``ImageDescription``). The recorder writes this format, the store reads and
checks it, and ``rig sim render`` writes the same pair record. docs/dataset.md documents it
for readers; tests check that it lists exactly these keys.
"""

from __future__ import annotations

import json
import math
import numbers
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, make_dataclass
from datetime import UTC, datetime
from typing import Any

SESSION_SCHEMA_VERSION = 2  # 2: raw frames stored once per trigger (``raw_file``)
MANIFEST_SCHEMA_VERSION = 2  # 2: rows of one RS trigger share their raw RS file
READABLE_SCHEMA_VERSIONS = (1, 2)  # 1: one raw RS and one raw GS file per pair
IMAGE_METADATA_VERSION = 1

# --- the files of a session -------------------------------------------------------------------

SESSION_FILE = "session.json"
MANIFEST_FILE = "manifest.sqlite"
PAIRS_DIR = "pairs"
RAW_DIR = "raw"
ORPHANS_DIR = "orphans"
RESERVE_FILE = "space.reserve"
IMAGE_EXT = "tif"
FILE_ROLES = ("rs", "gs", "raw_rs", "raw_gs")
RAW_ROLES = ("raw_rs", "raw_gs")
ROLE_CHANNELS = {"rs": (3,), "gs": (1, 3), "raw_rs": (3,), "raw_gs": (1, 3)}
COMPRESSED_PAIR_DEFLATE_LEVEL = 1  # compress_pairs=True: deflate + predictor (0005: -27 %)
RAW_DEFLATE_LEVEL = None  # raw frames: uncompressed (0005: deflate cannot keep 60 pairs/s)


def session_dir_name(started: datetime, scene: str, token: str) -> str:
    """A session id and directory name: ``<UTC start YYYYMMDDTHHMMSSZ>-<scene>-<token>``."""
    return f"{started.astimezone(UTC):%Y%m%dT%H%M%SZ}-{scene}-{token}"


def pair_file(role: str, pair_index: int) -> str:
    """Relative path of an output image of a pair: ``pairs/000042_rs.tif``."""
    if role in RAW_ROLES:
        raise ValueError(f"{role} frames are named by their trigger: use raw_file")
    return f"{PAIRS_DIR}/{pair_index:06d}_{role}.{IMAGE_EXT}"


def raw_file(role: str, rs_trigger_index: int, anchor_slot: int) -> str:
    """Relative path of a raw frame, one per trigger: ``raw/t000042_rs.tif``, ``_s1_gs.tif``.

    The raw RS frame of RS trigger 42 is shared by every pair made from it (one per GS
    slot); the raw GS frame belongs to the GS trigger of slot ``anchor_slot`` of it.
    """
    if role == "raw_rs":
        return f"{RAW_DIR}/t{rs_trigger_index:06d}_rs.{IMAGE_EXT}"
    if role == "raw_gs":
        return f"{RAW_DIR}/t{rs_trigger_index:06d}_s{anchor_slot}_gs.{IMAGE_EXT}"
    raise ValueError(f"{role} is not a raw role: use pair_file")


def deflate_level(role: str, compress_pairs: bool) -> int | None:
    """zlib level for an image of ``role`` (None: uncompressed), per docs/decisions/0005."""
    if role in RAW_ROLES:
        return RAW_DEFLATE_LEVEL
    return COMPRESSED_PAIR_DEFLATE_LEVEL if compress_pairs else None


def path_key(role: str) -> str:
    """The pair record key holding the relative path of the image of ``role``."""
    return f"{role}_path"


def size_column(role: str) -> str:
    """The manifest column holding the byte size of the image of ``role``."""
    return f"{role}_bytes"


def crc32_column(role: str) -> str:
    """The manifest column holding the zlib crc32 of the whole image file of ``role``."""
    return f"{role}_crc32"


# --- the pair record -----------------------------------------------------------------------

_SQL_TYPES = {int: "INTEGER", float: "REAL", str: "TEXT"}


@dataclass(frozen=True)
class RecordField:
    """One key of the pair record.

    ``timing``: measured per pair by the daemon (a ``PairTiming`` field), else filled in by
    the recorder. ``extra``: may be null (not every source has it); every other key is
    always set.
    """

    name: str
    value_type: type
    unit: str
    meaning: str
    timing: bool
    extra: bool = False

    @property
    def sql_type(self) -> str:
        """The column type in the manifest's STRICT ``pairs`` table."""
        return _SQL_TYPES[self.value_type]

    def check(self, value: Any) -> Any:
        """``value`` as this field's type (numpy scalars become Python ones), else raise."""
        if value is None and self.extra:
            return None
        if self.value_type is str:
            if not isinstance(value, str):
                raise TypeError(f"{self.name} must be a string, got {value!r}")
            return value
        if self.value_type is float:
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise TypeError(f"{self.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{self.name} must be finite, got {value!r}")
            return float(value)
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise TypeError(f"{self.name} must be an int, got {value!r}")
        return int(value)


def _f(
    name: str, value_type: type, unit: str, meaning: str, *, timing: bool, extra: bool = False
) -> RecordField:
    """Shorthand for the table below."""
    return RecordField(name, value_type, unit, meaning, timing, extra)


# The contract order: manifest columns, JSON records and ImageDescription keys follow it.
PAIR_RECORD_FIELDS: tuple[RecordField, ...] = (
    _f("session_id", str, "", "session the pair belongs to", timing=False),
    _f("pair_index", int, "", "0, 1, 2, ... in commit order, dense", timing=False),
    _f("rs_path", str, "", "RS output image, relative to the session directory", timing=False),
    _f("gs_path", str, "", "GS output image, relative to the session directory", timing=False),
    _f("width", int, "px", "output image width", timing=False),
    _f("height", int, "px", "output image height", timing=False),
    _f("anchor_fraction", float, "", "commanded anchor, 0..1 of the output height", timing=True),
    _f("anchor_row_output", float, "row", "achieved anchor row of the output image", timing=True),
    _f("anchor_row_sensor", float, "row", "the same as a sensor row, readout order", timing=True),
    _f("gs_delay_us_commanded", float, "us", "commanded t_gs - t_rs", timing=True),
    _f("gs_delay_us_achieved", float, "us", "t_gs - t_rs from the MCU's edges", timing=True),
    _f("rs_trigger_time_us", float, "us", "RS trigger edge t_rs, MCU clock", timing=True),
    _f("gs_trigger_time_us", float, "us", "GS trigger edge t_gs, MCU clock", timing=True),
    _f("rs_exposure_us", float, "us", "RS exposure time E_rs", timing=True),
    _f("gs_exposure_us", float, "us", "GS exposure time E_gs", timing=True),
    _f("line_time_us", float, "us", "RS line time tau (calibrated)", timing=True),
    _f("rs_frame_seq", int, "", "camera sequence number of the RS frame", timing=True),
    _f("gs_frame_seq", int, "", "camera sequence number of the GS frame", timing=True),
    _f("host_time_ns", int, "ns", "RS exposure start, UNIX epoch (host clock)", timing=True),
    _f("calibration_id", str, "", "calibration the registration maps came from", timing=False),
    _f("scene", str, "", "scene name of the session", timing=False),
    _f("rs_trigger_index", int, "", "RS trigger index in the session", timing=True, extra=True),
    _f("anchor_slot", int, "", "GS offset slot of the schedule", timing=True, extra=True),
    _f("raw_rs_path", str, "", "raw RS frame, shared per RS trigger", timing=False, extra=True),
    _f("raw_gs_path", str, "", "raw GS frame, one per GS trigger", timing=False, extra=True),
)
PAIR_RECORD_KEYS = tuple(f.name for f in PAIR_RECORD_FIELDS)
_FIELDS_BY_NAME = {f.name: f for f in PAIR_RECORD_FIELDS}


def _dataclass_fields(timing: bool) -> list[tuple[str, Any, Any]]:
    """``make_dataclass`` specs of the timing (else the recorder's) fields; extras default None."""
    specs = []
    for f in PAIR_RECORD_FIELDS:
        if f.timing != timing:
            continue
        if f.extra:
            specs.append((f.name, f.value_type | None, field(default=None)))
        else:
            specs.append((f.name, f.value_type, field()))
    return specs


def _check_record(self: Any) -> None:
    """``__post_init__``: convert every field to its declared type; refuse bad values."""
    for f in fields(self):
        object.__setattr__(self, f.name, _FIELDS_BY_NAME[f.name].check(getattr(self, f.name)))
    if not 0.0 <= self.anchor_fraction <= 1.0:
        raise ValueError(f"anchor_fraction must be in [0, 1], got {self.anchor_fraction}")


def _as_json(self: Any) -> dict[str, Any]:
    """The record as a JSON-ready dict, keys in contract order (``PAIR_RECORD_KEYS``)."""
    return {key: getattr(self, key) for key in PAIR_RECORD_KEYS}


PairTiming = make_dataclass(
    "PairTiming",
    _dataclass_fields(timing=True),
    namespace={
        "__module__": __name__,
        "__doc__": "What the daemon measured for one pair (everything except where and in "
        "which session): the ``timing`` fields of ``PAIR_RECORD_FIELDS``, keyword-only. "
        "Times on the MCU clock are microseconds (float); ``host_time_ns`` is host wall-clock "
        "time. Units per field: ``PAIR_RECORD_FIELDS`` and docs/dataset.md.",
        "__post_init__": _check_record,
    },
    frozen=True,
    kw_only=True,
)

PairRecord = make_dataclass(
    "PairRecord",
    _dataclass_fields(timing=False),
    bases=(PairTiming,),
    namespace={
        "__module__": __name__,
        "__doc__": "One recorded pair, the dataset's contract: every field of "
        "``PAIR_RECORD_FIELDS``; ``as_json()`` gives the manifest row / JSON record shape.",
        "as_json": _as_json,
    },
    frozen=True,
    kw_only=True,
)


# --- the manifest --------------------------------------------------------------------------


@dataclass(frozen=True)
class Column:
    """One column of a manifest table."""

    name: str
    sql_type: str
    not_null: bool = True
    primary_key: bool = False

    def ddl(self) -> str:
        """The column's definition in ``CREATE TABLE``."""
        if self.primary_key:
            return f"{self.name} {self.sql_type} PRIMARY KEY"
        return f"{self.name} {self.sql_type}{' NOT NULL' if self.not_null else ''}"


PAIR_FILE_COLUMNS = tuple(
    column(role) for role in FILE_ROLES for column in (size_column, crc32_column)
)
PAIR_COLUMNS: tuple[Column, ...] = (
    (Column("pair_index", "INTEGER", primary_key=True),)
    + tuple(
        Column(f.name, f.sql_type, not_null=not f.extra)
        for f in PAIR_RECORD_FIELDS
        if f.name != "pair_index"
    )
    + tuple(
        Column(name, "INTEGER", not_null=not name.startswith(RAW_ROLES))  # null without raw
        for name in PAIR_FILE_COLUMNS
    )
)
DROP_COLUMNS: tuple[Column, ...] = (
    Column("id", "INTEGER", primary_key=True),
    Column("rs_trigger_index", "INTEGER", not_null=False),
    Column("anchor_slot", "INTEGER", not_null=False),
    Column("reason", "TEXT"),
    Column("detail", "TEXT"),
    Column("host_time_ns", "INTEGER"),
)
EVENT_COLUMNS: tuple[Column, ...] = (
    Column("id", "INTEGER", primary_key=True),
    Column("host_time_ns", "INTEGER"),
    Column("kind", "TEXT"),
    Column("detail_json", "TEXT"),
)
IMU_COLUMNS: tuple[Column, ...] = (
    Column("id", "INTEGER", primary_key=True),
    Column("sensor", "TEXT"),  # one of IMU_SENSORS
    Column("report", "INTEGER"),  # the IMU's report counter (a gap: reports lost)
    Column("board_time_ns", "INTEGER"),  # as the IMU stamped it, camera board clock
    Column("mcu_time_us", "REAL", not_null=False),  # on the MCU clock; NULL: not placed
    Column("time_uncertainty_us", "REAL", not_null=False),  # of mcu_time_us
    Column("x", "REAL"),  # IMU axes: rad/s (gyro) or m/s^2 (accel, specific force)
    Column("y", "REAL"),
    Column("z", "REAL"),
)
IMU_SENSORS = ("gyro", "accel")
IMU_CLOCK_RESTARTED = "mcu clock restarted"  # an "imu" event: MCU times step back there
CLOCK_RESTART_US = 1e6  # a pair (or IMU sample) this much earlier than the last: a reset
MANIFEST_TABLES = {
    "pairs": PAIR_COLUMNS,
    "drops": DROP_COLUMNS,
    "events": EVENT_COLUMNS,
    "imu": IMU_COLUMNS,
}
OPTIONAL_TABLES = ("imu",)  # a session recorded before the IMU table has none (no IMU data)
MANIFEST_SCHEMA = "".join(
    f"CREATE TABLE {table} (\n    "
    + ",\n    ".join(column.ddl() for column in columns)
    + "\n) STRICT;\n"
    for table, columns in MANIFEST_TABLES.items()
) + (f"PRAGMA user_version = {MANIFEST_SCHEMA_VERSION};\n")


def data_columns(table: str) -> tuple[str, ...]:
    """The columns of ``table`` a writer fills in (all but the ``id`` insertion counter)."""
    return tuple(c.name for c in MANIFEST_TABLES[table] if c.name != "id")


def insert_statement(table: str, columns: Sequence[str]) -> str:
    """``INSERT INTO table (columns) VALUES (?, ...)``."""
    return f"INSERT INTO {table} ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})"


# --- the JSON documents --------------------------------------------------------------------


def utc_now_iso() -> str:
    """Current UTC time as ISO 8601 with microseconds and a Z suffix."""
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _now() -> dict[str, str]:
    """The time stamp of a start or stop record (``host_time_ns`` as a string: int64-safe)."""
    return {"time_utc": utc_now_iso(), "host_time_ns": str(time.time_ns())}


def _compression(level: int | None) -> str:
    """How images written at ``level`` are compressed, in words (session.json ``files``)."""
    return "none" if level is None else f"deflate level {level} with horizontal predictor"


def session_document(
    *,
    session_id: str,
    scene: str,
    tags: dict[str, str],
    calibration_id: str,
    software_version: str,
    rig_config: dict[str, Any],
    calibration: dict[str, Any],
    plan: dict[str, Any],
    raw: bool,
    compress_pairs: bool,
) -> dict[str, Any]:
    """The ``session.json`` start document, stamped now, with no stop record yet."""
    return {
        "schema_version": SESSION_SCHEMA_VERSION,
        "session_id": session_id,
        "scene": scene,
        "tags": tags,
        "calibration_id": calibration_id,
        "software_version": software_version,
        "rig_config": rig_config,
        "calibration": calibration,
        "plan": plan,
        "raw": raw,
        "compress_pairs": compress_pairs,
        "files": {
            "container": "TIFF (baseline, one strip, 8-bit, RGB or BlackIsZero)",
            "metadata": "ImageDescription tag: the pair record as JSON plus image_role",
            "pairs_compression": _compression(deflate_level("rs", compress_pairs)),
            "raw_compression": _compression(deflate_level("raw_rs", compress_pairs)),
            "checksum": "crc32 (zlib) of the whole file",
        },
        "start": _now(),
        "stop": None,
    }


NOT_NEEDED_REASON = "pairs_reached"  # a slot after the session had its --pairs target


def stop_document(
    end_reason: str, normal: bool, pairs_recorded: int, drops_by_reason: Mapping[str, int]
) -> dict[str, Any]:
    """The stop record (``session.json`` ``stop`` and the manifest's ``stop`` event).

    Slots past the ``--pairs`` target (manifest drop rows of reason ``pairs_reached``) are
    not drops: they are counted apart as ``slots_not_needed``.
    """
    drops = {k: n for k, n in drops_by_reason.items() if k != NOT_NEEDED_REASON}
    return {
        **_now(),
        "end_reason": end_reason,
        "ended_normally": bool(normal),
        "pairs_recorded": pairs_recorded,
        "drops_total": sum(drops.values()),
        "drops_by_reason": drops,
        "slots_not_needed": drops_by_reason.get(NOT_NEEDED_REASON, 0),
    }


def image_description(record: Mapping[str, Any], role: str) -> str:
    """The ``ImageDescription`` of an image file: the pair record plus its role, ASCII JSON."""
    metadata = {"image_metadata_version": IMAGE_METADATA_VERSION, "image_role": role}
    return json.dumps({**metadata, **record}, ensure_ascii=True)
