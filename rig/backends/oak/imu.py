"""The OAK's IMU as an ImuBackend: raw gyroscope and accelerometer from depthai's IMU node.

The node goes into the pipeline the board's cameras share (``DepthaiDevice``), so the IMU is
opened before the cameras start: depthai builds a device's pipeline once. It reads the RAW
sensors, ``IMUSensor.GYROSCOPE_RAW`` (rad/s) and ``IMUSensor.ACCELEROMETER_RAW`` (m/s^2, gravity
included), in the sensor's own axes with no factory calibration or extrinsics applied, in
batched reports (``setBatchReportThreshold``, ``setMaxBatchReports``), each report stamped on
the device's monotonic clock (``getTimestampDevice``: the clock of the frames'
``device_time_ns``; 1 us resolution).

An ``IMUData`` message holds packets, and each packet the latest report of every enabled
sensor, so the slower sensor's report repeats (luxonis/depthai-core#585). Reports are told
apart by their sequence numbers, one counter per sensor; a jump means reports were lost (on
the device, or dropped from the host queue when the host fell behind). A batch's ``sequence``
counts the messages and skips a number where reports were lost, so a gap means loss as the
protocol says; :attr:`DepthaiImuBackend.samples_lost` counts the lost reports per sensor.

Rates are checked against what depthai exposes of the IMU (``IMU_MODELS``); see
docs/hardware.md, "The OAK IMU".
"""

from __future__ import annotations

import datetime
import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from rig.backends.base import CameraError
from rig.backends.imu import ImuBatch, ImuError, ImuInfo
from rig.backends.oak.device import DepthaiDevice
from rig.backends.oak.errors import depthai_errors, map_depthai_imu_error
from rig.backends.oak.frames import timedelta_to_ns
from rig.backends.oak.planning import DepthaiCameraPlan

log = logging.getLogger(__name__)

NO_IMU = ("", "NONE")  # what getConnectedIMU() reports for a board without one
NO_REPORTS_TIMEOUT_S = 1.0
QUEUE_SIZE = 64  # messages; non-blocking: when the host falls behind the oldest are dropped
BATCH_REPORT_THRESHOLD = 10  # packets per message (at 400 Hz about 25 ms of samples)
MAX_BATCH_REPORTS = 20
_UNSET = datetime.timedelta(0)  # the stamp of a report the sensor has not filled yet


@dataclass(frozen=True)
class ImuModel:
    """What depthai exposes of one IMU type: report rates and nominal noise figures."""

    name: str
    gyro_rates_hz: tuple[int, ...]  # the stable request points, ascending
    accel_rates_hz: tuple[int, ...]
    gyro_max_hz: int  # above the last stable point, up to this: delivered with jitter
    accel_max_hz: int
    gyro_noise_density: float  # rad/s/sqrt(Hz)
    accel_noise_density: float  # m/s^2/sqrt(Hz)
    gyro_random_walk: float  # rad/s^2/sqrt(Hz)
    accel_random_walk: float  # m/s^3/sqrt(Hz)


# Rates from Luxonis' IMU node and BNO08X pages: a request rounds up to the next stable point;
# the raw gyroscope goes to 1000 Hz, with jitter above 400 Hz. The noise figures are the
# simulated IMU's (rig.backends.sim.imu), nominal until measured on the board.
BNO08X = ImuModel(
    "BNO08X", (25, 33, 50, 100, 200, 400), (15, 31, 62, 125, 250, 500), 1000, 500,
    2.4e-4, 1.2e-3, 2.0e-5, 3.0e-4,
)  # fmt: skip
IMU_MODELS = {"BNO085": BNO08X, "BNO086": BNO08X}  # getConnectedIMU() -> model


def report_rate(sensor: str, rate_hz: float, model: ImuModel, imu: str) -> tuple[int, str | None]:
    """The rate to ask depthai for (an int: reportRate is one) and a warning, if any.

    ImuError for a rate the IMU would not deliver as asked (one it rounds to another stable
    point) or cannot deliver at all.
    """
    gyro = sensor == "gyroscope"
    points = model.gyro_rates_hz if gyro else model.accel_rates_hz
    maximum = model.gyro_max_hz if gyro else model.accel_max_hz
    key = "gyro_rate_hz" if gyro else "accel_rate_hz"
    choices = ", ".join(map(str, points))
    beyond = f", or up to {maximum} Hz with jitter" if maximum > points[-1] else ""
    if not rate_hz > 0 or rate_hz > maximum:
        raise ImuError(
            f"{key}={rate_hz:g} is beyond the {imu} {sensor}'s {maximum} Hz: use one of "
            f"{choices} Hz{beyond}"
        )
    if rate_hz <= points[-1] and rate_hz not in points:
        above = next(p for p in points if p >= rate_hz)
        raise ImuError(
            f"{key}={rate_hz:g} is not a rate the {imu} {sensor} delivers as asked (it would "
            f"round up to {above} Hz): use one of {choices} Hz{beyond}"
        )
    if rate_hz != int(rate_hz):
        raise ImuError(f"{key}={rate_hz:g}: depthai takes whole report rates in Hz")
    if rate_hz > points[-1]:
        return int(rate_hz), (
            f"{key}={rate_hz:g}: above {points[-1]} Hz the {imu} {sensor} reports with jitter "
            "(Luxonis); check the sample intervals on the board"
        )
    return int(rate_hz), None


class ReportStream:
    """One sensor's reports as the packets carry them: repeats dropped, lost ones counted."""

    def __init__(self) -> None:
        self.last_sequence: int | None = None
        self.lost = 0

    def take(self, reports: list[Any]) -> tuple[np.ndarray, np.ndarray, bool]:
        """The reports not seen yet: times (N,) int64 ns on the device clock, values (N, 3),
        and whether reports were lost before or among them."""
        lost_before = self.lost
        times: list[int] = []
        values: list[tuple[float, float, float]] = []
        for report in reports:
            stamp = report.getTimestampDevice()
            sequence = report.getSequenceNum()
            if stamp == _UNSET or sequence == self.last_sequence:
                continue
            if self.last_sequence is not None and sequence > self.last_sequence + 1:
                self.lost += sequence - self.last_sequence - 1
            self.last_sequence = sequence
            times.append(timedelta_to_ns(stamp))
            values.append((report.x, report.y, report.z))
        stamps = np.array(times, dtype=np.int64)
        return stamps, np.array(values, dtype=np.float64).reshape(-1, 3), self.lost > lost_before


class DepthaiImuBackend:
    """ImuBackend of the IMU on an OAK board (see the module docstring).

    Pass the DepthaiDevice of the board's cameras, and open the IMU before they start.
    ``gyro_rate_hz`` and ``accel_rate_hz`` are checked against the IMU's rates at open();
    ``batch_report_threshold`` / ``max_batch_reports`` set how many packets a message holds;
    ``no_reports_timeout_s`` bounds how long a started IMU may stay silent before ImuError.
    """

    socket = "IMU"  # its name on the device, beside the cameras' sockets
    plan: DepthaiCameraPlan | None = None  # it has no camera plan

    def __init__(
        self,
        device: DepthaiDevice,
        gyro_rate_hz: float = 400,
        accel_rate_hz: float = 250,
        batch_report_threshold: int = BATCH_REPORT_THRESHOLD,
        max_batch_reports: int = MAX_BATCH_REPORTS,
        no_reports_timeout_s: float = NO_REPORTS_TIMEOUT_S,
    ):
        self.device = device
        self.gyro_rate_hz = gyro_rate_hz
        self.accel_rate_hz = accel_rate_hz
        self.batch_report_threshold = batch_report_threshold
        self.max_batch_reports = max_batch_reports
        self.no_reports_timeout_s = no_reports_timeout_s
        self.warnings: list[str] = []
        self._info: ImuInfo | None = None
        self._queue: Any = None
        self._gyro = ReportStream()
        self._accel = ReportStream()
        self._sequence = 0
        self._armed_at_s: float | None = None
        self._last_report_s: float | None = None

    @property
    def configured(self) -> bool:
        """Whether open() put the IMU node into the pipeline."""
        return self._queue is not None

    @property
    def samples_lost(self) -> tuple[int, int]:
        """Reports lost since open(): (gyroscope, accelerometer), from their sequence numbers."""
        return self._gyro.lost, self._accel.lost

    def open(self) -> ImuInfo:
        """Connect, check the board's IMU and the rates, and add its node to the pipeline;
        ImuError on a board without an IMU (the rig then runs without one)."""
        import depthai as dai

        if self.device.running:
            raise ImuError(
                "opening the IMU: the pipeline already runs; open the IMU before starting the "
                "cameras (depthai builds a device's pipeline once)"
            )
        try:
            imu = self.device.attach(self).getConnectedIMU()
        except CameraError as error:
            self.close()
            raise ImuError(f"opening the IMU: {error}") from error
        except depthai_errors() as error:
            self.close()
            raise map_depthai_imu_error(error, "reading the IMU type") from error
        try:
            info, gyro_hz, accel_hz = self._check(imu)
        except ImuError:
            self.close()
            raise
        try:
            node = self.device.pipeline.create(dai.node.IMU)
            node.enableIMUSensor(dai.IMUSensor.GYROSCOPE_RAW, gyro_hz)
            node.enableIMUSensor(dai.IMUSensor.ACCELEROMETER_RAW, accel_hz)
            node.setBatchReportThreshold(self.batch_report_threshold)
            node.setMaxBatchReports(self.max_batch_reports)
            self._queue = node.out.createOutputQueue(maxSize=QUEUE_SIZE, blocking=False)
        except RuntimeError as error:
            self.close()
            raise map_depthai_imu_error(error, "configuring the IMU") from error
        self._info = info
        self._gyro, self._accel, self._sequence = ReportStream(), ReportStream(), 0
        return info

    def _check(self, imu: str) -> tuple[ImuInfo, int, int]:
        """The info and the report rates of the IMU ``imu``; ImuError if it cannot serve."""
        board = self.device.board_name or self.device.device_id or "the OAK board"
        if imu.strip().upper() in NO_IMU:
            raise ImuError(
                f"{board} has no IMU (depthai reports {imu!r}): the rig runs without motion "
                "data; use a board with one (the OAK-FFC-4P has a BNO086) to record it"
            )
        model = IMU_MODELS.get(imu.strip().upper())
        if model is None:
            raise ImuError(
                f"{board} has a {imu} IMU, which this backend does not know the rates of; "
                f"supported: {', '.join(IMU_MODELS)}. The rig runs without motion data"
            )
        if not 1 <= self.batch_report_threshold <= self.max_batch_reports:
            raise ImuError(
                f"batch_report_threshold={self.batch_report_threshold} must be at least 1 and "
                f"at most max_batch_reports={self.max_batch_reports}"
            )
        gyro_hz, gyro_warning = report_rate("gyroscope", self.gyro_rate_hz, model, imu)
        accel_hz, accel_warning = report_rate("accelerometer", self.accel_rate_hz, model, imu)
        for warning in (gyro_warning, accel_warning):
            if warning and warning not in self.warnings:
                self.warnings.append(warning)
                log.warning("%s", warning)
        info = ImuInfo(
            imu, gyro_hz, accel_hz, model.gyro_noise_density, model.accel_noise_density,
            model.gyro_random_walk, model.accel_random_walk,
        )  # fmt: skip
        return info, gyro_hz, accel_hz

    def start(self) -> None:
        """Start the device pipeline if needed (once its cameras are configured) and arm the
        no-reports watchdog."""
        if self._queue is None:
            raise ImuError("the IMU: open() before start()")
        try:
            self.device.start(self)
        except CameraError as error:
            raise ImuError(f"starting the IMU: {error}") from error
        self._armed_at_s = time.monotonic()
        self._last_report_s = None

    def get_batch(self, timeout_s: float) -> ImuBatch | None:
        """The next message's new reports, or None after ``timeout_s``; ImuError when the IMU
        went away or stayed silent for ``no_reports_timeout_s``."""
        if self._armed_at_s is None or self._info is None:
            raise ImuError("the IMU: start() before get_batch()")
        try:
            data = self._queue.get(datetime.timedelta(seconds=max(0.0, timeout_s)))
        except depthai_errors() as error:
            raise map_depthai_imu_error(error, "reading the IMU") from error
        now_s = time.monotonic()
        if data is None:
            if not self.device.running:
                raise ImuError("reading the IMU: the depthai pipeline stopped")
            since_s = self._armed_at_s if self._last_report_s is None else self._last_report_s
            if now_s - since_s >= self.no_reports_timeout_s:
                raise ImuError(
                    f"the {self._info.name} IMU sent no report for {now_s - since_s:.1f} s while "
                    "the pipeline runs; power-cycle the board, and check it with Luxonis' IMU "
                    "example"
                )
            return None
        self._last_report_s = now_s
        packets = data.packets
        gyro_ns, gyro, gyro_lost = self._gyro.take([p.gyroscope for p in packets])
        accel_ns, accel, accel_lost = self._accel.take([p.acceleroMeter for p in packets])
        self._sequence += 2 if gyro_lost or accel_lost else 1
        return ImuBatch(self._sequence, gyro_ns, gyro, accel_ns, accel)

    def stop(self) -> None:
        """Stop reporting; the device pipeline stops when its cameras have stopped too."""
        self._armed_at_s = None
        try:
            self.device.stop(self)
        except CameraError as error:
            raise ImuError(f"stopping the IMU: {error}") from error

    def close(self) -> None:
        """Release the IMU (and the device when it was the last user). Safe to call twice."""
        self._armed_at_s = None
        self._queue = self._info = None
        self.device.detach(self)
