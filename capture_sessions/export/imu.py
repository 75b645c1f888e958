"""A session's IMU in an export: per pair its angular velocity, per sequence a EuRoC file.

Per pair (the index rows): the mean gyroscope reading over the pair's RS readout window
(from the first row's exposure start to the last row's exposure end, on the MCU clock) and
the reading at its anchor time (the GS mid-exposure, which is the anchor row's), both
interpolated from the recorded samples, in the IMU's axes, with the largest time
uncertainty of the samples used. Per sequence: ``imu0/data.csv`` in the EuRoC layout
(timestamps in ns on the MCU clock; gyroscope rad/s and accelerometer m/s^2 at the
gyroscope's times, the accelerometer interpolated) and ``imu0/sensor.yaml`` with the rate
and the noise figures calibration tools expect (Kalibr's names), covering the sequence's
pairs with ``MARGIN_US`` on each side. Where the session's calibration has the IMU
(``rig calibrate imu``), sample times are corrected by its time offset and ``T_BS`` is its
rotation into the RS camera's axes.

An MCU reset restarts its clock mid-session: the samples then fall into clock epochs (a
step back of ``CLOCK_RESTART_US`` in recording order starts the next, as it does for the
pairs), and a pair's fields come only from the samples of its own epoch.
"""

from __future__ import annotations

import dataclasses
import io
from dataclasses import dataclass
from typing import Any

import numpy as np

from capture_sessions.format import CLOCK_RESTART_US
from capture_sessions.store import ImuStream, SessionReader

MARGIN_US = 100_000.0  # IMU samples kept before the first and after the last pair
EUROC_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)


@dataclass(frozen=True)
class ImuEpoch:
    """The placed samples of one MCU clock epoch (between two resets), in time order."""

    gyro: ImuStream
    accel: ImuStream


@dataclass(frozen=True)
class SessionImu:
    """A session's placed IMU samples and what it said about the IMU."""

    epochs: list[ImuEpoch]  # in recording order
    pair_epochs: dict[int, int]  # pair_index -> its clock epoch (an index into epochs)
    info: dict[str, Any]  # the "imu" event's figures: name, rates, noise densities
    rs_latency_us: float
    gs_latency_us: float
    rows_read_out: int
    rs_from_imu: np.ndarray | None  # the calibrated rotation (None: not calibrated)

    @classmethod
    def of(cls, reader: SessionReader, calibrated: bool = True) -> SessionImu | None:
        """The session's IMU, None when it recorded none (or none placed on the MCU clock).

        ``calibrated``: where the session's calibration has an IMU part (rig calibrate imu),
        its time offset is taken off the sample times and its rotation is given as T_BS;
        without, the times are as recorded (what rig calibrate imu itself measures).
        """
        part = reader.record["calibration"].get("imu") if calibrated else None
        offset_us = float(part["time_offset_us"]) if part else 0.0
        gyro, accel = (_epochs(reader.imu(sensor), offset_us) for sensor in ("gyro", "accel"))
        if not any(len(g.mcu_time_us) >= 2 for g in gyro):
            return None
        accel += [_placed(ImuStream.empty())] * (len(gyro) - len(accel))
        info = next(
            (e["detail"] for e in reader.events()
             if e["kind"] == "imu" and e["detail"].get("state") == "recording"),
            {},
        )  # fmt: skip
        timing = reader.record["calibration"]["timing"]
        epochs = [ImuEpoch(g, a) for g, a in zip(gyro, accel, strict=False)]
        rotation = np.asarray(part["rs_from_imu"], dtype=np.float64) if part else None
        return cls(epochs, _pair_epochs(reader), info, timing["rs_latency_us"],
                   timing["gs_latency_us"], timing["rows_read_out"], rotation)  # fmt: skip

    def pair_fields(self, record: dict[str, Any]) -> dict[str, Any]:
        """The index row fields of one pair (empty where the IMU does not cover it)."""
        start_us, end_us = self._readout_us(record)
        anchor_us = record["gs_trigger_time_us"] + self.gs_latency_us + record["gs_exposure_us"] / 2
        epoch = self._epoch_of(record)
        if epoch is None or not _covers(epoch.gyro, start_us, end_us):
            return {}
        gyro = epoch.gyro
        grid = np.linspace(start_us, end_us, 32)
        used = (gyro.mcu_time_us >= start_us - 5e3) & (gyro.mcu_time_us <= end_us + 5e3)
        return {
            "imu_gyro_readout_rad_s": _at(gyro, grid).mean(axis=0).round(6).tolist(),
            "imu_gyro_anchor_rad_s": _at(gyro, np.array([anchor_us]))[0].round(6).tolist(),
            "imu_time_uncertainty_us": round(
                float(gyro.time_uncertainty_us[used].max(initial=0.0)), 2
            ),
        }

    def euroc_files(self, records: list[dict[str, Any]]) -> dict[str, bytes]:
        """``imu0/data.csv`` and ``imu0/sensor.yaml`` for a sequence's pairs: the samples of
        their clock epoch from the first RS trigger to the last, widened by ``MARGIN_US``
        (empty when no sample falls there)."""
        epoch = self._epoch_of(records[0])
        if epoch is None or len(epoch.accel.mcu_time_us) < 2:
            return {}
        start_us = min(r["rs_trigger_time_us"] for r in records) - MARGIN_US
        end_us = max(r["rs_trigger_time_us"] for r in records) + MARGIN_US
        times = epoch.gyro.mcu_time_us
        keep = (times >= start_us) & (times <= end_us)
        if not keep.any():
            return {}
        at_us = times[keep]
        accel = _at(epoch.accel, at_us)
        table = io.StringIO()
        table.write(EUROC_HEADER + "\n")
        for t, w, a in zip(at_us, epoch.gyro.values[keep], accel, strict=True):
            values = ",".join(f"{v:.9g}" for v in (*w, *a))
            table.write(f"{round(t * 1e3)},{values}\n")
        return {"imu0/data.csv": table.getvalue().encode(), "imu0/sensor.yaml": self._yaml()}

    def _readout_us(self, record: dict[str, Any]) -> tuple[float, float]:
        """A pair's RS readout window on the MCU clock: the first row's exposure start to
        the last row's exposure end."""
        start_us = record["rs_trigger_time_us"] + self.rs_latency_us
        readout_us = (self.rows_read_out - 1) * record["line_time_us"]
        return start_us, start_us + readout_us + record["rs_exposure_us"]

    def _epoch_of(self, record: dict[str, Any]) -> ImuEpoch | None:
        """The samples of a pair's clock epoch (None if the IMU placed none in it: a session
        that ended soon after a reset, before the new clock's fit)."""
        epoch = self.pair_epochs.get(record["pair_index"], 0)
        return self.epochs[epoch] if epoch < len(self.epochs) else None

    def _yaml(self) -> bytes:
        """The sensor's figures in the layout of EuRoC's (and Kalibr's) imu.yaml."""
        info = self.info
        transform = np.eye(4)
        if self.rs_from_imu is None:
            t_bs = "T_BS:  # IMU axes to body: not calibrated yet (rig calibrate imu)"
            when = "timestamps on the sync MCU clock"
        else:
            transform[:3, :3] = self.rs_from_imu
            t_bs = "T_BS:  # IMU axes to body (the RS camera's): rig calibrate imu, no lever arm"
            when = "timestamps on the sync MCU clock, less the calibrated IMU time offset"
        lines = [
            "sensor_type: imu",
            f"comment: {info.get('name', 'IMU')}, raw, in its own axes; {when}",
            t_bs,
            "  cols: 4",
            "  rows: 4",
            f"  data: {[round(float(v), 9) for v in transform.ravel()]}",
            f"rate_hz: {info.get('gyro_rate_hz', _rate_hz(self.epochs[0].gyro.mcu_time_us)):g}",
            f"gyroscope_noise_density: {info.get('gyro_noise_density', 0.0):g}",
            f"gyroscope_random_walk: {info.get('gyro_random_walk', 0.0):g}",
            f"accelerometer_noise_density: {info.get('accel_noise_density', 0.0):g}",
            f"accelerometer_random_walk: {info.get('accel_random_walk', 0.0):g}",
        ]
        return ("\n".join(lines) + "\n").encode()


def _epochs(stream: ImuStream, offset_us: float = 0.0) -> list[ImuStream]:
    """The placed samples split into MCU clock epochs (recording order), each in time order,
    their MCU times less ``offset_us``."""
    stream = dataclasses.replace(stream, mcu_time_us=stream.mcu_time_us - offset_us)
    placed = np.flatnonzero(np.isfinite(stream.mcu_time_us))
    times = stream.mcu_time_us[placed]
    starts = np.flatnonzero(np.diff(times) < -CLOCK_RESTART_US) + 1
    return [_placed(stream, rows) for rows in np.split(placed, starts)]


def _placed(stream: ImuStream, rows: np.ndarray | None = None) -> ImuStream:
    """The samples ``rows`` (default: all) in time order."""
    rows = np.arange(len(stream.mcu_time_us)) if rows is None else rows
    order = rows[np.argsort(stream.mcu_time_us[rows], kind="stable")]
    return ImuStream(
        stream.report[order], stream.board_time_ns[order], stream.mcu_time_us[order],
        stream.time_uncertainty_us[order], stream.values[order],
    )  # fmt: skip


def _pair_epochs(reader: SessionReader) -> dict[int, int]:
    """Each pair's MCU clock epoch: a pair ``CLOCK_RESTART_US`` earlier than the one before
    it (in commit order) starts the next, the rule the recording split its samples by."""
    epochs: dict[int, int] = {}
    epoch, last_us = 0, None
    for record in reader.pairs():
        time_us = record["rs_trigger_time_us"]
        if last_us is not None and time_us < last_us - CLOCK_RESTART_US:
            epoch += 1
        epochs[record["pair_index"]] = epoch
        last_us = time_us
    return epochs


def _covers(stream: ImuStream, start_us: float, end_us: float) -> bool:
    """Whether the samples span the MCU times [start, end]."""
    times = stream.mcu_time_us
    return len(times) >= 2 and times[0] <= start_us and end_us <= times[-1]


def _at(stream: ImuStream, times_us: np.ndarray) -> np.ndarray:
    """(N, 3) readings linearly interpolated at MCU times ``times_us``."""
    return np.column_stack(
        [np.interp(times_us, stream.mcu_time_us, stream.values[:, axis]) for axis in range(3)]
    )


def _rate_hz(times_us: np.ndarray) -> float:
    """The sample rate from the median interval."""
    return 1e6 / float(np.median(np.diff(times_us)))
