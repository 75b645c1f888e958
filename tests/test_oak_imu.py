"""The OAK IMU (DepthaiImuBackend) run on the fake depthai, beside the cameras on one board.

The fake (``tests/depthai_fake``) holds every class, call, keyword and enum member to the
stubs of the installed depthai wheel; its IMU packs packets as depthai does (the latest report
of both sensors in each, so the slower one repeats). The tests drive open / start / batches /
stop / close, a board without an IMU, rates the IMU cannot give, lost reports, the errors
depthai raises, and broken depthai calls applied to a copy of the backend.
"""

from __future__ import annotations

import datetime
import re
import sys
import time

import numpy as np
import pytest

from rig.backends.imu import ImuBackend, ImuError
from rig.backends.oak.camera import DepthaiCameraBackend
from rig.backends.oak.device import DepthaiDevice
from rig.backends.oak.imu import BNO08X, DepthaiImuBackend, ReportStream, report_rate
from tests.depthai_fake import FakeBoard, OakBench, install
from tests.depthai_fake.bench import FakeImu
from tests.depthai_fake.fake import QUEUE_CLOSED, IMUReportGyroscope, XLinkReadError
from tests.test_depthai_backend import bring_up as _bring_up_cameras
from tests.test_oak_device_path import _broken_copy, _gs_image

pytest.importorskip("depthai")

GYRO_BASE = FakeImu.SENSORS["GYROSCOPE_RAW"][2]
ACCEL_BASE = FakeImu.SENSORS["ACCELEROMETER_RAW"][2]


@pytest.fixture
def bench(monkeypatch: pytest.MonkeyPatch) -> OakBench:
    """The fake depthai installed as ``depthai``, with no board plugged in yet."""
    return install(monkeypatch)


def _rig(
    imu_class: type[DepthaiImuBackend] = DepthaiImuBackend, **imu_options: object
) -> tuple[DepthaiImuBackend, DepthaiCameraBackend, DepthaiCameraBackend]:
    """The IMU and the lab pair of cameras on one OAK-FFC-4P R7."""
    device = DepthaiDevice(ffc4p_board_revision=7)
    rs = DepthaiCameraBackend("CAM_A", "IMX378", device)
    gs = DepthaiCameraBackend("CAM_B", "OV9282", device)
    return imu_class(device, **imu_options), rs, gs


def _bring_up(imu: DepthaiImuBackend, rs: DepthaiCameraBackend, gs: DepthaiCameraBackend) -> None:
    """The daemon's order: the IMU opened before the cameras start, then started."""
    imu.open()
    _bring_up_cameras(rs, gs)
    imu.start()


def _close(*backends: DepthaiImuBackend | DepthaiCameraBackend) -> None:
    for backend in backends:
        backend.close()


def _sent(board: FakeBoard, count: int) -> None:
    board.send_imu(board.imu_packets(count))


# --- a board with an IMU ----------------------------------------------------------------------


def test_open_asks_for_the_raw_sensors_batched_beside_the_cameras(bench: OakBench) -> None:
    board = bench.add_board()
    imu, rs, gs = _rig()
    assert isinstance(imu, ImuBackend)
    info = imu.open()
    assert (info.name, info.gyro_rate_hz, info.accel_rate_hz) == ("BNO086", 400, 250)
    assert info.gyro_noise_density == BNO08X.gyro_noise_density
    request = board.imu_request()
    assert request.sensors == {"GYROSCOPE_RAW": 400, "ACCELEROMETER_RAW": 250}
    assert (request.batch_report_threshold, request.max_batch_reports) == (10, 20)
    assert request.queues == ((64, False),)
    assert imu.warnings == []
    _bring_up_cameras(rs, gs)
    assert imu.device.running  # the cameras started the pipeline, the IMU node in it
    imu.start()  # arms its watchdog
    _sent(board, 1)
    assert imu.get_batch(1.0) is not None
    imu.stop()
    assert imu.device.running  # the cameras still stream
    _close(imu, rs, gs)
    assert board.available


def test_batches_hold_each_sample_once_on_the_device_clock(bench: OakBench) -> None:
    board = bench.add_board()
    imu, rs, gs = _rig()
    _bring_up(imu, rs, gs)
    _sent(board, 10)  # gyro every 2.5 ms, accel every 4 ms: 10 instants, 10 ms in 2.5 ms steps
    _sent(board, 10)
    first, second = imu.get_batch(1.0), imu.get_batch(1.0)
    assert first is not None and second is not None
    assert (first.sequence, second.sequence) == (1, 2)
    gyro_ns = np.concatenate([first.gyro_time_ns, second.gyro_time_ns])
    accel_ns = np.concatenate([first.accel_time_ns, second.accel_time_ns])
    assert gyro_ns.dtype == accel_ns.dtype == np.int64
    # 20 packets: the instants of either sensor; gyroscope at 0, 2.5, 5 ... ms, accelerometer
    # at 0, 4, 8 ... ms; the accelerometer's report repeats in packets between its samples.
    assert np.all(np.diff(gyro_ns) == 2_500_000)
    assert np.all(np.diff(accel_ns) == 4_000_000)
    assert len(gyro_ns) + len(accel_ns) - len(set(gyro_ns) & set(accel_ns)) == 20
    gyro = np.concatenate([first.gyro_rad_s, second.gyro_rad_s])
    accel = np.concatenate([first.accel_m_s2, second.accel_m_s2])
    assert gyro.shape == (len(gyro_ns), 3) and accel.shape == (len(accel_ns), 3)
    np.testing.assert_allclose(gyro, GYRO_BASE + 1e-4 * np.arange(len(gyro))[:, None])
    np.testing.assert_allclose(accel, ACCEL_BASE + 1e-4 * np.arange(len(accel))[:, None])
    # The device clock, as the frames' device_time_ns: the host's minus the board's lag.
    board.emit("CAM_B", _gs_image())
    frame = gs.get_frame(1.0)
    assert frame is not None
    assert abs(frame.device_time_ns - gyro_ns[0]) < 1e9
    assert abs(gyro_ns[0] + board.device_clock_behind_us * 1000 - time.monotonic_ns()) < 1e9
    assert imu.samples_lost == (0, 0)
    assert imu.get_batch(0.01) is None  # nothing sent: a timeout, not an error
    _close(imu, rs, gs)


def test_stop_keeps_the_pipeline_for_the_cameras_and_close_releases(bench: OakBench) -> None:
    board = bench.add_board()
    imu, rs, gs = _rig()
    _bring_up(imu, rs, gs)
    rs.stop()
    gs.stop()
    assert imu.device.running  # the IMU still reports
    _sent(board, 5)
    assert imu.get_batch(1.0) is not None
    imu.stop()
    assert not imu.device.running
    with pytest.raises(ImuError, match=r"start\(\) before get_batch"):
        imu.get_batch(0.01)
    _close(imu, rs, gs)
    imu.close()  # twice: no error
    assert board.available


def test_the_imu_alone_runs_its_own_pipeline(bench: OakBench) -> None:
    board = bench.add_board()
    imu = DepthaiImuBackend(DepthaiDevice(), gyro_rate_hz=200, accel_rate_hz=125)
    assert imu.open().gyro_rate_hz == 200
    imu.start()
    _sent(board, 4)
    batch = imu.get_batch(1.0)
    assert batch is not None and np.all(np.diff(batch.gyro_time_ns) == 5_000_000)
    imu.stop()
    imu.close()
    assert board.available


# --- a board without an IMU, or with one this backend does not know -------------------------


def test_a_board_without_an_imu_says_so_and_the_cameras_run(bench: OakBench) -> None:
    board = bench.add_board(imu="NONE")
    imu, rs, gs = _rig()
    with pytest.raises(ImuError, match=r"DD2090 has no IMU \(depthai reports 'NONE'\).*without"):
        imu.open()
    assert board.available  # the failed IMU let the board go
    _bring_up_cameras(rs, gs)
    board.emit("CAM_B", _gs_image())
    assert gs.get_frame(1.0) is not None
    with pytest.raises(ImuError, match=r"open\(\) before start"):
        imu.start()
    _close(imu, rs, gs)
    assert board.available


def test_an_imu_of_unknown_rates_is_refused(bench: OakBench) -> None:
    bench.add_board(imu="BMI270")
    imu, _, _ = _rig()
    with pytest.raises(ImuError, match=r"a BMI270 IMU, .* supported: BNO085, BNO086"):
        imu.open()


# --- rates ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"gyro_rate_hz": 300}, r"gyro_rate_hz=300 .* round up to 400 Hz\): use one of 25, 33"),
        ({"gyro_rate_hz": 1200}, r"gyro_rate_hz=1200 is beyond the BNO086 gyroscope's 1000 Hz"),
        ({"gyro_rate_hz": 450.5}, r"gyro_rate_hz=450.5: depthai takes whole report rates"),
        ({"accel_rate_hz": 100}, r"accel_rate_hz=100 .* round up to 125 Hz"),
        ({"accel_rate_hz": 512}, r"accel_rate_hz=512 is beyond the BNO086 accelerometer's 500"),
        ({"accel_rate_hz": 0}, r"accel_rate_hz=0 is beyond"),
        ({"gyro_rate_hz": float("nan")}, r"gyro_rate_hz=nan is beyond"),
        ({"batch_report_threshold": 30}, r"batch_report_threshold=30 must be .* at most max_b"),
        ({"batch_report_threshold": 0}, r"batch_report_threshold=0 must be at least 1"),
    ],
)  # fmt: skip
def test_rates_the_imu_cannot_give_are_refused(
    bench: OakBench, options: dict[str, float], message: str
) -> None:
    board = bench.add_board()
    imu, _, _ = _rig(**options)
    with pytest.raises(ImuError, match=message):
        imu.open()
    assert board.available
    assert board.device is None


def test_a_gyroscope_above_its_stable_rates_is_asked_for_with_a_warning(bench: OakBench) -> None:
    board = bench.add_board()
    imu, _, _ = _rig(gyro_rate_hz=1000.0, accel_rate_hz=500)
    assert imu.open().gyro_rate_hz == 1000
    assert board.imu_request().sensors == {"GYROSCOPE_RAW": 1000, "ACCELEROMETER_RAW": 500}
    (warning,) = imu.warnings
    assert "above 400 Hz the BNO086 gyroscope reports with jitter" in warning
    imu.close()


def test_report_rate_takes_the_stable_points_as_ints() -> None:
    for rate in BNO08X.gyro_rates_hz:
        assert report_rate("gyroscope", float(rate), BNO08X, "BNO086") == (rate, None)
    assert report_rate("accelerometer", 500, BNO08X, "BNO086") == (500, None)


# --- lost and repeated reports ----------------------------------------------------------------


def test_lost_reports_leave_a_sequence_gap_and_are_counted(bench: OakBench) -> None:
    board = bench.add_board()
    imu, rs, gs = _rig()
    _bring_up(imu, rs, gs)
    sent = board.send_imu(board.imu_packets(10)).packets
    dropped = board.imu_packets(10)  # lost on the way (the device or the link dropped them)
    sent = [*sent, *board.send_imu(board.imu_packets(10)).packets]
    first, second = imu.get_batch(1.0), imu.get_batch(1.0)
    assert first is not None and second is not None
    assert (first.sequence, second.sequence) == (1, 3)  # a gap: reports were lost

    def new_in_dropped(field: str) -> int:
        seen = {getattr(p, field).sequence for p in sent}  # a report repeats into the next
        return len({getattr(p, field).sequence for p in dropped} - seen)

    assert imu.samples_lost == (new_in_dropped("gyroscope"), new_in_dropped("acceleroMeter"))
    assert min(imu.samples_lost) > 0
    gap_ns = second.gyro_time_ns[0] - first.gyro_time_ns[-1]
    assert gap_ns == (imu.samples_lost[0] + 1) * 2_500_000
    _close(imu, rs, gs)


def test_a_host_that_falls_behind_loses_the_oldest_messages_and_sees_the_gap(
    bench: OakBench,
) -> None:
    board = bench.add_board()
    imu, rs, gs = _rig()
    _bring_up(imu, rs, gs)
    _sent(board, 2)
    read = imu.get_batch(1.0)
    assert read is not None and read.sequence == 1
    for _ in range(70):  # more messages than the non-blocking queue holds: the oldest go
        _sent(board, 2)
    batch = imu.get_batch(1.0)
    assert batch is not None and batch.sequence == 3  # messages 2 to 7 were dropped: a gap
    last_ns = read.gyro_time_ns[-1]
    assert imu.samples_lost[0] > 0
    assert batch.gyro_time_ns[0] - last_ns == (imu.samples_lost[0] + 1) * 2_500_000
    _close(imu, rs, gs)


def test_an_unfilled_report_is_skipped_and_the_first_real_one_kept() -> None:
    def report(sequence: int, device_us: int) -> IMUReportGyroscope:
        stamp = datetime.timedelta(microseconds=device_us)
        fields = {"sequence": sequence, "x": 1.0, "y": 2.0, "z": 3.0, "_device_time": stamp}
        return IMUReportGyroscope._new(**fields)

    stream = ReportStream()
    # Before the sensor's first sample a packet carries an empty report (sequence 0, stamp 0).
    times, values, lost = stream.take([report(0, 0), report(0, 1000), report(0, 1000)])
    assert times.tolist() == [1_000_000] and values.tolist() == [[1.0, 2.0, 3.0]]
    assert not lost
    times, _, lost = stream.take([report(1, 3500), report(4, 11000)])
    assert times.tolist() == [3_500_000, 11_000_000] and lost and stream.lost == 2


# --- errors, mapped as the cameras' ---------------------------------------------------------


def test_an_unplugged_board_is_an_imu_error_naming_the_fix(bench: OakBench) -> None:
    board = bench.add_board()
    imu, rs, gs = _rig()
    _bring_up(imu, rs, gs)
    board.unplug()
    with pytest.raises(ImuError, match=rf"reading the IMU: device connection lost \({QUEUE_CLOSED}"
                       r"\); check the USB3 cable, hub and power"):  # fmt: skip
        imu.get_batch(0.05)
    imu.stop()  # nothing left to stop: no error
    _close(imu, rs, gs)


def test_no_board_is_an_imu_error(bench: OakBench) -> None:
    imu, _, _ = _rig()
    with pytest.raises(ImuError, match=r"opening the IMU: any OAK device not available"):
        imu.open()


def test_a_failing_imu_type_read_is_mapped_and_releases(bench: OakBench) -> None:
    board = bench.add_board()
    lost = "Couldn't read data from stream: '__rpc_main' (X_LINK_ERROR)"
    bench.fail("Device.getConnectedIMU", XLinkReadError(lost))
    imu, _, _ = _rig()
    with pytest.raises(ImuError, match=r"reading the IMU type: device connection lost"):
        imu.open()
    assert board.available


def test_a_failing_node_is_a_depthai_error_of_the_imu(bench: OakBench) -> None:
    board = bench.add_board()
    bench.fail("node.IMU.enableIMUSensor", RuntimeError("IMU sensor config invalid"))
    imu, _, _ = _rig()
    with pytest.raises(ImuError, match=r"configuring the IMU: depthai error: IMU sensor config"):
        imu.open()
    assert board.available


def test_the_imu_opened_after_the_cameras_started_is_refused(bench: OakBench) -> None:
    bench.add_board()
    imu, rs, gs = _rig()
    _bring_up_cameras(rs, gs)
    with pytest.raises(ImuError, match=r"pipeline already runs; open the IMU before starting"):
        imu.open()
    _close(imu, rs, gs)


def test_starting_before_the_cameras_are_configured_is_refused(bench: OakBench) -> None:
    bench.add_board()
    imu, rs, gs = _rig()
    imu.open()
    rs.open()
    with pytest.raises(ImuError, match=r"starting the IMU: configure CAM_A before starting"):
        imu.start()
    _close(imu, rs, gs)


def test_a_silent_imu_is_an_error_after_its_timeout(bench: OakBench) -> None:
    board = bench.add_board()
    imu, rs, gs = _rig(no_reports_timeout_s=0.05)
    _bring_up(imu, rs, gs)
    assert imu.get_batch(0.0) is None  # silent for less than the timeout
    with pytest.raises(ImuError, match=r"the BNO086 IMU sent no report for 0\.\d s"):
        imu.get_batch(0.1)
    _sent(board, 3)
    assert imu.get_batch(1.0) is not None  # it spoke again
    _close(imu, rs, gs)


def test_a_failing_pipeline_stop_is_an_imu_error(bench: OakBench) -> None:
    bench.add_board()
    imu, rs, gs = _rig()
    _bring_up(imu, rs, gs)
    rs.stop()
    gs.stop()
    queue_exception = sys.modules["depthai"].MessageQueue.QueueException
    bench.fail("Pipeline.stop", queue_exception(QUEUE_CLOSED))
    with pytest.raises(ImuError, match=r"stopping the IMU: stopping the pipeline: device conn"):
        imu.stop()
    _close(imu, rs, gs)


# --- the fake refuses broken depthai calls ----------------------------------------------------


@pytest.mark.parametrize(
    ("correct", "broken", "stub"),
    [
        pytest.param("IMUSensor.GYROSCOPE_RAW, gyro_hz)", "IMUSensor.GYROSCOPE_RAW, rate=gyro_hz)",
                     "depthai.node.IMU.enableIMUSensor", id="enableIMUSensor(rate=)"),
        pytest.param("IMUSensor.GYROSCOPE_RAW, gyro_hz)",
                     "IMUSensor.GYROSCOPE_RAW, float(gyro_hz))",
                     "depthai.node.IMU.enableIMUSensor", id="enableIMUSensor(float)"),
        pytest.param("dai.IMUSensor.ACCELEROMETER_RAW", "dai.IMUSensor.RAW_ACCELEROMETER",
                     "depthai.IMUSensor has no attribute 'RAW_ACCELEROMETER'",
                     id="IMUSensor.RAW_ACCELEROMETER"),
        pytest.param("setBatchReportThreshold(self.batch_report_threshold)",
                     "setBatchReportThreshold(threshold=self.batch_report_threshold)",
                     "depthai.node.IMU.setBatchReportThreshold", id="threshold="),
        pytest.param("attach(self).getConnectedIMU()", "attach(self).getConnectedImu()",
                     "depthai.Device has no attribute 'getConnectedImu'", id="getConnectedImu"),
        pytest.param("p.acceleroMeter for", "p.accelerometer for",
                     "depthai.IMUPacket has no attribute 'accelerometer'", id="accelerometer"),
        pytest.param("node.out.createOutputQueue", "node.output.createOutputQueue",
                     "depthai.node.IMU has no attribute 'output'", id="node.output"),
    ],
)  # fmt: skip
def test_a_broken_depthai_call_fails_naming_its_stub(
    bench: OakBench, correct: str, broken: str, stub: str
) -> None:
    board = bench.add_board()
    imu, rs, gs = _rig(_broken_copy("imu", correct, broken).DepthaiImuBackend)
    try:
        with pytest.raises((TypeError, AttributeError), match=re.escape(stub)):
            _bring_up(imu, rs, gs)
            _sent(board, 5)
            imu.get_batch(1.0)
    finally:
        _close(imu, rs, gs)
    assert board.available
