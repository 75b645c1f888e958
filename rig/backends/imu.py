"""The IMU-backend protocol: gyroscope and accelerometer batches on the camera board's clock.

The OAK-FFC-4P carries an IMU (BNO086) that depthai reads in batched reports; the
simulated board has one modelled on it (``rig.backends.sim.imu``). Samples are in the
IMU's own axes, gyroscope in rad/s and accelerometer in m/s^2 (specific force: at rest it
reads +9.81 against gravity), each stamped on the board's clock, the clock the RS frames'
``device_time_ns`` are on. The daemon places them on the MCU clock through the board-clock
fit of the paired RS frames (``rig.engine.board_clock``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class ImuInfo:
    """Static facts about the IMU and its configured rates."""

    name: str  # e.g. "BNO086", "sim-imu"
    gyro_rate_hz: float
    accel_rate_hz: float
    gyro_noise_density: float  # rad/s/sqrt(Hz), as specified (what a calibration tool wants)
    accel_noise_density: float  # m/s^2/sqrt(Hz)
    gyro_random_walk: float  # rad/s^2/sqrt(Hz)
    accel_random_walk: float  # m/s^3/sqrt(Hz)


@dataclass(frozen=True)
class ImuBatch:
    """One report's samples in time order; times on the board's clock (ns)."""

    sequence: int  # counts reports: a gap means reports were lost
    gyro_time_ns: np.ndarray  # (N,) int64
    gyro_rad_s: np.ndarray  # (N, 3) float64, IMU axes
    accel_time_ns: np.ndarray  # (M,) int64
    accel_m_s2: np.ndarray  # (M, 3) float64, IMU axes


class ImuError(Exception):
    """The IMU failed (disconnected, or it stopped reporting)."""


@runtime_checkable
class ImuBackend(Protocol):
    """Protocol every IMU backend implements."""

    def open(self) -> ImuInfo:
        """Connect and return the IMU's info; ImuError if there is none."""
        ...

    def start(self) -> None:
        """Start reporting."""
        ...

    def get_batch(self, timeout_s: float) -> ImuBatch | None:
        """The next report, or None after ``timeout_s``; ImuError when the IMU went away."""
        ...

    def stop(self) -> None:
        """Stop reporting; reports already delivered stay valid."""
        ...

    def close(self) -> None:
        """Release the IMU. Safe to call twice."""
        ...
