"""The simulated IMU against the trajectory's truth, and the board clock fitted onto the MCU's."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rig.backends.imu import ImuBackend, ImuError
from rig.backends.sim.imu import GRAVITY_M_S2, BoardClock, SimImu, SimImuConfig, imu_truth
from rig.backends.sim.trajectory import trajectory_from_config
from rig.engine.board_clock import BoardClockFit

EXACT = SimImuConfig(  # no errors: what the IMU measures is the truth
    gyro_noise_density=0.0, accel_noise_density=0.0, gyro_random_walk=0.0,
    accel_random_walk=0.0, gyro_bias_rad_s=(0.0, 0.0, 0.0), accel_bias_m_s2=(0.0, 0.0, 0.0),
    gyro_scale_error=(0.0, 0.0, 0.0), accel_scale_error=(0.0, 0.0, 0.0),
    misalignment_mrad=(0.0, 0.0, 0.0), timestamp_jitter_us=0.0,
)  # fmt: skip


def test_a_constant_rotation_is_measured_in_the_imus_axes() -> None:
    trajectory = trajectory_from_config(
        {"kind": "constant", "angular_velocity_deg_s": [10.0, 60.0, -20.0]}
    )
    times_us = np.linspace(0.0, 2e6, 50)
    omega, force = imu_truth(trajectory, times_us, EXACT)
    expected_rs = np.deg2rad([10.0, 60.0, -20.0])
    np.testing.assert_allclose(
        omega @ EXACT.rs_from_imu.T, np.tile(expected_rs, (50, 1)), atol=1e-6
    )
    # the lever arm turns with the rig: centripetal |w|^2 r_perp on top of gravity
    lever = np.asarray(EXACT.position_m)
    w = expected_rs
    centripetal = np.cross(w, np.cross(w, lever))
    at_rest_rs = imu_truth(trajectory_from_config({"kind": "static"}), times_us[:1], EXACT)[1]
    assert np.linalg.norm(at_rest_rs) == pytest.approx(GRAVITY_M_S2, rel=1e-6)
    force_rs = force @ EXACT.rs_from_imu.T
    rotations, _ = trajectory.pose_at(times_us)
    gravity_rs = -np.einsum("nji,j->ni", rotations, [0.0, GRAVITY_M_S2, 0.0])
    np.testing.assert_allclose(force_rs - gravity_rs, np.tile(centripetal, (50, 1)), atol=1e-4)


def test_a_still_imu_reads_the_reaction_to_gravity_along_its_down_axis() -> None:
    config = SimImuConfig(rotation_deg=(0.0, 0.0, 0.0), position_m=(0.0, 0.0, 0.0))
    _, force = imu_truth(trajectory_from_config({"kind": "static"}), np.array([0.0]), config)
    np.testing.assert_allclose(force[0], [0.0, -GRAVITY_M_S2, 0.0], atol=1e-6)  # y is down


class _Mcu:
    """The sync MCU's clock: host time plus an offset (what SimImu asks of SimMcu)."""

    offset_us = 5_000_000.0

    def device_us_at(self, host_ns):
        return np.asarray(host_ns, dtype=np.float64) / 1e3 + self.offset_us


def _run(config: SimImuConfig, seconds: float) -> tuple[SimImu, list]:
    imu = SimImu(_Mcu(), trajectory_from_config({"kind": "static"}), config)  # type: ignore[arg-type]
    assert isinstance(imu, ImuBackend)
    imu.open()
    imu.start()
    time.sleep(seconds)
    imu.stop()
    batches = []
    while (batch := imu.get_batch(0.2)) is not None:
        batches.append(batch)
    imu.close()
    return imu, batches


def test_samples_come_at_the_rate_on_the_board_clock_with_the_configured_errors() -> None:
    config = SimImuConfig(timestamp_jitter_us=0.0)
    imu, batches = _run(config, 1.0)
    assert [b.sequence for b in batches] == list(range(1, len(batches) + 1))  # none lost
    gyro_ns = np.concatenate([b.gyro_time_ns for b in batches])
    gyro = np.concatenate([b.gyro_rad_s for b in batches])
    assert np.allclose(np.diff(gyro_ns), 1e9 / config.gyro_rate_hz, atol=1)  # regular
    assert len(gyro) == pytest.approx(config.gyro_rate_hz * 1.0, rel=0.15)
    # the truth's MCU times are the board times through the simulator's clocks
    truth = list(imu.truth)
    clock = config.board_clock
    expected_mcu = clock.host_ns(np.array([t.board_time_ns for t in truth])) / 1e3 + _Mcu.offset_us
    assert np.allclose([t.mcu_us for t in truth], expected_mcu, atol=1e-3)
    # still: the gyro reads its bias (walking slowly) and white noise of the set density
    sigma = config.gyro_noise_density * np.sqrt(config.gyro_rate_hz)
    walked = 5 * config.gyro_random_walk * np.sqrt(2.0)  # over the run, generously
    bound = 5 * sigma / np.sqrt(len(gyro)) + walked
    assert np.allclose(gyro.mean(axis=0), config.gyro_bias_rad_s, atol=bound)
    assert np.std(np.diff(gyro, axis=0), axis=0) / np.sqrt(2) == pytest.approx([sigma] * 3, rel=0.2)


def test_lost_reports_leave_a_sequence_gap_and_a_board_without_an_imu_says_so() -> None:
    imu, batches = _run(SimImuConfig(lost_report_rate=0.5, seed=5), 0.6)
    sequences = [b.sequence for b in batches]
    gaps = set(range(1, max(sequences) + 1)) - set(sequences)
    assert gaps and len(gaps) <= imu.reports_lost  # every missing report was a lost one
    with pytest.raises(ImuError, match="no IMU"):
        SimImu(
            _Mcu(), trajectory_from_config({"kind": "static"}), SimImuConfig(present=False)
        ).open()  # type: ignore[arg-type]


def test_the_board_clock_fit_recovers_offset_and_drift_and_its_uncertainty_holds() -> None:
    rng = np.random.default_rng(11)
    truth = BoardClock(offset_us=2_500_000.0, drift_ppm=-40.0)
    inside = []
    for _ in range(20):
        fit = BoardClockFit(latency_uncertainty_us=0.0)
        host_ns = 1e12 + np.arange(600) * 33_333_333.0  # 20 s of RS frames
        board_ns = truth.board_ns(host_ns)
        mcu_us = host_ns / 1e3 + 777.0  # the MCU clock: host plus an offset
        jitter = rng.uniform(-20.0, 20.0, host_ns.size)  # frame timestamp jitter (us)
        for b, m, j in zip(board_ns, mcu_us, jitter, strict=True):
            fit.add(int(b + j * 1e3), float(m))
        fit.add(int(board_ns[300]), float(mcu_us[300] + 33_333.0))  # a mispaired frame
        estimate = fit.estimate()
        assert estimate is not None and estimate.points == 600  # the outlier is left out
        later = board_ns[-1] + 1_000_000_000  # a second past the newest frame
        error = float(estimate.mcu_us(later)) - (truth.host_ns(later) / 1e3 + 777.0)
        inside.append(abs(error) <= float(estimate.uncertainty_us(later)))
        assert abs(error) < 10.0  # far inside the 50 us the IMU samples need
        assert estimate.drift_ppm == pytest.approx(40.0, abs=1.0)  # MCU minus board
    assert sum(inside) >= 19  # three standard errors: honest
