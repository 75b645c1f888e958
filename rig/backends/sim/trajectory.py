"""Rig pose as an analytic function of physical time (simulator ground truth).

Conventions (shared by every ``rig.backends.sim`` module):

- Frames are OpenCV-style: x right, y down, z forward (optical axis).
- The rig frame is the RS camera frame. The world frame is the rig frame at the start pose
  of the default trajectory (identity rotation, origin), so the scene is laid out as the
  rig sees it at rest.
- ``pose_at(t_us)`` returns ``R_wc`` (rig-to-world rotation: a rig-frame vector ``v`` is
  ``R_wc @ v`` in the world) and ``c_w`` (rig optical centre in world, metres), so a
  rig-frame point ``X`` is at ``R_wc @ X + c_w`` in the world.
- Time is ``t_us``: float microseconds on the sync MCU clock (docs/timing-model.md, Anchor formula).
  ``t0_us`` is the instant at which the rig is at its start pose.
- Motion is expressed in the start frame: the pose at time t is ``R0 @ exp([theta(t)]x)``
  and ``c0 + R0 @ offset(t)``, with ``theta`` a rotation vector (radians) about the start
  rig axes and ``offset`` in metres along them. Every kind is analytic in t, so evaluating
  one pose per RS row is exact.

Kinds: ``static``, ``constant`` (constant body angular velocity, constant linear velocity),
``handheld`` (sums of sinusoids with seeded incommensurate frequencies on all six axes) and
``legged`` (a gait: bounce, pitch, roll and yaw at the step or stride frequency plus a walk
forward) and ``poses`` (still poses held in turn, for calibration).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any, TypeVar

import numpy as np

from calibration.rotations import rotation_from_rotvec
from strictdata import from_dict as config_from_dict
from strictdata import show

T = TypeVar("T")
Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class StaticConfig:
    """The rig stays at its start pose."""

    t0_us: float = 0.0
    start_position_m: Vec3 = (0.0, 0.0, 0.0)
    start_rotation_deg: Vec3 = (0.0, 0.0, 0.0)  # rotation vector, rig-to-world

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StaticConfig:
        """Parse a plain dict; unknown keys are an error."""
        return config_from_dict(cls, d, cls.__name__)

    def motion(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotation vector (N, 3) rad and offset (N, 3) m in the start frame at ``t_s``."""
        zero = np.zeros((t_s.size, 3))
        return zero, zero


@dataclass(frozen=True)
class ConstantConfig:
    """Constant angular velocity (start-rig axes) and constant linear velocity."""

    t0_us: float = 0.0
    start_position_m: Vec3 = (0.0, 0.0, 0.0)
    start_rotation_deg: Vec3 = (0.0, 0.0, 0.0)
    angular_velocity_deg_s: Vec3 = (0.0, 60.0, 0.0)  # yaw about +y (down): pans right
    linear_velocity_m_s: Vec3 = (0.0, 0.0, 0.0)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ConstantConfig:
        """Parse a plain dict; unknown keys are an error."""
        return config_from_dict(cls, d, cls.__name__)

    def motion(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotation vector (N, 3) rad and offset (N, 3) m in the start frame at ``t_s``."""
        omega_rad_s = np.deg2rad(np.asarray(self.angular_velocity_deg_s))
        return t_s[:, None] * omega_rad_s, t_s[:, None] * np.asarray(self.linear_velocity_m_s)


@dataclass(frozen=True)
class HandheldConfig:
    """Hand-held shake: per axis, ``components`` sinusoids at seeded log-uniform frequencies.

    Each component's amplitude is ``peak / (components * 2 pi f)``, so the axis' rate never
    exceeds its peak and reaches it when the phases line up.
    """

    t0_us: float = 0.0
    start_position_m: Vec3 = (0.0, 0.0, 0.0)
    start_rotation_deg: Vec3 = (0.0, 0.0, 0.0)
    seed: int = 0
    rate_peak_deg_s: Vec3 = (120.0, 200.0, 60.0)  # about x (pitch), y (yaw), z (roll)
    speed_peak_m_s: Vec3 = (0.3, 0.3, 0.2)
    band_hz: tuple[float, float] = (0.7, 7.0)
    components: int = 3

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> HandheldConfig:
        """Parse a plain dict; unknown keys are an error."""
        return config_from_dict(cls, d, cls.__name__)

    @cached_property
    def _sinusoids(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frequency (Hz), phase (rad) and amplitude (6, components) of every sinusoid."""
        rng = np.random.default_rng(self.seed)
        lo, hi = np.log(self.band_hz[0]), np.log(self.band_hz[1])
        freq_hz = np.exp(rng.uniform(lo, hi, size=(6, self.components)))
        phase_rad = rng.uniform(0.0, 2.0 * np.pi, size=(6, self.components))
        peak = np.concatenate([np.deg2rad(self.rate_peak_deg_s), self.speed_peak_m_s])
        amplitude = peak[:, None] / (self.components * 2.0 * np.pi * freq_hz)
        return freq_hz, phase_rad, amplitude

    def motion(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotation vector (N, 3) rad and offset (N, 3) m in the start frame at ``t_s``."""
        freq_hz, phase_rad, amplitude = self._sinusoids
        # Shift each sinusoid so that the start pose is exact at t = 0.
        arg = 2.0 * np.pi * freq_hz[None] * t_s[:, None, None] + phase_rad[None]
        signal = (amplitude[None] * (np.sin(arg) - np.sin(phase_rad)[None])).sum(axis=2)
        return signal[:, :3], signal[:, 3:]


@dataclass(frozen=True)
class LeggedConfig:
    """Legged gait: bounce and pitch per step, roll, yaw and sway per stride (two steps).

    Pitch carries a second harmonic (``harmonic_ratio``) for the foot-strike jolt.
    """

    t0_us: float = 0.0
    start_position_m: Vec3 = (0.0, 0.0, 0.0)
    start_rotation_deg: Vec3 = (0.0, 0.0, 0.0)
    step_hz: float = 2.0
    walk_speed_m_s: float = 0.8
    bounce_m: float = 0.02
    sway_m: float = 0.015
    pitch_deg: float = 6.0
    roll_deg: float = 4.0
    yaw_deg: float = 3.0
    harmonic_ratio: float = 0.5

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LeggedConfig:
        """Parse a plain dict; unknown keys are an error."""
        return config_from_dict(cls, d, cls.__name__)

    def motion(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotation vector (N, 3) rad and offset (N, 3) m in the start frame at ``t_s``."""
        step = 2.0 * np.pi * self.step_hz * t_s
        stride = 0.5 * step
        pitch = np.sin(step) + self.harmonic_ratio * np.sin(2.0 * step)
        rotvec = np.stack(
            [
                np.deg2rad(self.pitch_deg) * pitch,
                np.deg2rad(self.yaw_deg) * np.sin(stride),
                np.deg2rad(self.roll_deg) * np.sin(stride),
            ],
            axis=1,
        )
        offset = np.stack(
            [
                self.sway_m * np.sin(stride),
                self.bounce_m * (np.cos(step) - 1.0),  # y is down: rises then returns
                self.walk_speed_m_s * t_s,
            ],
            axis=1,
        )
        return rotvec, offset


@dataclass(frozen=True)
class PosesConfig:
    """Still poses held in turn (a board shown to the cameras for calibration).

    Pose ``i`` (rotation vector deg, position m, both in the start frame) is held for
    ``hold_s`` from ``t0_us + i * hold_s``; the list repeats. The jumps between poses are
    instantaneous, so a frame exposed across one is a "moving" view to reject.
    """

    t0_us: float = 0.0
    start_position_m: Vec3 = (0.0, 0.0, 0.0)
    start_rotation_deg: Vec3 = (0.0, 0.0, 0.0)
    rotations_deg: tuple[Vec3, ...] = ((0.0, 0.0, 0.0),)
    positions_m: tuple[Vec3, ...] = ((0.0, 0.0, 0.0),)
    hold_s: float = 0.5

    def __post_init__(self) -> None:
        if len(self.rotations_deg) != len(self.positions_m) or not self.rotations_deg:
            raise ValueError(
                f"poses: {len(self.rotations_deg)} rotations_deg but {len(self.positions_m)} "
                "positions_m; give one of each per pose"
            )
        if self.hold_s <= 0:
            raise ValueError(f"poses: hold_s must be positive, got {self.hold_s}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PosesConfig:
        """Parse a plain dict; unknown keys are an error."""
        return config_from_dict(cls, d, cls.__name__)

    def motion(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotation vector (N, 3) rad and offset (N, 3) m of the pose held at ``t_s``."""
        index = np.floor(np.asarray(t_s) / self.hold_s).astype(np.int64) % len(self.positions_m)
        rotations = np.deg2rad(np.asarray(self.rotations_deg, dtype=np.float64))
        return rotations[index], np.asarray(self.positions_m, dtype=np.float64)[index]


TrajectoryConfig = StaticConfig | ConstantConfig | HandheldConfig | LeggedConfig | PosesConfig


TRAJECTORY_KINDS: dict[str, type] = {
    "static": StaticConfig,
    "constant": ConstantConfig,
    "handheld": HandheldConfig,
    "legged": LeggedConfig,
    "poses": PosesConfig,
}


@dataclass(frozen=True)
class Trajectory:
    """Rig pose over time for one trajectory config (see the module docstring)."""

    config: TrajectoryConfig

    @property
    def kind(self) -> str:
        """The kind name (``static``, ``constant``, ``handheld``, ``legged``)."""
        return next(k for k, cls in TRAJECTORY_KINDS.items() if isinstance(self.config, cls))

    def pose_at(self, t_us: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Rig-to-world rotations (N, 3, 3) and rig centres in world (N, 3) m at ``t_us``."""
        t_s = (np.atleast_1d(np.asarray(t_us, dtype=np.float64)) - self.config.t0_us) * 1e-6
        rotvec, offset_m = self.config.motion(t_s.ravel())
        r0, c0 = self._start_pose
        return r0 @ rotation_from_rotvec(rotvec), c0 + offset_m @ r0.T

    @cached_property
    def _start_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Rig-to-world rotation (3, 3) and centre (3,) m at the start."""
        r0 = rotation_from_rotvec(np.deg2rad(self.config.start_rotation_deg))[0]
        return r0, np.asarray(self.config.start_position_m, dtype=np.float64)


def trajectory_from_config(cfg: Mapping[str, Any]) -> Trajectory:
    """Build a trajectory from a plain dict with a ``kind`` key and that kind's fields."""
    if "kind" not in cfg:
        raise ValueError(f"trajectory: missing key 'kind' (one of {', '.join(TRAJECTORY_KINDS)})")
    kind = cfg["kind"]
    if not isinstance(kind, str) or kind not in TRAJECTORY_KINDS:
        raise ValueError(
            f"trajectory: unknown kind {show(kind)} (one of {', '.join(TRAJECTORY_KINDS)})"
        )
    rest = {k: v for k, v in cfg.items() if k != "kind"}
    return Trajectory(TRAJECTORY_KINDS[kind].from_dict(rest))
