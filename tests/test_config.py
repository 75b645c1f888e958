"""Config loading: TOML, dotted overrides, strict conversion with named errors, backends."""

from __future__ import annotations

import enum
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from rig.backends.registry import BACKENDS, backend_named
from rig.config_file import load_rig_config, rig_config_from_dict
from strictdata import (
    MAX_FILE_BYTES,
    ConfigError,
    apply_overrides,
    from_dict,
    limited,
    load_json,
    load_toml,
    parse_override,
    to_dict,
)

REPO = Path(__file__).resolve().parents[1]


class Direction(enum.Enum):
    UP = "up"
    DOWN = "down"


@dataclass(frozen=True)
class Inner:
    line_time_us: float = 14.8
    rows: int = 1080


@dataclass(frozen=True)
class Outer:
    name: str = "rig"
    inner: Inner = field(default_factory=Inner)
    direction: Direction = Direction.UP
    anchors: tuple[float, ...] = (0.0, 0.5)
    limit_s: float | None = None


@dataclass(frozen=True)
class Strict:
    rows: int
    exposure_us: float = limited(1000.0, low=1.0, high=1e6, unit="us")
    point: tuple[float, float] = (0.0, 0.0)
    coefficients: tuple[float, ...] = limited((0.0,) * 4, counts=(4, 5))
    extra: dict = field(default_factory=dict)
    name: str = ""


def test_overrides_parse_toml_literals_and_nest() -> None:
    assert parse_override("sim.rs.line_time_us=18.7") == (["sim", "rs", "line_time_us"], 18.7)
    assert parse_override("a.b=[0, 0.25]") == (["a", "b"], [0, 0.25])
    assert parse_override("a=kitchen") == (["a"], "kitchen")
    config = apply_overrides({"sim": {"rs": {"rows": 10}}}, ["sim.rs.line_time_us=18.7"])
    assert config == {"sim": {"rs": {"rows": 10, "line_time_us": 18.7}}}


@pytest.mark.parametrize("text", ["novalue", "=3", "a..b=1"])
def test_bad_override_syntax_is_named(text: str) -> None:
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        parse_override(text)


def test_override_into_a_value_is_refused() -> None:
    with pytest.raises(ConfigError, match="sim.rs is a value"):
        apply_overrides({"sim": {"rs": 3}}, ["sim.rs.x=1"])


def test_from_dict_converts_and_round_trips() -> None:
    data = {"inner": {"line_time_us": 18, "rows": 720}, "direction": "down", "anchors": [0, 1]}
    outer = from_dict(Outer, data, "rig")
    assert outer.inner == Inner(18.0, 720) and outer.direction is Direction.DOWN
    assert outer.anchors == (0.0, 1.0)
    assert from_dict(Outer, to_dict(outer), "rig") == outer


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"inner": {"line_tme_us": 1}}, "unknown key rig.inner.line_tme_us; known keys"),
        ({"inner": {"rows": 1.5}}, "rig.inner.rows must be an integer"),
        ({"inner": {"line_time_us": "fast"}}, "rig.inner.line_time_us must be a number"),
        ({"direction": "sideways"}, "rig.direction must be one of 'up', 'down'"),
        ({"anchors": 0.5}, "rig.anchors must be a list"),
        ({"inner": 3}, "rig.inner must be a table"),
        ({"limit_s": "soon"}, "rig.limit_s must be a number"),
    ],
)
def test_from_dict_names_the_bad_key(data: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        from_dict(Outer, data, "rig")


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({}, "missing key s.rows"),
        ({"rows": 2**63}, r"s.rows = 9223372036854775808 is out of range for an integer"),
        ({"rows": 1, "exposure_us": 0.5}, r"s.exposure_us = 0.5 is out of range: set it between"),
        ({"rows": 1, "exposure_us": float("inf")}, "s.exposure_us = inf is not a finite number"),
        ({"rows": 1, "point": [1, 2, 3]}, r"s.point must be a list of 2, got \[1, 2, 3\]"),
        ({"rows": 1, "coefficients": [0.1]}, "s.coefficients = .* has 1 items; give 4 or 5"),
        ({"rows": 1, "coefficients": [float("nan")] * 4}, r"s.coefficients\[0\] = nan is not"),
        ({"rows": 1, "extra": {"a": [1, float("nan")]}}, r"s.extra.a\[1\] = nan is not a finite"),
        ({"rows": 1, "name": "a\0b"}, "s.name = 'a.x00b' contains a NUL character"),
        ({"rows": "x" * 1000}, r"s.rows must be an integer, got 'xxxx.*\.\.\..*'$"),
    ],
)
def test_from_dict_refuses_what_later_code_could_not_use(data: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as error:
        from_dict(Strict, data, "s")
    assert len(str(error.value)) < 200


def test_loaders_refuse_large_deep_and_non_object_files(tmp_path) -> None:
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * MAX_FILE_BYTES + "\n")
    with pytest.raises(ConfigError, match="larger than 1024 KiB"):
        load_toml(big)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 33 + "]" * 33)
    with pytest.raises(
        ConfigError, match=r"deep.json: \[0\]\[0\].* nests .* more than 32 deep; flatten it"
    ):
        load_json(deep)
    digits = tmp_path / "digits.json"
    digits.write_text('{"a": ' + "1" * 5000 + "}")
    with pytest.raises(ConfigError, match="not valid JSON: a number too long"):
        load_json(digits)
    array = tmp_path / "array.json"
    array.write_text("[1, 2]")
    with pytest.raises(ConfigError, match=r"must hold a JSON object \{...\}, got \[1, 2\]"):
        load_json(array, "calibration file")
    with pytest.raises(ConfigError, match="cannot be read"):
        load_json(tmp_path)


def test_load_toml_errors(tmp_path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_toml(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim\nx = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(bad)
    good = tmp_path / "good.toml"
    good.write_text("[sim.rs]\nline_time_us = 14.8\n")
    assert load_toml(good) == {"sim": {"rs": {"line_time_us": 14.8}}}


# --- the rig config and the backend registry --------------------------------------------------


def test_rig_config_refuses_a_backend_the_registry_does_not_know() -> None:
    with pytest.raises(ConfigError, match=r"must be 'sim' \(the simulated rig\) or 'oak' .*'usb'"):
        rig_config_from_dict({"rig": {"backend": "usb"}})


def test_sim_backend_validates_its_own_table_at_load() -> None:
    with pytest.raises(ConfigError, match="no_such_key"):
        rig_config_from_dict({"rig": {"backend": "sim"}, "sim": {"no_such_key": 1}})
    # The table is the simulator's: another backend does not read it.
    config = rig_config_from_dict({"rig": {"backend": "oak"}, "sim": {"no_such_key": 1}})
    assert config.rig.backend == "oak"


@pytest.mark.parametrize("name", sorted(BACKENDS))
def test_every_registered_backend_accepts_the_shipped_configs(name: str) -> None:
    config = load_rig_config(REPO / "configs" / f"{name}.toml")
    assert backend_named(config.rig.backend) is BACKENDS[name]


def test_loading_a_config_imports_neither_the_simulator_nor_depthai() -> None:
    code = (
        "import sys; from rig.config_file import rig_config_from_dict; "
        "rig_config_from_dict({'rig': {'backend': 'oak'}}); "
        "print(sorted(m for m in ('depthai', 'rig.backends.sim.rig') if m in sys.modules))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert result.stdout.strip() == "[]"
