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
from strictdata import ConfigError, apply_overrides, from_dict, load_toml, parse_override, to_dict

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
