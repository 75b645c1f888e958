"""A session's IMU in an export: per pair its angular velocity, per sequence a EuRoC file.

Per pair (the index rows): the mean gyroscope reading over the pair's RS readout window
(from the first row's exposure start to the last row's exposure end, on the MCU clock) and
the reading at its anchor time (the GS mid-exposure, which is the anchor row's), both
interpolated from the recorded samples, in the IMU's axes, with the largest time
uncertainty of the samples used. Per sequence: ``imu0/data.csv`` in the EuRoC layout
(timestamps in ns on the MCU clock; gyroscope rad/s and accelerometer m/s^2 at the
gyroscope's times, the accelerometer interpolated) and ``imu0/sensor.yaml`` with the rate
and the noise figures calibration tools expect (Kalibr's names), covering the sequence's
pairs with ``MARGIN_US`` on each side.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np

from capture_sessions.store import ImuStream, SessionReader

MARGIN_US = 100_000.0  # IMU samples kept before the first and after the last pair
EUROC_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)


@dataclass(frozen=True)
class SessionImu:
    """A session's placed IMU samples and what it said about the IMU."""

    gyro: ImuStream
    accel: ImuStream
    info: dict[str, Any]  # the "imu" event's figures: name, rates, noise densities
    rs_latency_us: float
    gs_latency_us: float
    rows_read_out: int

    @classmethod
    def of(cls, reader: SessionReader) -> SessionImu | None:
        """The session's IMU, None when it recorded none (or none placed on the MCU clock)."""
        gyro, accel = (_placed(reader.imu(sensor)) for sensor in ("gyro", "accel"))
        if len(gyro.mcu_time_us) < 2:
            return None
        info = next(
            (e["detail"] for e in reader.events()
             if e["kind"] == "imu" and e["detail"].get("state") == "recording"),
            {},
        )  # fmt: skip
        timing = reader.record["calibration"]["timing"]
        return cls(gyro, accel, info, timing["rs_latency_us"], timing["gs_latency_us"],
                   timing["rows_read_out"])  # fmt: skip

    def pair_fields(self, record: dict[str, Any]) -> dict[str, Any]:
        """The index row fields of one pair (empty where the IMU does not cover it)."""
        start_us = record["rs_trigger_time_us"] + self.rs_latency_us
        end_us = (
            start_us + (self.rows_read_out - 1) * record["line_time_us"] + record["rs_exposure_us"]
        )
        anchor_us = record["gs_trigger_time_us"] + self.gs_latency_us + record["gs_exposure_us"] / 2
        times = self.gyro.mcu_time_us
        if start_us < times[0] or end_us > times[-1]:
            return {}
        grid = np.linspace(start_us, end_us, 32)
        used = (times >= start_us - 5e3) & (times <= end_us + 5e3)
        return {
            "imu_gyro_readout_rad_s": _at(self.gyro, grid).mean(axis=0).round(6).tolist(),
            "imu_gyro_anchor_rad_s": _at(self.gyro, np.array([anchor_us]))[0].round(6).tolist(),
            "imu_time_uncertainty_us": round(
                float(self.gyro.time_uncertainty_us[used].max(initial=0.0)), 2
            ),
        }

    def euroc_files(self, start_us: float, end_us: float) -> dict[str, bytes]:
        """``imu0/data.csv`` and ``imu0/sensor.yaml`` for the MCU times [start, end]
        widened by ``MARGIN_US`` (empty when no sample falls there)."""
        times = self.gyro.mcu_time_us
        keep = (times >= start_us - MARGIN_US) & (times <= end_us + MARGIN_US)
        if not keep.any() or len(self.accel.mcu_time_us) < 2:
            return {}
        at_us = times[keep]
        accel = _at(self.accel, at_us)
        table = io.StringIO()
        table.write(EUROC_HEADER + "\n")
        for t, w, a in zip(at_us, self.gyro.values[keep], accel, strict=True):
            values = ",".join(f"{v:.9g}" for v in (*w, *a))
            table.write(f"{round(t * 1e3)},{values}\n")
        return {"imu0/data.csv": table.getvalue().encode(), "imu0/sensor.yaml": self._yaml()}

    def _yaml(self) -> bytes:
        """The sensor's figures in the layout of EuRoC's (and Kalibr's) imu.yaml."""
        info = self.info
        lines = [
            "sensor_type: imu",
            f"comment: {info.get('name', 'IMU')}, raw, in its own axes; timestamps on the sync "
            "MCU clock",
            "T_BS:  # IMU axes to body: not calibrated yet (rig calibrate imu)",
            "  cols: 4",
            "  rows: 4",
            f"  data: {np.eye(4).ravel().tolist()}",
            f"rate_hz: {info.get('gyro_rate_hz', _rate_hz(self.gyro.mcu_time_us)):g}",
            f"gyroscope_noise_density: {info.get('gyro_noise_density', 0.0):g}",
            f"gyroscope_random_walk: {info.get('gyro_random_walk', 0.0):g}",
            f"accelerometer_noise_density: {info.get('accel_noise_density', 0.0):g}",
            f"accelerometer_random_walk: {info.get('accel_random_walk', 0.0):g}",
        ]
        return ("\n".join(lines) + "\n").encode()


def _placed(stream: ImuStream) -> ImuStream:
    """The samples placed on the MCU clock, in time order."""
    keep = np.isfinite(stream.mcu_time_us)
    order = np.argsort(stream.mcu_time_us[keep], kind="stable")
    return ImuStream(
        stream.report[keep][order], stream.board_time_ns[keep][order],
        stream.mcu_time_us[keep][order], stream.time_uncertainty_us[keep][order],
        stream.values[keep][order],
    )  # fmt: skip


def _at(stream: ImuStream, times_us: np.ndarray) -> np.ndarray:
    """(N, 3) readings linearly interpolated at MCU times ``times_us``."""
    return np.column_stack(
        [np.interp(times_us, stream.mcu_time_us, stream.values[:, axis]) for axis in range(3)]
    )


def _rate_hz(times_us: np.ndarray) -> float:
    """The sample rate from the median interval."""
    return 1e6 / float(np.median(np.diff(times_us)))
