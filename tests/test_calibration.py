"""Offline calibration on the simulated rig: ChArUco detection, intrinsics, homography, store.

Views are rendered, never downloaded: a static rig placed so that the board (fixed in the
world) appears at chosen image positions, distances and tilts; the GS camera looks
through a rotated, mirroring beam splitter and has its own intrinsics and distortion.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from calibration.charuco import BoardDetector, BoardSpec, CalibrationInputError
from calibration.distortion import distort_pixels, undistort_pixels
from calibration.homography import calibrate_homography, map_points
from calibration.intrinsics import ScreeningLimits, calibrate_intrinsics
from calibration.model import RigCalibration
from calibration.store import (
    CalibrationStore,
    IntrinsicsCalibration,
    StoreError,
    load_calibration,
)
from rig.backends.sim.charuco_board import CharucoConfig
from rig.backends.sim.optics import project
from rig.backends.sim.render import Camera, CameraConfig, render_gs, render_rs
from rig.backends.sim.rig import SimRigConfig, truth_calibration
from rig.backends.sim.scene import SceneConfig, build_scene
from rig.backends.sim.trajectory import trajectory_from_config
from rig.cli.calibrate import calibrate
from rig.testing.cli import run_rig

BOARD_CONFIG = CharucoConfig(dictionary="DICT_5X5_250", centre_m=(0.0, 0.0, 2.0))
BOARD = BoardSpec(11, 8, 60.0, 45.0, "DICT_5X5_250")
BOARD_ARGS = ["--board-squares", "11x8", "--square-mm", "60", "--marker-mm", "45"]
LINE_TIME_US, RS_EXPOSURE_US, GS_EXPOSURE_US = 40.0, 2000.0, 1000.0
POSES = [  # board centre (pixel), distance (m), board rotation vector (deg) in the RS frame
    ((320, 200), 1.3, (0, 0, 0)),
    ((160, 100), 1.4, (25, -20, 5)),
    ((480, 100), 1.4, (25, 20, -5)),
    ((160, 300), 1.4, (-25, -20, 0)),
    ((480, 300), 1.4, (-25, 20, 10)),
    ((320, 200), 1.0, (0, 35, 0)),
    ((320, 200), 1.0, (35, 0, 0)),
    ((320, 200), 1.0, (0, -35, 0)),
    ((320, 200), 1.0, (-35, 0, 0)),
    ((100, 200), 1.5, (0, -30, 0)),
    ((540, 200), 1.5, (0, 30, 0)),
    ((320, 80), 1.5, (30, 0, 0)),
    ((320, 320), 1.5, (-30, 0, 0)),
    ((250, 220), 0.9, (10, 10, 30)),
    ((390, 180), 1.8, (-15, 15, -20)),
]
NEAR_POSES = [((320, 200), 0.7, (0, 10, 0)), ((320, 200), 0.75, (10, 0, 0))]


def rig_config(baseline_m: float = 0.0) -> SimRigConfig:
    """Mirror, a 1-2 degree splitter rotation, GS intrinsics offset from the RS ones."""
    gs_intrinsics = {"fx_px": 505.0, "fy_px": 504.0, "cx_px": 331.0, "cy_px": 190.0}
    return SimRigConfig.from_dict(
        {
            "trajectory": {"kind": "static"},
            "gs": {
                "intrinsics": {**gs_intrinsics, "dist": [-0.09, 0.03, -2e-4, 5e-4, 0.0]},
                "beam_splitter": {
                    "rotation_deg": [1.0, -1.5, 2.0],
                    "baseline_m": [baseline_m, 0.0, 0.0],
                },
            },
        }
    )


def cameras(config: SimRigConfig) -> tuple[Camera, Camera]:
    rs, gs = config.rs, config.gs
    return (
        Camera(CameraConfig(rs.intrinsics, True, rs.noise_sigma_dn, rs.seed)),
        Camera(CameraConfig(gs.intrinsics, False, gs.noise_sigma_dn, gs.seed, gs.beam_splitter)),
    )


def trajectory_for(pose, k_rs: np.ndarray, angular_velocity_deg_s=None) -> dict:
    """A trajectory whose start pose shows the board at ``pose`` (optionally spinning)."""
    (u, v), distance_m, rotation_deg = pose
    board_in_rig, _ = cv2.Rodrigues(np.deg2rad(np.asarray(rotation_deg, dtype=float)))
    centre_in_rig = distance_m * np.array(
        [(u - k_rs[0, 2]) / k_rs[0, 0], (v - k_rs[1, 2]) / k_rs[1, 1], 1.0]
    )
    rig_to_world = board_in_rig.T  # the board's own rotation in the world is identity
    position = np.asarray(BOARD_CONFIG.centre_m) - rig_to_world @ centre_in_rig
    rotvec, _ = cv2.Rodrigues(rig_to_world)
    start = {
        "start_rotation_deg": np.rad2deg(rotvec.ravel()).tolist(),
        "start_position_m": position.tolist(),
    }
    if angular_velocity_deg_s is not None:
        return {"kind": "constant", "angular_velocity_deg_s": angular_velocity_deg_s, **start}
    return {"kind": "static", **start}


SPIN_AXES = ((0, 1, 0), (1, 0, 0), (0, -1, 0), (-1, 0, 0))


def render_pairs(
    config: SimRigConfig, poses, spin_deg_s: float = 0.0, with_board: bool = True, prefix: str = ""
):
    """(name, RS grey, GS grey) per pose; ``spin_deg_s`` turns the rig (yaw, pitch, ...)."""
    scene = build_scene(SceneConfig(charuco=BOARD_CONFIG if with_board else None))
    rs_cam, gs_cam = cameras(config)
    pairs = []
    for i, pose in enumerate(poses):
        spin = [spin_deg_s * a for a in SPIN_AXES[i % len(SPIN_AXES)]] if spin_deg_s else None
        trajectory = trajectory_from_config(trajectory_for(pose, rs_cam.K, spin))
        rs = render_rs(scene, trajectory, rs_cam, 0.0, LINE_TIME_US, RS_EXPOSURE_US)
        gs = render_gs(scene, trajectory, gs_cam, 0.0, GS_EXPOSURE_US)
        pairs.append((f"{prefix}view{i:02d}.png", cv2.cvtColor(rs, cv2.COLOR_RGB2GRAY), gs))
    return pairs


def write_folders(root: Path, pairs) -> tuple[Path, Path]:
    rs_dir, gs_dir = root / "rs", root / "gs"
    for directory in (rs_dir, gs_dir):
        directory.mkdir(parents=True)
    for name, rs, gs in pairs:
        cv2.imwrite(str(rs_dir / name), rs)
        cv2.imwrite(str(gs_dir / name), gs)
    return rs_dir, gs_dir


@pytest.fixture(scope="module")
def config() -> SimRigConfig:
    return rig_config()


@pytest.fixture(scope="module")
def pairs(config):
    return render_pairs(config, POSES)


@pytest.fixture(scope="module")
def folders(tmp_path_factory, pairs) -> tuple[Path, Path]:
    return write_folders(tmp_path_factory.mktemp("views"), pairs)


def store_with_truth(root: Path, config: SimRigConfig) -> tuple[CalibrationStore, RigCalibration]:
    """A store whose current.json is the simulator's truth (the timing source)."""
    store = CalibrationStore(root)
    truth = truth_calibration(config)
    store.save(truth)
    store.use(truth.calibration_id)
    return store, truth


def invoke(*args: str):
    return CliRunner().invoke(calibrate, [str(a) for a in args], catch_exceptions=False)


def true_mapping_error_px(calibration: RigCalibration, config: SimRigConfig) -> np.ndarray:
    """|estimated - true| raw RS position of raw GS pixels over a grid seen by both cameras."""
    truth = truth_calibration(config)
    u, v = np.meshgrid(np.arange(10.0, 631.0, 10.0), np.arange(10.0, 391.0, 10.0))
    gs_raw = np.column_stack([u.ravel(), v.ravel()])

    def to_rs(cal: RigCalibration) -> np.ndarray:
        gs_undistorted = undistort_pixels(cal.gs.camera_matrix, cal.gs.dist, gs_raw)
        rs_undistorted = map_points(cal.homography, gs_undistorted)
        return distort_pixels(cal.rs.camera_matrix, cal.rs.dist, rs_undistorted)

    expected = to_rs(truth)
    inside = np.all((expected > 0) & (expected < [639, 399]), axis=1)
    return np.linalg.norm(to_rs(calibration) - expected, axis=1)[inside]


# -- detection ---------------------------------------------------------------------------


def test_mirrored_gs_board_is_found_and_mapped_back(config, pairs) -> None:
    name, _, gs = pairs[0]
    detector = BoardDetector(BOARD)
    assert detector.detect(gs, mirrored=False).n_corners == 0  # markers do not decode mirrored
    detection = detector.detect(gs)
    assert detection.mirrored and detection.n_corners > 60
    # The corners sit where the simulator projects the board corners into the GS camera.
    scene = build_scene(SceneConfig(charuco=BOARD_CONFIG))
    _, gs_cam = cameras(config)
    rotation, position = trajectory_from_config(
        trajectory_for(POSES[0], cameras(config)[0].K)
    ).pose_at(0.0)
    world = scene.charuco_corners_world()[detection.ids]
    in_gs = (
        (world - position[0] - rotation[0] @ gs_cam.centre_in_rig_m) @ rotation[0]
    ) @ gs_cam.cam_from_rig.T
    expected = project(gs_cam.K, gs_cam.dist, in_gs)
    assert np.median(np.linalg.norm(detection.corners_px - expected, axis=1)) < 0.15


# -- intrinsics --------------------------------------------------------------------------


@pytest.mark.parametrize("camera", ["rs", "gs"])
def test_intrinsics_recover_the_simulated_lens(config, pairs, camera) -> None:
    views = [(name, rs if camera == "rs" else gs) for name, rs, gs in pairs]
    result = calibrate_intrinsics(views, BOARD, camera)
    truth = getattr(truth_calibration(config), camera)
    found = result.intrinsics
    assert result.n_views == len(POSES) and result.rms_px < 0.3
    assert abs(found.fx_px - truth.fx_px) < 1.0 and abs(found.fy_px - truth.fy_px) < 1.0
    assert abs(found.cx_px - truth.cx_px) < 1.5 and abs(found.cy_px - truth.cy_px) < 1.5
    # The lens model as a whole: where it puts raw pixels once undistorted.
    u, v = np.meshgrid(np.arange(0.0, 640.0, 20.0), np.arange(0.0, 400.0, 20.0))
    raw = np.column_stack([u.ravel(), v.ravel()])
    found_px = undistort_pixels(found.camera_matrix, found.dist, raw)
    error_px = np.linalg.norm(
        found_px - undistort_pixels(truth.camera_matrix, truth.dist, raw), axis=1
    )
    assert error_px.max() < 0.6 and np.sqrt(np.mean(error_px**2)) < 0.2
    assert result.missing_poses == ()
    assert all(v.blur_px < 1.2 for v in result.views)


def test_intrinsics_reject_blurred_moving_and_duplicate_views(config, pairs) -> None:
    views = [(name, rs) for name, rs, _ in pairs[:10]]
    views.append(("copy.png", views[3][1].copy()))
    (_, near, _), *_ = render_pairs(config, [((320, 200), 0.6, (0, 0, 0))])
    views.append(("near.png", near))  # sharp: edges spread ~1.2 px
    views.append(("blurred.png", cv2.GaussianBlur(near, (0, 0), 1.5)))
    moving = render_pairs(config, POSES[11:14], spin_deg_s=120.0, prefix="moving-")
    views += [(name, rs) for name, rs, _ in moving]
    result = calibrate_intrinsics(views, BOARD, "rs")
    reasons = {v.name: v.rejected for v in result.views}
    assert reasons["copy.png"] == "same board pose as view03.png"
    assert reasons["blurred.png"].startswith("blurred")
    assert all("moved during the rolling-shutter readout" in reasons[n] for n, *_ in moving)
    assert sum(1 for r in reasons.values() if r) == 5  # nothing else rejected
    truth = truth_calibration(config).rs
    assert abs(result.intrinsics.fx_px - truth.fx_px) < 1.5


def test_missing_poses_are_named(config, pairs) -> None:
    centred = [
        ((320, 200), 1.5, (0, 0, 0)),
        ((320, 200), 1.3, (25, 0, 0)),
        ((320, 200), 1.7, (0, 0, 30)),
    ]
    views = [(name, rs) for name, rs, _ in render_pairs(config, centred)]
    result = calibrate_intrinsics(views, BOARD, "rs", limits=ScreeningLimits(min_views=3))
    regions, tilt = result.missing_poses  # the 25 deg tilt about x is seen: two hints
    assert "top-left" in regions and "bottom-right" in regions and " centre," not in regions
    assert "about the vertical axis (largest 0 deg)" in tilt
    full = calibrate_intrinsics([(name, rs) for name, rs, _ in pairs], BOARD, "rs")
    assert full.missing_poses == ()


# -- homography --------------------------------------------------------------------------


def test_cli_calibrates_the_rig_to_the_true_mapping(tmp_path, config, folders) -> None:
    store, truth = store_with_truth(tmp_path / "store", config)
    rs_dir, gs_dir = folders
    ids = {}
    for camera, folder in (("rs", rs_dir), ("gs", gs_dir)):
        result = invoke(
            "intrinsics", "--camera", camera, "--images", folder, *BOARD_ARGS,
            "--store", store.root, "--json",
        )  # fmt: skip
        assert result.exit_code == 0, result.output
        out = json.loads(result.stdout)
        assert out["n_views"] == len(POSES) and out["rms_px"] < 0.3
        assert len(out["views"]) == len(POSES) and "rms_px" in out["views"][0]
        ids[camera] = out["calibration_id"]
        assert (Path(out["report"]).parent / "residuals.png").exists()
    result = invoke("homography", "--rs", rs_dir, "--gs", gs_dir, *BOARD_ARGS,
                    "--store", store.root, "--json")  # fmt: skip
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    h = np.array(out["homography_gs_to_rs"])
    assert h.shape == (3, 3) and np.linalg.det(h[:2, :2]) < 0  # the mirror
    assert out["n_views"] == len(POSES) and out["inlier_share"] > 0.97
    assert out["rms_px"] < 0.4 and out["max_px"] < 1.5
    assert out["sources"] == {
        "rs_intrinsics": ids["rs"], "gs_intrinsics": ids["gs"], "timing": truth.calibration_id,
    }  # fmt: skip
    calibration = load_calibration(out["path"])
    error = true_mapping_error_px(calibration, config)
    assert np.sqrt(np.mean(error**2)) < 0.3, np.sqrt(np.mean(error**2))
    assert calibration.timing == truth.timing and calibration.rs.serial == "sim-rs"
    assert calibration.board["squares_x"] == 11 and calibration.software_version
    report = Path(out["report"])
    assert {"corners.png", "residuals.png", "overlay.png"} <= {
        p.name for p in report.parent.iterdir()
    }
    assert "GS->RS homography" in report.read_text()
    # Put it in force; the daemon's file (current.json) now loads it.
    assert invoke("use", out["calibration_id"], "--store", store.root).exit_code == 0
    assert RigCalibration.load(store.current_link).calibration_id == out["calibration_id"]
    listed = json.loads(invoke("list", "--store", store.root, "--json").stdout)
    assert listed["in_force"] == out["calibration_id"]
    assert [c["kind"] for c in listed["calibrations"]] == ["rig", "intrinsics", "intrinsics", "rig"]
    shown = json.loads(invoke("show", "--store", store.root, "--json").stdout)
    assert shown["calibration_id"] == out["calibration_id"]


def test_parallax_of_an_offset_camera_at_two_distances() -> None:
    for baseline_mm in (0.0, 5.0):
        config = rig_config(baseline_mm / 1000)
        truth = truth_calibration(config)
        pairs = render_pairs(config, POSES[:9] + NEAR_POSES)
        result = calibrate_homography(pairs, BOARD, truth.rs, truth.gs)
        near, far = result.distance_groups[0], result.distance_groups[-1]
        assert far.distance_mm > 1.25 * near.distance_mm
        if baseline_mm == 0:
            assert max(g.parallax_px for g in result.distance_groups) < 0.3
            assert np.linalg.norm(result.baseline_mm) < 1.0 and result.hints == ()
            continue
        np.testing.assert_allclose(result.baseline_mm, (5.0, 0.0, 0.0), atol=1.0)
        for group in (near, far):  # f b / Z
            assert group.parallax_px == pytest.approx(500 * 5.0 / group.distance_mm, rel=0.15)
        assert "move the GS camera" in result.hints[0]


def test_homography_rejects_a_moving_board(config, pairs) -> None:
    truth = truth_calibration(config)
    moving = render_pairs(config, POSES[11:13], spin_deg_s=40.0, prefix="moving-")
    result = calibrate_homography(pairs[:12] + moving, BOARD, truth.rs, truth.gs)
    reasons = {p.name: p.rejected for p in result.pairs}
    assert all("board moved" in reasons[name] for name, *_ in moving), reasons
    assert result.n_views == 12 and result.rms_px < 0.3
    everything_moving = render_pairs(config, POSES[:8], spin_deg_s=40.0)
    with pytest.raises(CalibrationInputError, match="disagree by .* px RMS.*Hold the board still"):
        calibrate_homography(everything_moving, BOARD, truth.rs, truth.gs)


# -- bad input through the CLI: a clear error and no calibration ---------------------------


@pytest.fixture()
def empty_store(tmp_path, config) -> CalibrationStore:
    store, _ = store_with_truth(tmp_path / "store", config)
    return store


def _fails(store: CalibrationStore, *args: str) -> str:
    before = [e.calibration_id for e in store.entries()]
    result = invoke(*args, "--store", store.root)
    assert result.exit_code != 0
    assert [e.calibration_id for e in store.entries()] == before  # nothing written
    return result.output


def test_folder_without_a_board(tmp_path, config, empty_store) -> None:
    rs_dir, _ = write_folders(tmp_path / "none", render_pairs(config, POSES[:3], with_board=False))
    output = _fails(empty_store, "intrinsics", "--camera", "rs", "--images", rs_dir, *BOARD_ARGS)
    assert "no ChArUco board found" in output and "--dictionary" in output


def test_board_of_the_wrong_size(folders, empty_store) -> None:
    args = ["--board-squares", "9x6", "--square-mm", "60", "--marker-mm", "45"]
    output = _fails(empty_store, "intrinsics", "--camera", "rs", "--images", folders[0], *args)
    assert "ids up to 43" in output and "--board-squares" in output


def test_mismatched_file_names(tmp_path, pairs, empty_store) -> None:
    rs_dir, gs_dir = write_folders(tmp_path / "pairs", pairs[:4])
    (gs_dir / "view03.png").rename(gs_dir / "other.png")
    output = _fails(empty_store, "homography", "--rs", rs_dir, "--gs", gs_dir, *BOARD_ARGS)
    assert "view03.png" in output and "other.png" in output and "same in both folders" in output


def test_too_few_views(tmp_path, pairs, empty_store) -> None:
    rs_dir, _ = write_folders(tmp_path / "few", pairs[:3])
    output = _fails(empty_store, "intrinsics", "--camera", "rs", "--images", rs_dir, *BOARD_ARGS)
    assert "only 3 usable RS views, need at least 8" in output


def test_moving_target(tmp_path, config, empty_store) -> None:
    truth = truth_calibration(config)
    for camera in ("rs", "gs"):
        empty_store.save(
            IntrinsicsCalibration(
                f"{camera}-truth", truth.created_utc, camera, getattr(truth, camera)
            )
        )
    rs_dir, gs_dir = write_folders(tmp_path / "moving", render_pairs(config, POSES[:8], 40.0))
    output = _fails(empty_store, "homography", "--rs", rs_dir, "--gs", gs_dir, *BOARD_ARGS)
    assert "Hold the board still" in output


# -- the store -----------------------------------------------------------------------------


def test_store_versions_and_refuses_other_cameras(tmp_path, config) -> None:
    store, truth = store_with_truth(tmp_path / "store", config)
    with pytest.raises(StoreError, match="never overwritten"):
        store.save(truth)
    other = dataclasses.replace(
        truth,
        calibration_id="rig-other",
        gs=dataclasses.replace(truth.gs, serial="another-gs"),
    )
    store.save(other)
    with pytest.raises(StoreError, match="other cameras: camera 'another-gs'"):
        store.use("rig-other", expected=truth)
    output = invoke("use", "rig-other", "--store", store.root).output
    assert "another-gs" in output and store.in_force_id() == truth.calibration_id
    assert invoke("use", "rig-other", "--new-cameras", "--store", store.root).exit_code == 0
    assert store.in_force_id() == "rig-other"
    smaller = dataclasses.replace(
        truth, calibration_id="rig-small", rs=dataclasses.replace(truth.rs, width_px=320)
    )
    store.save(smaller)
    output = invoke("use", "rig-small", "--new-cameras", "--store", store.root).output
    assert "320x400 RS images" in output and store.in_force_id() == "rig-other"
    assert "no calibration 'nope'" in invoke("show", "nope", "--store", store.root).output


def test_files_without_the_new_fields_still_load(tmp_path, config) -> None:
    data = truth_calibration(config).as_dict()
    for key in ("rig_name", "board", "sources"):
        del data[key]
    path = tmp_path / "old.json"
    path.write_text(json.dumps(data))
    assert RigCalibration.load(path).board == {}


def test_real_cli_registers_the_group(tmp_path) -> None:
    result = run_rig("calibrate", "list", "--store", str(tmp_path), "--json")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout) == {
        "store": str(tmp_path),
        "in_force": None,
        "calibrations": [],
    }
