"""Loading a rig config file: TOML, ``--set`` overrides, the schema, the backend's own check.

The schema is :mod:`rig.config`; the backend named in ``rig.backend`` validates its own
table (the simulator its ``[sim]`` table) through :mod:`rig.backends.registry`. A
malformed config never half-applies: every error is one ConfigError naming the file, the
key, the value and the fix.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rig.backends.registry import backend_named
from rig.config import RigConfig
from strictdata import ConfigError, apply_overrides, from_dict, in_file, load_toml

CONFIG_FILE = "config file"


def load_rig_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> RigConfig:
    """Read a rig config and apply ``--set`` overrides; ConfigError naming any bad key."""
    path = Path(path)
    data = load_toml(path, CONFIG_FILE)
    with in_file(CONFIG_FILE, path):
        return rig_config_from_dict(
            apply_overrides(data, list(overrides)), base_dir=path.resolve().parent
        )


def rig_config_from_dict(raw: dict[str, Any], base_dir: Path | str = ".") -> RigConfig:
    """Validate a config dict (as parsed from TOML)."""
    raw = dict(raw)
    if "base_dir" in raw:
        raise ConfigError("base_dir is set from the config file's location, not in the file")
    config = from_dict(RigConfig, {**raw, "base_dir": str(base_dir)}, "")
    backend_named(config.rig.backend).validate(config)
    return config
