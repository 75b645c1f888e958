"""The simulated board's IMU: gyroscope and accelerometer from the trajectory's truth.

What it measures (``imu_truth``): the body angular velocity of the rig and the specific
force at the IMU's own position (a lever arm from the RS optical centre, so rotation adds
centripetal and tangential acceleration), both in the IMU's axes, which are rotated from
the RS camera's by ``rotation_deg`` (``v_rs = R_rs_imu @ v_imu``). The world frame is the
rig at rest (y down), so gravity is ``+9.81`` along world y and a still IMU reads ``-g``
rotated into its axes: the reaction that holds it up.

Its errors (``SimImuConfig``): white noise of the given density (sigma per sample
``density * sqrt(rate)``), a constant bias plus a random walk, scale-factor errors, axis
misalignment (non-orthogonal axes, small angles), per axis and sensor.

Its timestamps are on the board's own clock (``BoardClock``: an offset and a drift against
the host's monotonic clock, the same clock the simulated RS camera stamps its frames'
``device_time_ns`` with), plus jitter, and ``timestamp_delay_us`` after the sample was
taken (a sensor's filter and processing delay: what ``rig calibrate imu`` measures as the
IMU's time offset). Samples are taken at regular board-clock intervals and handed over in
reports (``report_period_ms``); a report may be late or lost (``late_report_rate``,
``lost_report_rate``). The truth is kept for the tests.
"""

from __future__ import annotations

import collections
import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from calibration.rotations import rotation_from_rotvec, rotvec_from_rotation
from rig.backends.imu import ImuBatch, ImuError, ImuInfo
from rig.backends.sim.mcu import SimMcu
from rig.backends.sim.trajectory import Trajectory
from strictdata import limited

Vec3 = tuple[float, float, float]
GRAVITY_M_S2 = 9.81
GRAVITY_WORLD = np.array([0.0, GRAVITY_M_S2, 0.0])  # world y points down
GYRO_STEP_US = 100.0  # central difference of the rotation for the angular velocity
ACCEL_STEP_US = 1000.0  # central second difference of the position for the acceleration
TRUTH_SAMPLES = 200_000  # newest samples' truth kept (about 8 min at 400 Hz)


@dataclass(frozen=True)
class BoardClock:
    """The camera board's clock against the host's monotonic clock (simulated truth)."""

    offset_us: float = 0.0
    drift_ppm: float = 0.0

    def board_ns(self, host_ns: np.ndarray | int) -> np.ndarray:
        """Board time (ns, int64) at host time ``host_ns``."""
        host = np.asarray(host_ns, dtype=np.float64)
        return np.rint(host * (1.0 + self.drift_ppm * 1e-6) + self.offset_us * 1e3).astype(np.int64)

    def host_ns(self, board_ns: np.ndarray | int) -> np.ndarray:
        """Host time (ns, float) at board time ``board_ns``."""
        board = np.asarray(board_ns, dtype=np.float64)
        return (board - self.offset_us * 1e3) / (1.0 + self.drift_ppm * 1e-6)


HOST_CLOCK = BoardClock()  # a board clock that reads the host's (no offset, no drift)


@dataclass(frozen=True)
class SimImuConfig:
    """``[sim.imu]``: the simulated IMU's truth (defaults near a BNO086's datasheet)."""

    present: bool = True  # False: a board without an IMU
    name: str = "sim-imu"
    gyro_rate_hz: float = limited(400.0, low=1.0, high=2000.0, unit="Hz")
    accel_rate_hz: float = limited(250.0, low=1.0, high=2000.0, unit="Hz")
    gyro_noise_density: float = limited(2.4e-4, low=0.0, high=1.0)  # rad/s/sqrt(Hz)
    accel_noise_density: float = limited(1.2e-3, low=0.0, high=10.0)  # m/s^2/sqrt(Hz)
    gyro_random_walk: float = limited(2.0e-5, low=0.0, high=1.0)  # rad/s^2/sqrt(Hz)
    accel_random_walk: float = limited(3.0e-4, low=0.0, high=10.0)  # m/s^3/sqrt(Hz)
    gyro_bias_rad_s: Vec3 = limited((0.002, -0.001, 0.0015), low=-1.0, high=1.0)
    accel_bias_m_s2: Vec3 = limited((0.05, -0.03, 0.02), low=-10.0, high=10.0)
    gyro_scale_error: Vec3 = limited((0.002, -0.001, 0.003), low=-0.5, high=0.5)
    accel_scale_error: Vec3 = limited((0.001, 0.002, -0.0015), low=-0.5, high=0.5)
    misalignment_mrad: Vec3 = limited((1.0, -0.5, 0.8), low=-100.0, high=100.0)  # yx, zx, zy
    # rotation vector, IMU axes to RS camera axes
    rotation_deg: Vec3 = limited((0.8, -0.6, 90.0), low=-180.0, high=180.0, unit="deg")
    position_m: Vec3 = limited((0.02, 0.01, -0.015), low=-1.0, high=1.0, unit="m")  # RS frame
    board_offset_us: float = limited(1_234_567.0, low=-1e12, high=1e12, unit="us")
    board_drift_ppm: float = limited(15.0, low=-1000.0, high=1000.0, unit="ppm")
    timestamp_jitter_us: float = limited(5.0, low=0.0, high=10_000.0, unit="us")
    # how long after it is taken the IMU stamps a sample (its filter and processing delay):
    # the time offset rig calibrate imu measures
    timestamp_delay_us: float = limited(0.0, low=-100_000.0, high=100_000.0, unit="us")
    report_period_ms: float = limited(20.0, low=1.0, high=1000.0, unit="ms")
    late_report_rate: float = limited(0.0, low=0.0, high=1.0)
    late_report_ms: float = 80.0
    lost_report_rate: float = limited(0.0, low=0.0, high=1.0)
    seed: int = 3

    @property
    def board_clock(self) -> BoardClock:
        """The board clock this IMU (and the RS camera) stamp with."""
        return BoardClock(self.board_offset_us, self.board_drift_ppm)

    @property
    def rs_from_imu(self) -> np.ndarray:
        """``R_rs_imu`` (3, 3): a vector in IMU axes, in RS camera axes."""
        return rotation_from_rotvec(np.deg2rad(np.asarray(self.rotation_deg)))[0]


def imu_truth(
    trajectory: Trajectory, mcu_us: np.ndarray, config: SimImuConfig
) -> tuple[np.ndarray, np.ndarray]:
    """True angular velocity (N, 3) rad/s and specific force (N, 3) m/s^2 in IMU axes at
    MCU times ``mcu_us`` (N,)."""
    t = np.asarray(mcu_us, dtype=np.float64)
    h = GYRO_STEP_US
    before, _ = trajectory.pose_at(t - h)
    after, _ = trajectory.pose_at(t + h)
    omega_rs = rotvec_from_rotation(np.transpose(before, (0, 2, 1)) @ after) / (2.0 * h * 1e-6)
    rotation, _ = trajectory.pose_at(t)
    lever = np.asarray(config.position_m)

    def imu_position(times_us: np.ndarray) -> np.ndarray:
        r_wc, c_w = trajectory.pose_at(times_us)
        return c_w + r_wc @ lever

    step = ACCEL_STEP_US
    accel_w = (imu_position(t + step) - 2.0 * imu_position(t) + imu_position(t - step)) / (
        step * 1e-6
    ) ** 2
    force_rs = np.einsum("nji,nj->ni", rotation, accel_w - GRAVITY_WORLD)
    imu_from_rs = config.rs_from_imu.T
    return omega_rs @ imu_from_rs.T, force_rs @ imu_from_rs.T


class _SensorErrors:
    """One sensor's (gyroscope's or accelerometer's) error model, with its random state."""

    def __init__(self, config: SimImuConfig, gyro: bool, rng: np.random.Generator) -> None:
        rate = config.gyro_rate_hz if gyro else config.accel_rate_hz
        density = config.gyro_noise_density if gyro else config.accel_noise_density
        walk = config.gyro_random_walk if gyro else config.accel_random_walk
        self.sigma = density * math.sqrt(rate)
        self.walk_step = walk / math.sqrt(rate)
        self.bias = np.asarray(config.gyro_bias_rad_s if gyro else config.accel_bias_m_s2, float)
        scale = np.asarray(config.gyro_scale_error if gyro else config.accel_scale_error)
        yx, zx, zy = np.asarray(config.misalignment_mrad) * 1e-3
        coupling = np.array([[1.0, 0.0, 0.0], [yx, 1.0, 0.0], [zx, zy, 1.0]])
        self.matrix = coupling @ np.diag(1.0 + scale)
        self.rng = rng

    def measure(self, truth: np.ndarray) -> np.ndarray:
        """Measured samples (N, 3) of ``truth`` (N, 3); the bias walks on."""
        n = len(truth)
        walk = np.cumsum(self.rng.standard_normal((n, 3)) * self.walk_step, axis=0)
        biases = self.bias + walk
        if n:
            self.bias = biases[-1]
        return truth @ self.matrix.T + biases + self.rng.standard_normal((n, 3)) * self.sigma


@dataclass(frozen=True)
class ImuSampleTruth:
    """The truth of one gyroscope sample: when it was taken on the MCU clock, what it saw."""

    board_time_ns: int  # as stamped, before jitter
    mcu_us: float
    omega_rad_s: tuple[float, float, float]  # IMU axes, no errors


class World(Protocol):
    """What the IMU needs of the simulated world (``SimWorld``): the trajectory in force."""

    trajectory: Trajectory


class SimImu:
    """The simulated board's IMU (an ``ImuBackend``): samples from the truth of the world's
    trajectory (the one in force: ``rig sim scene`` may switch it)."""

    def __init__(self, mcu: SimMcu, world: World, config: SimImuConfig) -> None:
        self.mcu = mcu
        self.world = world
        self.config = config
        self.clock = config.board_clock
        rng = np.random.default_rng(config.seed)
        self._gyro, self._accel = (
            _SensorErrors(config, True, rng),
            _SensorErrors(config, False, rng),
        )
        self._rng = rng
        self.truth: collections.deque[ImuSampleTruth] = collections.deque(maxlen=TRUTH_SAMPLES)
        self.reports_lost = 0
        self._reports: queue.Queue[ImuBatch] = queue.Queue()
        self._running = threading.Event()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._sequence = 0
        self._next_gyro_ns = self._next_accel_ns = 0

    def open(self) -> ImuInfo:
        """The IMU's info; ImuError on a board without one (``present = false``)."""
        c = self.config
        if not c.present:
            raise ImuError("the simulated board has no IMU (sim.imu.present = false)")
        return ImuInfo(
            c.name, c.gyro_rate_hz, c.accel_rate_hz, c.gyro_noise_density,
            c.accel_noise_density, c.gyro_random_walk, c.accel_random_walk,
        )  # fmt: skip

    def start(self) -> None:
        """Start sampling from now (board clock)."""
        now_board_ns = int(self.clock.board_ns(time.monotonic_ns()))
        self._next_gyro_ns = self._next_accel_ns = now_board_ns
        self._running.set()
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="sim-imu", daemon=True)
            self._thread.start()

    def get_batch(self, timeout_s: float) -> ImuBatch | None:
        """The next report, or None after ``timeout_s``."""
        try:
            return self._reports.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def stop(self) -> None:
        """Stop sampling."""
        self._running.clear()

    def close(self) -> None:
        """Stop the sampling thread. Safe to call twice."""
        self._running.clear()
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _run(self) -> None:
        period_s = self.config.report_period_ms / 1000
        late: list[tuple[float, ImuBatch]] = []
        while not self._closing.wait(period_s):
            if not self._running.is_set():
                continue
            batch = self._sample_until(int(self.clock.board_ns(time.monotonic_ns())))
            now_s = time.monotonic()
            if self._rng.random() < self.config.lost_report_rate:
                self.reports_lost += 1
            elif self._rng.random() < self.config.late_report_rate:
                late.append((now_s + self.config.late_report_ms / 1000, batch))
            else:
                self._reports.put(batch)
            for due in [item for item in late if item[0] <= now_s]:
                late.remove(due)
                self._reports.put(due[1])

    def _sample_until(self, board_ns: int) -> ImuBatch:
        """The samples taken since the last report, up to board time ``board_ns``."""
        c = self.config
        gyro_ns = self._due(self._next_gyro_ns, board_ns, c.gyro_rate_hz)
        accel_ns = self._due(self._next_accel_ns, board_ns, c.accel_rate_hz)
        if gyro_ns.size:
            self._next_gyro_ns = int(gyro_ns[-1] + 1e9 / c.gyro_rate_hz)
        if accel_ns.size:
            self._next_accel_ns = int(accel_ns[-1] + 1e9 / c.accel_rate_hz)
        delay_ns = round(c.timestamp_delay_us * 1e3)
        gyro_mcu_us = self._mcu_us(gyro_ns - delay_ns)
        trajectory = self.world.trajectory
        omega, _ = imu_truth(trajectory, gyro_mcu_us, c)
        _, force = imu_truth(trajectory, self._mcu_us(accel_ns - delay_ns), c)
        for stamp, mcu_us, w in zip(gyro_ns, gyro_mcu_us, omega, strict=True):
            self.truth.append(ImuSampleTruth(int(stamp), float(mcu_us), tuple(map(float, w))))
        self._sequence += 1
        return ImuBatch(
            self._sequence,
            self._stamped(gyro_ns),
            self._gyro.measure(omega),
            self._stamped(accel_ns),
            self._accel.measure(force),
        )

    @staticmethod
    def _due(next_ns: int, until_ns: int, rate_hz: float) -> np.ndarray:
        """Board times (ns) of the samples from ``next_ns`` up to ``until_ns``."""
        step_ns = 1e9 / rate_hz
        count = max(0, int((until_ns - next_ns) // step_ns) + 1) if until_ns >= next_ns else 0
        return np.rint(next_ns + step_ns * np.arange(count)).astype(np.int64)

    def _mcu_us(self, board_ns: np.ndarray) -> np.ndarray:
        """True MCU times of board times (the simulator's own clocks)."""
        return np.asarray(self.mcu.device_us_at(self.clock.host_ns(board_ns)), dtype=np.float64)

    def _stamped(self, board_ns: np.ndarray) -> np.ndarray:
        """The timestamps the IMU reports: its board times with jitter."""
        jitter_ns = (
            self._rng.uniform(-1.0, 1.0, board_ns.shape) * self.config.timestamp_jitter_us * 1e3
        )
        return board_ns + np.rint(jitter_ns).astype(np.int64)
