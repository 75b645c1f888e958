"""Exposure and gain changed live on the running rig (`rig camera set`), and saved."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from capture_sessions.qa.images import read_pair_images
from capture_sessions.store import open_session
from rig.config import RigConfig
from rig.engine.camera_controls import camera_settings, with_camera_settings
from rig.testing.sim_rig import SimRig
from strictdata import ConfigError

STATIC = ("sim.trajectory.kind=static",)


def test_settings_outside_the_configs_limits_name_the_key() -> None:
    config = RigConfig()
    changed = with_camera_settings(config, {"gs": {"exposure_us": 1500.0}})
    assert camera_settings(changed)["gs"] == {"exposure_us": 1500.0, "iso_gain": 100.0}
    assert camera_settings(changed)["rs"] == camera_settings(config)["rs"]
    with pytest.raises(ConfigError, match=r"cameras\.rs\.iso_gain"):
        with_camera_settings(config, {"rs": {"iso_gain": 0.5}})
    with pytest.raises(ConfigError, match="the live controls are"):
        with_camera_settings(config, {"rs": {"width": 320}})


def _gs_images(session_dir: Path) -> tuple[np.ndarray, list[float]]:
    """The session's GS images (mean over its pairs) and the exposures its pairs recorded."""
    reader = open_session(session_dir)
    files = reader.files()
    images, exposures = [], []
    for record in reader.pairs():
        size = (record["width"], record["height"])
        index = record["pair_index"]
        _, gs = read_pair_images(session_dir, files[index]["rs"], files[index]["gs"], size)
        images.append(gs.astype(np.float64))
        exposures.append(record["gs_exposure_us"])
    return np.mean(images, axis=0), exposures


@pytest.mark.sim_rig(*STATIC)
def test_a_live_exposure_change_reaches_the_frames_and_is_saved(
    sim_rig: SimRig, tmp_path: Path
) -> None:
    config_path = tmp_path / "rig.toml"  # a copy: the daemon may run the project's own
    config_path.write_text(sim_rig.config_path.read_text())
    shown = json.loads(sim_rig.rig("camera", "show", "--json").stdout)
    configured = tomllib.loads(config_path.read_text())["cameras"]["gs"]
    assert shown["gs"]["exposure_us"] == configured["exposure_us"]
    exposure_us = shown["gs"]["exposure_us"]
    before, exposures = _gs_images(sim_rig.record("--scene", "before", "--pairs", "6"))
    assert set(exposures) == {exposure_us}

    config_text = config_path.read_text()
    doubled = f"gs.exposure_us={2 * exposure_us:g}"
    result = sim_rig.rig("camera", "set", doubled, "--save", "--config", str(config_path))
    assert result.returncode == 0, result.stderr
    assert f"gs: exposure {2 * exposure_us:g} us" in result.stdout and "saved to" in result.stdout
    after, exposures = _gs_images(sim_rig.record("--scene", "after", "--pairs", "6"))
    assert set(exposures) == {2 * exposure_us}  # the frames and the records carry it
    mid_grey = (before > 20) & (before < 100)  # twice as bright, nowhere near saturation
    assert mid_grey.mean() > 0.2
    assert np.median(after[mid_grey] / before[mid_grey]) == pytest.approx(2.0, rel=0.05)

    saved = tomllib.loads(config_path.read_text())
    assert saved["cameras"]["gs"]["exposure_us"] == 2 * exposure_us
    assert saved["cameras"]["rs"] == tomllib.loads(config_text)["cameras"]["rs"]
    kept = [line for line in config_text.splitlines() if line.startswith("#")]
    assert kept and all(line in config_path.read_text() for line in kept)  # comments


@pytest.mark.sim_rig(*STATIC)
def test_an_exposure_the_anchors_cannot_take_changes_nothing(
    sim_rig: SimRig, tmp_path: Path
) -> None:
    config_path = tmp_path / "rig.toml"
    config_text = sim_rig.config_path.read_text()
    config_path.write_text(config_text)
    too_long = sim_rig.rig(
        "camera", "set", "rs.exposure_us=20000", "--save", "--config", str(config_path)
    )
    assert too_long.returncode != 0
    assert "not applied: the configured capture would not be feasible" in too_long.stderr
    out_of_range = sim_rig.rig("camera", "set", "gs.iso_gain=0.5")
    assert out_of_range.returncode != 0 and "iso_gain" in out_of_range.stderr
    bad_key = sim_rig.rig("camera", "set", "gs.width=320")
    assert bad_key.returncode == 2 and "KEY one of" in bad_key.stderr
    shown = json.loads(sim_rig.rig("camera", "show", "--json").stdout)
    configured = tomllib.loads(config_text)["cameras"]
    assert shown["rs"]["exposure_us"] == configured["rs"]["exposure_us"]
    assert shown["gs"]["iso_gain"] == configured["gs"].get("iso_gain", 100.0)
    assert config_path.read_text() == config_text
    started = sim_rig.rig("session", "start", "--scene", "busy", "--duration", "3")
    assert started.returncode == 0, started.stderr
    during = sim_rig.rig("camera", "set", "gs.exposure_us=1500")
    assert during.returncode != 0 and "stop it first" in during.stderr
    assert sim_rig.rig("session", "stop").returncode == 0
