"""`rig calibrate ... --live N` through the daemon: still views of a board shown in turn; and
one calibration store for `rig calibrate status`, `show` and `list`, daemon or not."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from calibration.store import load_calibration
from rig.backends.sim.rig import SimRigConfig
from rig.daemon.control import request
from rig.testing.cli import PACKAGE_ROOT, run_rig
from rig.testing.sim_rig import SIM_CONFIG, SimRig
from tests.support import ActivityWatch
from tests.test_calibration import (
    BOARD_ARGS,
    POSES,
    rig_config,
    trajectory_for,
    true_mapping_error_px,
)


def _poses_overrides(config: SimRigConfig) -> list[str]:
    """The rig holds each calibration pose for 0.6 s in turn, looking at the board."""
    from rig.backends.sim.render import Camera
    from rig.backends.sim.render import CameraConfig as RenderConfig

    k_rs = Camera(RenderConfig(config.rs.intrinsics)).K
    starts = [trajectory_for(pose, k_rs) for pose in POSES]
    rotations = ", ".join(str(list(s["start_rotation_deg"])) for s in starts)
    positions = ", ".join(str(list(s["start_position_m"])) for s in starts)
    gs = config.gs
    return [
        "sim.trajectory.kind=poses",
        f"sim.trajectory.rotations_deg=[{rotations}]",
        f"sim.trajectory.positions_m=[{positions}]",
        "sim.trajectory.hold_s=0.6",
        "sim.scene.charuco.dictionary=DICT_5X5_250",
        "sim.scene.charuco.centre_m=[0.0, 0.0, 2.0]",
        f"sim.gs.intrinsics.fx_px={gs.intrinsics.fx_px}",
        f"sim.gs.intrinsics.fy_px={gs.intrinsics.fy_px}",
        f"sim.gs.intrinsics.cx_px={gs.intrinsics.cx_px}",
        f"sim.gs.intrinsics.cy_px={gs.intrinsics.cy_px}",
        f"sim.gs.intrinsics.dist={list(gs.intrinsics.dist)}",
        f"sim.gs.beam_splitter.rotation_deg={list(gs.beam_splitter.rotation_deg)}",
    ]


def test_live_views_calibrate_the_rig_to_the_true_mapping(sim_rig_factory) -> None:
    config = rig_config()
    sim_rig: SimRig = sim_rig_factory(*_poses_overrides(config))
    common = [*sim_rig.config_options, *BOARD_ARGS, "--json"]
    rs = sim_rig.rig(
        "calibrate", "intrinsics", "--camera", "rs", "--live", str(len(POSES)), *common,
        timeout=300,
    )  # fmt: skip
    assert rs.returncode == 0, rs.stdout + rs.stderr
    captured = rs.stderr.split("captured ", 1)[1].split(" views into ")
    assert int(captured[0]) == len(POSES)
    capture_dir = captured[1].split()[0]
    gs = run_rig(
        "calibrate", "intrinsics", "--camera", "gs", "--images", f"{capture_dir}/gs", *common
    )
    assert gs.returncode == 0, gs.stdout + gs.stderr
    homography = run_rig(
        "calibrate", "homography", "--rs", f"{capture_dir}/rs", "--gs", f"{capture_dir}/gs", *common
    )
    assert homography.returncode == 0, homography.stdout + homography.stderr
    out = json.loads(homography.stdout)
    assert out["n_views"] >= len(POSES) - 1 and out["rms_px"] < 0.4
    error = true_mapping_error_px(load_calibration(out["path"]), config)  # optics truth
    assert np.sqrt(np.mean(error**2)) < 0.3, np.sqrt(np.mean(error**2))


def test_live_capture_without_a_still_board_gives_advice(sim_rig: SimRig) -> None:
    result = sim_rig.rig(  # hand-held motion: never still
        "calibrate", "intrinsics", "--camera", "rs", "--live", "5", "--live-timeout-s", "4",
        *sim_rig.config_options, *BOARD_ARGS,
        timeout=300,
    )  # fmt: skip
    assert result.returncode != 0 and "hold the board still" in result.stderr


def test_rig_status_counts_the_views_a_live_capture_keeps(sim_rig_factory) -> None:
    views = 3
    held = "sim.trajectory.hold_s=1.5"  # each view's count shows for a while
    sim_rig: SimRig = sim_rig_factory(*_poses_overrides(rig_config()), held)
    with ActivityWatch(sim_rig.socket_path) as watch:
        reply = request(
            sim_rig.socket_path, "capture_views", timeout_s=120.0, views=views,
            capture_timeout_s=60.0,
        )  # fmt: skip
    assert reply["views"] == views
    capture = watch.of("view capture")
    assert {(activity["total"], activity["unit"]) for activity in capture} == {(views, "view")}
    done = [activity["done"] for activity in capture]
    # counting up while the capture runs (a loaded host's poll can miss a step)
    assert done == sorted(done) and max(done) <= views, done
    assert any(0 < count < views for count in done), done
    assert request(sim_rig.socket_path, "status")["activity"] is None  # ended with the run


def _calibrate_json(*args: str, env: dict[str, str] | None = None) -> dict:
    result = run_rig("calibrate", *args, "--json", env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(result.stdout)


def _one_store(config: tuple[str, ...], socket: Path, env: dict[str, str] | None = None):
    """What status, show and list say (same config, same daemon socket): they agree."""
    status = _calibrate_json("status", *config, "--socket", str(socket), env=env)
    shown = _calibrate_json("show", *config, env=env)
    listed = _calibrate_json("list", *config, env=env)
    assert status["store"] == listed["store"]
    assert status["calibration_id"] == shown["calibration_id"] == listed["in_force"] != ""
    return status


def test_status_show_and_list_name_the_configs_store(sim_rig: SimRig, tmp_path: Path) -> None:
    status = _one_store(sim_rig.config_options, sim_rig.socket_path)
    assert status["store"] == str(sim_rig.calibration_path.parent)
    assert status["daemon"] and status["daemon_calibration"] is None
    assert status["cameras"]  # the daemon's cameras: staleness checked against them

    # another config's store beside the running daemon: its calibration, the daemon named
    other = tmp_path / "other" / "current.json"
    other_config = ("--config", str(SIM_CONFIG), "--set", f'rig.calibration="{other}"')
    assert run_rig("sim", "calibration", *other_config).returncode == 0
    status = _one_store(other_config, sim_rig.socket_path)
    assert status["store"] == str(other.parent) and status["path"] == str(other)
    daemon_runs = request(sim_rig.socket_path, "calibration_status")["calibration_id"]
    assert status["daemon_calibration"] == {
        "calibration_id": daemon_runs,
        "path": str(sim_rig.calibration_path),
    }
    text = sim_rig.rig("calibrate", "status", *other_config).stdout
    assert f"in force: {status['calibration_id']} ({other})" in text
    assert f"the daemon runs {daemon_runs} from {sim_rig.calibration_path}" in text


def test_after_the_demos_calibration_status_and_show_agree(tmp_path: Path) -> None:
    """make demo writes the simulator's truth into configs/sim.toml's store, and its daemon
    has stopped: status, show and list (with $RIG_CONFIG) name that store and calibration."""
    config = tmp_path / "configs" / "sim.toml"  # its data paths lead to tmp_path / "data"
    config.parent.mkdir()
    shutil.copy(PACKAGE_ROOT / "configs" / "sim.toml", config)
    assert run_rig("sim", "calibration", "--config", str(config)).returncode == 0
    no_daemon = tmp_path / "stopped" / "rig.sock"
    status = _one_store((), no_daemon, env={"RIG_CONFIG": str(config)})
    assert status["store"] == str(tmp_path / "data" / "calibrations")
    assert not status["daemon"] and status["complete"]
