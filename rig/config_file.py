"""Loading a rig config file: TOML, ``--set`` overrides, the schema, the backend's own check.

The schema is :mod:`rig.config`; the backend named in ``rig.backend`` validates its own
table (the simulator its ``[sim]`` table) through :mod:`rig.backends.registry`. A
malformed config never half-applies: every error is one ConfigError naming the file, the
key, the value and the fix.
"""

from __future__ import annotations

import os
import tempfile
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


def save_camera_settings(path: str | Path, settings: dict[str, dict[str, float]]) -> None:
    """Write ``settings`` ({"rs": {"exposure_us": 1500.0}, ...}) into the config file's
    ``[cameras.rs]``/``[cameras.gs]`` tables, keeping its comments and layout (tomlkit).

    The edited file is checked like any config first and replaces the old one in one
    rename: a refused edit or a failed write leaves the file as it was.
    """
    import tomlkit

    path = Path(path)
    load_rig_config(path)  # the file as it is must be a good config
    document = tomlkit.parse(path.read_text(encoding="utf-8"))
    cameras = document.setdefault("cameras", tomlkit.table())
    for name, values in settings.items():
        section = cameras.setdefault(name, tomlkit.table())
        for key, value in values.items():
            section[key] = value
    text = tomlkit.dumps(document)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as out:
            out.write(text)
            out.flush()
            os.fsync(out.fileno())
        load_rig_config(temporary)  # the edited file is still a good config
        os.chmod(temporary, path.stat().st_mode & 0o777)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
