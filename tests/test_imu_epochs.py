"""A session's IMU across an MCU reset: the export gives each pair the samples of its own
clock epoch, and rig calibrate imu refuses such a session.

After a reset the MCU clock starts again near zero, so the samples of two epochs share MCU
times. Here the two epochs turn the rig in opposite directions: a pair given the other
epoch's samples reads the wrong sign. (In the simulator the scene's motion is a function of
the MCU clock, so a recorded reset cannot tell the epochs apart by their rates.)
"""

from __future__ import annotations

import numpy as np
import pytest

from capture_sessions.export.imu import SessionImu
from capture_sessions.imu_calibration import ImuCalibrationError, session_gyro
from capture_sessions.store import ImuStream

RATE_HZ = 400.0
GRAVITY = (0.0, 0.0, 9.81)
TIMING = {"rs_latency_us": 80.0, "gs_latency_us": 40.0, "rows_read_out": 400}


class TwoEpochSession:
    """The parts of a ``SessionReader`` the export's IMU reads, for a session whose MCU
    reset once: epoch 0 turns at +0.5 rad/s about x for 5 s, epoch 1 at -0.5 for 3 s."""

    def __init__(self, epochs: int = 2) -> None:
        spans_s = [(0.0, 5.0, 0.5), (0.0, 3.0, -0.5)][:epochs]
        times = [np.arange(a * 1e6, b * 1e6, 1e6 / RATE_HZ) for a, b, _ in spans_s]
        self._mcu_us = np.concatenate(times)  # recording order: epoch 0, then epoch 1
        self._rate = np.concatenate(
            [np.full(len(t), w) for t, (_, _, w) in zip(times, spans_s, strict=True)]
        )
        self.record = {"calibration": {"timing": TIMING}}
        self.session_id = "reset-once"
        starts_s = [1.0, 1.5, 2.0, 2.5, 3.0, 0.5, 1.0, 1.5, 2.0]  # the reset after 3.0 s
        self._pairs = [_pair(i, t * 1e6) for i, t in enumerate(starts_s)]

    def imu(self, sensor: str) -> ImuStream:
        n = len(self._mcu_us)
        values = np.column_stack([self._rate, np.zeros(n), np.zeros(n)])
        if sensor == "accel":
            values = np.tile(GRAVITY, (n, 1))
        board_ns = (np.arange(n) * 1e9 / RATE_HZ).astype(np.int64)  # the board's clock runs on
        return ImuStream(np.arange(n), board_ns, self._mcu_us.copy(), np.full(n, 5.0), values)

    def events(self) -> list[dict]:
        return [{"kind": "imu", "detail": {"state": "recording", "gyro_rate_hz": RATE_HZ}}]

    def pairs(self) -> list[dict]:
        return self._pairs


def _pair(index: int, rs_trigger_us: float) -> dict:
    return {
        "pair_index": index, "rs_trigger_time_us": rs_trigger_us,
        "gs_trigger_time_us": rs_trigger_us + 5_000.0, "line_time_us": 20.0,
        "rs_exposure_us": 2_000.0, "gs_exposure_us": 2_000.0,
    }  # fmt: skip


def test_each_pair_reads_the_samples_of_its_own_clock_epoch() -> None:
    session = TwoEpochSession()
    imu = SessionImu.of(session)
    assert imu is not None and len(imu.epochs) == 2
    rates = [imu.pair_fields(p)["imu_gyro_anchor_rad_s"][0] for p in session.pairs()]
    assert rates == pytest.approx([0.5] * 5 + [-0.5] * 4)
    readout = [imu.pair_fields(p)["imu_gyro_readout_rad_s"][0] for p in session.pairs()]
    assert readout == pytest.approx([0.5] * 5 + [-0.5] * 4)


def test_a_sequence_after_the_reset_gets_its_epochs_samples_in_time_order() -> None:
    session = TwoEpochSession()
    imu = SessionImu.of(session)
    files = imu.euroc_files(session.pairs()[5:])
    table = np.loadtxt(files["imu0/data.csv"].decode().splitlines()[1:], delimiter=",")
    assert np.all(np.diff(table[:, 0]) > 0)
    assert np.all(table[:, 1] == -0.5)  # epoch 1's samples only
    assert table[0, 0] == pytest.approx(0.4e9, abs=1e6)  # the margin before the first pair
    assert table[-1, 0] == pytest.approx(2.1e9, abs=1e6)
    assert np.allclose(table[:, 4:], GRAVITY)


def test_pairs_of_an_epoch_without_placed_samples_get_no_imu() -> None:
    """The session ended before the new clock's fit placed a sample: those pairs get no
    angular velocity, not the old epoch's readings at the same MCU times."""
    session = TwoEpochSession(epochs=1)
    imu = SessionImu.of(session)
    fields = [imu.pair_fields(p) for p in session.pairs()]
    assert all(f["imu_gyro_anchor_rad_s"][0] == pytest.approx(0.5) for f in fields[:5])
    assert fields[5:] == [{}] * 4
    assert imu.euroc_files(session.pairs()[5:]) == {}


def test_rig_calibrate_imu_refuses_a_session_the_mcu_reset_in() -> None:
    with pytest.raises(ImuCalibrationError, match="the MCU reset during it .1 times"):
        session_gyro(TwoEpochSession())
    gyro, _ = session_gyro(TwoEpochSession(epochs=1))
    assert len(gyro.time_us) == 2000 and np.all(gyro.rate_rad_s[:, 0] == 0.5)


class CalibratedSession(TwoEpochSession):
    """One epoch turning at a rate that grows 1 rad/s per second, calibrated: the IMU's
    times 1 ms late, its axes a quarter turn about z from the RS camera's."""

    ROTATION = ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))

    def __init__(self) -> None:
        super().__init__(epochs=1)
        self._rate = self._mcu_us / 1e6
        imu = {"rs_from_imu": self.ROTATION, "time_offset_us": 1000.0}
        self.record = {"calibration": {"timing": TIMING, "imu": imu}}


def test_the_calibrated_time_offset_and_rotation_reach_the_export() -> None:
    session = CalibratedSession()
    pair = session.pairs()[2]
    anchor_s = (pair["gs_trigger_time_us"] + TIMING["gs_latency_us"] + 1000.0) / 1e6
    calibrated = SessionImu.of(session).pair_fields(pair)["imu_gyro_anchor_rad_s"][0]
    assert calibrated == pytest.approx(anchor_s + 1e-3, abs=1e-6)  # sampled 1 ms earlier
    as_recorded = SessionImu.of(session, calibrated=False).pair_fields(pair)
    assert as_recorded["imu_gyro_anchor_rad_s"][0] == pytest.approx(anchor_s, abs=1e-6)
    yaml = SessionImu.of(session).euroc_files(session.pairs())["imu0/sensor.yaml"].decode()
    assert "rig calibrate imu, no lever arm" in yaml and "less the calibrated IMU time" in yaml
    data = [line for line in yaml.splitlines() if line.startswith("  data:")][0]
    assert data.endswith(
        "[0.0, -1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]"
    )
