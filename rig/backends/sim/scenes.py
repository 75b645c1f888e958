"""The named scenes of ``rig sim scene``: what the simulated cameras see on a running rig.

- ``board``: a ChArUco board (:data:`BOARD`: 11x8 squares of 20 mm, 15 mm DICT_5X5_250
  markers) held still in :data:`BOARD_POSES` in turn (``hold_s`` each), reaching the
  image corners and tilted 25-35 deg, at two distances 1.56x apart (for the parallax);
- ``led``: the LED as a diffuser panel filling both views, the rig still;
- ``room``: the config's scene and trajectory (the default).

The board poses are made by moving the rig: the board stays put in the world.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from rig.backends.sim.cameras import SimWorld
from rig.backends.sim.charuco_board import CharucoConfig
from rig.backends.sim.led import LedConfig
from rig.backends.sim.scene import build_scene
from rig.backends.sim.trajectory import trajectory_from_config

SCENES = ("board", "led", "room")
BOARD = CharucoConfig(
    squares=(11, 8),
    square_m=0.020,
    marker_m=0.015,
    dictionary="DICT_5X5_250",
    centre_m=(0.0, 0.0, 2.0),
)
NEAR_M, FAR_M = 0.32, 0.50
# Board centre (RS pixel), distance (m), board rotation vector (deg) in the RS frame.
BOARD_POSES = (
    ((320, 200), NEAR_M, (0, 0, 0)),
    ((160, 100), FAR_M, (25, -20, 5)),
    ((480, 100), FAR_M, (25, 20, -5)),
    ((160, 300), FAR_M, (-25, -20, 0)),
    ((480, 300), FAR_M, (-25, 20, 10)),
    ((320, 200), NEAR_M, (0, 35, 0)),
    ((320, 200), NEAR_M, (35, 0, 0)),
    ((320, 200), NEAR_M, (0, -35, 0)),
    ((320, 200), NEAR_M, (-35, 0, 0)),
    ((100, 200), FAR_M, (0, -30, 0)),
    ((540, 200), FAR_M, (0, 30, 0)),
    ((320, 80), FAR_M, (30, 0, 0)),
    ((320, 320), FAR_M, (-30, 0, 0)),
    ((250, 220), NEAR_M, (10, 10, 30)),
    ((390, 180), FAR_M, (-15, 15, -20)),
)
HOLD_S = 0.8  # long enough for a few pairs per pose on a loaded host
LED_PANEL = {"centre_m": (0.0, 0.0, 1.0), "radius_m": 3.0}


def board_pose(pose, k_rs: np.ndarray, board_centre_m) -> tuple[list[float], list[float]]:
    """Rig rotation vector (deg) and position (m) in the world showing the board at ``pose``."""
    (u, v), distance_m, rotation_deg = pose
    board_in_rig, _ = cv2.Rodrigues(np.deg2rad(np.asarray(rotation_deg, dtype=float)))
    centre_in_rig = distance_m * np.array(
        [(u - k_rs[0, 2]) / k_rs[0, 0], (v - k_rs[1, 2]) / k_rs[1, 1], 1.0]
    )
    rig_to_world = board_in_rig.T  # the board's own rotation in the world is identity
    position = np.asarray(board_centre_m) - rig_to_world @ centre_in_rig
    rotvec, _ = cv2.Rodrigues(rig_to_world)
    return np.rad2deg(rotvec.ravel()).tolist(), position.tolist()


def board_trajectory(k_rs: np.ndarray, hold_s: float = HOLD_S) -> dict:
    """The ``poses`` trajectory config that holds each of :data:`BOARD_POSES` in turn."""
    starts = [board_pose(pose, k_rs, BOARD.centre_m) for pose in BOARD_POSES]
    return {
        "kind": "poses",
        "rotations_deg": [rotation for rotation, _ in starts],
        "positions_m": [position for _, position in starts],
        "hold_s": hold_s,
    }


def switch_scene(world: SimWorld, name: str, config) -> str:
    """Show scene ``name`` (one of :data:`SCENES`) on ``world``; a one-line description.

    ``config`` is the rig's :class:`~rig.backends.sim.rig.SimRigConfig`.
    """
    from rig.backends.sim.render import Camera
    from rig.backends.sim.render import CameraConfig as RenderConfig

    scene_config = config.scene
    if name == "board":
        k_rs = Camera(RenderConfig(config.rs.intrinsics)).K
        scene = build_scene(replace(scene_config, charuco=BOARD))
        trajectory = board_trajectory(k_rs)
        description = (
            f"ChArUco board {BOARD.squares[0]}x{BOARD.squares[1]}, {BOARD.square_m * 1e3:g} mm "
            f"squares, {BOARD.marker_m * 1e3:g} mm {BOARD.dictionary} markers, "
            f"{len(BOARD_POSES)} poses at {NEAR_M:g} and {FAR_M:g} m, {HOLD_S:g} s each"
        )
    elif name == "led":
        led = replace(scene_config.led or LedConfig(), **LED_PANEL)
        scene = build_scene(replace(scene_config, led=led))
        trajectory = {"kind": "static"}
        description = "LED diffuser panel filling both views, rig still"
    elif name == "room":
        scene = build_scene(scene_config)
        trajectory = config.trajectory
        description = f"the default scene, {config.trajectory.get('kind')} motion"
    else:
        raise ValueError(f"unknown scene {name!r} (one of {', '.join(SCENES)})")
    world.switch(scene, trajectory_from_config(trajectory))
    return description
