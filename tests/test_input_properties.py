"""Issue 19, property-based: arbitrary and mutated config and calibration files, real loaders.

Documents start from the shipped configs and a real calibration and are mutated (values
of the wrong type, NaN and inf, huge numbers, dates, NUL characters, deep nesting,
deleted and unknown keys), or are random or mutated bytes (not UTF-8 among them). Every
example ends in success or one ConfigError whose one-line message names the file; never
another exception or a hang (the deadline). What loads is usable: a config and a
calibration are recorded as strict JSON, the simulator's truth is a calibration that
loads, the calibration's parts read, and the store lists a bad file as unreadable beside
a good one. About 10 s in all.
"""

from __future__ import annotations

import copy
import datetime
import json
import math
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calibration.model import RigCalibration
from calibration.parts import missing_message, part_status
from calibration.store import CalibrationStore, IntrinsicsCalibration, load_calibration
from rig.backends.sim.rig import SimRigConfig, truth_calibration
from rig.cli import main
from rig.config_file import load_rig_config
from strictdata import ConfigError, load_toml, to_dict

REPO = Path(__file__).resolve().parents[1]
CONFIG_FILES = [REPO / "configs" / name for name in ("sim.toml", "oak.toml")]
CONFIGS = [load_toml(path) for path in CONFIG_FILES]
TRUTH = truth_calibration(SimRigConfig.from_dict({}))
CALIBRATIONS = [
    TRUTH.as_dict(),
    {**TRUTH.as_dict(), "timing": None, "parts": {"rs_intrinsics": {"calibration_id": "a"}}},
    {
        **TRUTH.as_dict(),
        "imu": {
            "rs_from_imu": [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
            "time_offset_us": 1500.0,
            "gyro_bias_rad_s": [0.002, -0.001, 0.0015],
        },
    },
    IntrinsicsCalibration("rs-1", TRUTH.created_utc, "rs", TRUTH.rs, residuals={}).as_dict(),
]
NOW = datetime.datetime(2026, 1, 1, tzinfo=datetime.UTC)

EXAMPLES = settings(
    max_examples=120,
    deadline=datetime.timedelta(seconds=5),  # far above any example; a hang fails here
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

ODD_NUMBERS = st.sampled_from(
    [0, -1, 1, 2**63, -(2**63) - 1, 10**30, 1e308, -1e308, 5e-324, math.nan, math.inf, -math.inf]
)
JSON_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.floats(),
    ODD_NUMBERS,
    st.text(max_size=12),
    st.sampled_from(["", "\0", "x" * 200, "rs", "gs", "intrinsics", "11x8"]),
)
TOML_SCALARS = st.one_of(JSON_SCALARS.filter(lambda v: v is not None), st.dates())


def values(scalars: st.SearchStrategy) -> st.SearchStrategy:
    """Numbers (half of them: the ranges), or scalars, lists and tables a few levels deep."""
    return st.one_of(
        st.floats(),
        ODD_NUMBERS,
        st.recursive(
            scalars,
            lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner),
            max_leaves=10,
        ),
    )


def _nodes(document: Any, path: tuple = ()) -> list[tuple]:
    """The path of every table entry and list item below ``document``."""
    found = []
    items = document.items() if isinstance(document, dict) else enumerate(document)
    for key, value in items:
        found.append((*path, key))
        if isinstance(value, dict | list):
            found.extend(_nodes(value, (*path, key)))
    return found


@st.composite
def mutated(draw, documents: list[dict], values: st.SearchStrategy) -> dict:
    """One of ``documents`` with one to three entries replaced, deleted or added."""
    document = copy.deepcopy(draw(st.sampled_from(documents)))
    for _ in range(draw(st.integers(1, 3))):
        nodes = _nodes(document)
        if not nodes:
            break
        *parent_path, key = draw(st.sampled_from(nodes))
        parent = document
        for part in parent_path:
            parent = parent[part]
        action = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        if action == "replace":
            parent[key] = draw(values)
        elif action == "delete":
            del parent[key]
        elif isinstance(parent, dict):
            parent[draw(st.text(max_size=8))] = draw(values)
        else:
            parent.append(draw(values))
    return document


def toml_text(document: dict) -> str:
    """``document`` as TOML: one ``key = value`` line per entry, tables inline."""
    return "".join(f"{_toml_string(k)} = {_toml_value(v)}\n" for k, v in document.items())


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, datetime.date):
        return value.isoformat()
    if isinstance(value, list):
        return "[" + ", ".join(map(_toml_value, value)) + "]"
    return "{" + ", ".join(f"{_toml_string(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"


def _toml_string(text: str) -> str:
    def char(c: str) -> str:
        if c.isprintable() and c not in '"\\':
            return c
        return f"\\u{ord(c):04x}" if ord(c) < 0x10000 else f"\\U{ord(c):08x}"

    return '"' + "".join(map(char, text)) + '"'


@st.composite
def mutated_bytes(draw, original: bytes) -> bytes:
    """``original`` with a few bytes replaced, inserted or deleted (not UTF-8 at times)."""
    data = bytearray(original)
    for _ in range(draw(st.integers(1, 6))):
        at = draw(st.integers(0, len(data)))
        edit = draw(st.sampled_from(["replace", "insert", "delete"]))
        byte = draw(st.sampled_from(b'\x00"[]{}\xff\xc3') | st.integers(0, 255))
        if edit == "insert" or at == len(data):
            data.insert(at, byte)
        elif edit == "replace":
            data[at] = byte
        else:
            del data[at]
    return bytes(data)


def deep(opening: str, closing: str, prefix: str) -> st.SearchStrategy:
    """A document nesting ``opening`` ... ``closing`` up to 5000 deep."""
    return st.integers(0, 5000).map(lambda n: prefix + opening * n + "1" + closing * n)


def ends_cleanly(load: Callable[[Path], Any], path: Path) -> Any:
    """``load(path)``, or None after a ConfigError of one line that names the file."""
    try:
        return load(path)
    except ConfigError as error:
        message = str(error)
        assert "\n" not in message and len(message) < 800, message
        assert str(path) in message, message
        return None


def check_config(path: Path, overrides: tuple[str, ...] = ()) -> None:
    config = ends_cleanly(lambda p: load_rig_config(p, overrides), path)
    if config is None:
        return
    json.dumps(to_dict(config), allow_nan=False)  # what loads can be recorded with a session
    if config.rig.backend == "sim":  # and the simulator's truth is a calibration that loads
        truth = truth_calibration(SimRigConfig.from_dict(config.sim))
        RigCalibration.from_data(json.loads(json.dumps(truth.as_dict())))


def check_calibration(path: Path) -> None:
    calibration = ends_cleanly(load_calibration, path)
    if calibration is None:
        return
    json.dumps(calibration.as_dict(), allow_nan=False)
    if isinstance(calibration, RigCalibration):
        part_status(calibration, None, NOW)
        missing_message(calibration)


def in_directory(name: str, content: bytes | str, check: Callable[[Path], None]) -> None:
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / name
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        check(path)


# -- configs ------------------------------------------------------------------------------


@EXAMPLES
@given(mutated(CONFIGS, values(TOML_SCALARS)))
def test_mutated_configs_load_or_are_refused_clearly(document: dict) -> None:
    in_directory("rig.toml", toml_text(document), check_config)


OVERRIDE_KEYS = st.sampled_from(["capture.fps", "cameras.rs.width", "sim.rs", "rig", "x.y"])


@EXAMPLES
@given(
    st.sampled_from(CONFIGS),
    st.lists(st.tuples(OVERRIDE_KEYS, values(TOML_SCALARS)), max_size=3),
)
def test_overrides_load_or_are_refused_clearly(document: dict, overrides: list) -> None:
    items = tuple(f"{key}={_toml_value(value)}" for key, value in overrides)
    in_directory("rig.toml", toml_text(document), lambda path: check_config(path, items))


@EXAMPLES
@given(
    st.one_of(
        st.binary(max_size=400),
        mutated_bytes(CONFIG_FILES[0].read_bytes()),
        mutated_bytes(CONFIG_FILES[1].read_bytes()),
        deep("[", "]", "a = ").map(str.encode),
        deep("{a=", "}", "a = ").map(str.encode),
        st.integers(0, 3000).map(lambda n: (".".join(["a"] * (n + 1)) + " = 1").encode()),
    )
)
def test_config_bytes_load_or_are_refused_clearly(content: bytes) -> None:
    in_directory("rig.toml", content, check_config)


# -- calibrations -------------------------------------------------------------------------


@EXAMPLES
@given(mutated(CALIBRATIONS, values(JSON_SCALARS)))
def test_mutated_calibrations_load_or_are_refused_clearly(document: dict) -> None:
    in_directory("cal.json", json.dumps(document), check_calibration)


@EXAMPLES
@given(
    st.one_of(
        st.binary(max_size=400),
        mutated_bytes(json.dumps(CALIBRATIONS[0], indent=1).encode()),
        mutated_bytes(json.dumps(CALIBRATIONS[2]).encode()),
        deep("[", "]", "").map(str.encode),
        deep('{"a": ', "}", "").map(str.encode),
    )
)
def test_calibration_bytes_load_or_are_refused_clearly(content: bytes) -> None:
    in_directory("cal.json", content, check_calibration)


@settings(EXAMPLES, max_examples=40)
@given(
    st.one_of(
        mutated(CALIBRATIONS, values(JSON_SCALARS)).map(json.dumps).map(str.encode),
        mutated_bytes(json.dumps(CALIBRATIONS[0]).encode()),
    )
)
def test_a_bad_file_in_the_store_does_not_hide_the_good_one(content: bytes) -> None:
    with tempfile.TemporaryDirectory() as directory:
        store = CalibrationStore(directory)
        store.save(TRUTH)
        store.use(TRUTH.calibration_id)
        (Path(directory) / "zz-other.json").write_bytes(content)
        result = CliRunner().invoke(main, ["calibrate", "list", "--store", directory, "--json"])
        assert result.exit_code == 0, result.output
        listed = json.loads(result.stdout)["calibrations"]
        assert len(listed) == 2 and TRUTH.calibration_id in {e["calibration_id"] for e in listed}
        for entry in listed:
            assert (entry["kind"] == "unreadable") == bool(entry["error"])
            assert entry["path"] in entry["error"] or not entry["error"]
