"""The hardware the fake depthai simulates: OAK boards, their sensors, frames, IMU and faults.

``install(monkeypatch)`` puts the fake in ``sys.modules["depthai"]`` (the oak backend imports
depthai lazily, so it gets the fake) and returns an empty :class:`OakBench`; add boards to
it, then drive the backend. A test plays the sync MCU with :meth:`FakeBoard.emit`, and the
IMU with :meth:`FakeBoard.imu_packets` and :meth:`FakeBoard.send_imu`.
"""

from __future__ import annotations

import datetime
import sys
import time
from dataclasses import dataclass

import numpy as np
import pytest

from tests.depthai_fake import checked, fake


@dataclass(frozen=True)
class FakeSensor:
    """A sensor type and the modes a device reports for it (width, height, min/max fps)."""

    name: str
    modes: tuple[tuple[int, int, float, float], ...]


# What a device reports through getConnectedCameraFeatures: the fake's figures, close to the
# Luxonis sensor pages (a real device's list is longer and its fps limits differ).
SENSORS = {
    "IMX378": FakeSensor("IMX378", ((1920, 1080, 1.0, 60.0), (3840, 2160, 1.0, 30.0))),
    "OV9282": FakeSensor("OV9282", ((1280, 800, 1.0, 120.0), (1280, 720, 1.0, 120.0))),
    "AR0234": FakeSensor("AR0234", ((1920, 1200, 1.0, 60.0),)),
}
FFC4P_EEPROM = ("DD2090", "R7M1E7")  # an OAK-FFC-4P R7: board name and revision


@dataclass(frozen=True)
class CameraRequest:
    """What the backend asked of one camera node, in plain values."""

    sensor_resolution: tuple[int, int] | None
    sensor_fps: float | None
    output_size: tuple[int, int]
    frame_type: str  # an ImgFrame.Type name
    output_fps: float | None
    queues: tuple[tuple[int, bool], ...]  # (maxSize, blocking) of each output queue
    frame_sync_mode: str  # of the initial control
    trigger: tuple[int, int]  # (numFramesBurst, numFramesDiscard) of the initial control
    initial_exposure: tuple[int, int] | None  # (us, ISO) of the initial control
    runtime_exposures: tuple[tuple[int, int], ...]  # (us, ISO) sent through inputControl


@dataclass(frozen=True)
class ImuRequest:
    """What the backend asked of the IMU node, in plain values."""

    sensors: dict[str, int]  # IMUSensor name -> report rate (Hz)
    batch_report_threshold: int
    max_batch_reports: int
    queues: tuple[tuple[int, bool], ...]  # (maxSize, blocking) of each output queue


class FakeImu:
    """The board's IMU while its node runs: samples at the rates asked, packed as depthai does.

    Each packet carries the latest report of both sensors, so the slower one repeats, and a
    sensor that has not sampled yet gives an unfilled report (sequence 0, stamp 0)
    (luxonis/depthai-core#585). Sequence numbers start at 0, per sensor; a sample's values
    are ``base + 1e-4 * sequence`` on every axis, so a test can tell samples apart.
    """

    # IMUSensor name -> the report class, the packet field, the values' base
    SENSORS = {
        "GYROSCOPE_RAW": (fake.IMUReportGyroscope, "gyroscope", (0.1, -0.2, 0.3)),  # rad/s
        "ACCELEROMETER_RAW": (fake.IMUReportAccelerometer, "acceleroMeter", (0.2, -9.81, 0.1)),
    }

    def __init__(self, rates_hz: dict[str, int], start_device_us: float) -> None:
        self.periods_us = {name: 1e6 / rates_hz[name] for name in self.SENSORS if name in rates_hz}
        self.next_us = dict.fromkeys(self.periods_us, start_device_us)
        self.sequence = dict.fromkeys(self.periods_us, -1)
        self.latest = {name: kind._new(**_fields(0, 0.0, (0.0,) * 3))
                       for name, (kind, _, _) in self.SENSORS.items()}  # fmt: skip

    def packets(self, count: int) -> list[fake.IMUPacket]:
        """The next ``count`` packets: one per instant either sensor samples."""
        result = []
        for _ in range(count):
            now_us = min(self.next_us.values())
            for name in [n for n, due in self.next_us.items() if due <= now_us + 1e-6]:
                kind, _, base = self.SENSORS[name]
                self.sequence[name] += 1
                values = tuple(b + 1e-4 * self.sequence[name] for b in base)
                self.latest[name] = kind._new(**_fields(self.sequence[name], now_us, values))
                self.next_us[name] += self.periods_us[name]
            fields = {field: self.latest[name] for name, (_, field, _) in self.SENSORS.items()}
            result.append(fake.IMUPacket._new(**fields))
        return result


def _fields(sequence: int, device_us: float, values: tuple[float, ...]) -> dict[str, object]:
    """A report's fields, stamped at ``device_us`` on the device clock (0: not filled)."""
    stamp = datetime.timedelta(microseconds=round(device_us))
    x, y, z = values
    return {"sequence": sequence, "x": x, "y": y, "z": z, "_device_time": stamp}


def _exposure(control: fake.CameraControl) -> tuple[int, int] | None:
    manual = control.expManual
    return None if manual is None else (manual.exposureTimeUs, manual.sensitivityIso)


class FakeBoard:
    """One OAK board: its sensors by socket, its EEPROM (None: nothing flashed), its state."""

    def __init__(
        self, device_id: str, sensors: dict[str, str], eeprom: tuple[str, str] | None, imu: str
    ) -> None:
        self.device_id = device_id
        self.sensors = {socket: SENSORS[name] for socket, name in sensors.items()}
        self.eeprom = eeprom
        self.imu = imu  # what getConnectedIMU() reports: "BNO086", "NONE" without one
        self._imu: tuple[fake.IMU, FakeImu] | None = None  # the running IMU node's samples
        self.plugged = True
        self.held_elsewhere = False  # another process has the device open
        self.device: fake.Device | None = None  # the open connection
        self.boot_config: fake.Device.Config | None = None  # what it last booted with
        self.device_clock_behind_us = 5_000_000  # device clock = host clock - this

    @property
    def available(self) -> bool:
        """Whether depthai would list it as available (plugged in, nobody connected)."""
        return self.plugged and self.device is None and not self.held_elsewhere

    def info(self) -> fake.DeviceInfo:
        """The DeviceInfo depthai lists for the board."""
        state = "X_LINK_UNBOOTED" if self.available else "X_LINK_BOOTED"
        return fake.DeviceInfo._new(
            deviceId=self.device_id,
            name="1.2",  # a USB port path
            state=checked.enum_member("XLinkDeviceState", state),
            _board=self,
        )

    def boot(self, device: fake.Device) -> None:
        """Connect ``device`` (dai.Device's constructor), failing as depthai does (the texts
        as Luxonis issues quote them; the wording varies between depthai versions)."""
        if not self.plugged:
            raise RuntimeError("Cannot find any device with given deviceInfo")
        if not self.available:
            raise RuntimeError("Failed to connect to device, error message: "
                               "X_LINK_DEVICE_ALREADY_IN_USE")  # fmt: skip
        self.device = device
        self.boot_config = device._config

    def release(self, device: fake.Device) -> None:
        """The connection ``device`` was closed."""
        if self.device is device:
            self.device = None

    def unplug(self) -> None:
        """Pull the cable: the connection, its pipelines and their queues close."""
        self.plugged = False
        if self.device is not None:
            self.device._lose()
            self.device = None

    def plug(self) -> None:
        """Plug the cable back in."""
        self.plugged = True

    def camera(self, socket: str) -> fake.Camera:
        """The camera node on ``socket`` in the open device's pipeline."""
        pipelines = self.device._pipelines if self.device else []
        cameras = [p._camera_on(socket) for p in pipelines]
        found = [c for c in cameras if c is not None]
        if not found:
            raise LookupError(f"no camera node on {socket} of {self.device_id}")
        return found[-1]

    def request(self, socket: str) -> CameraRequest:
        """What the backend asked of the camera on ``socket`` (its one output)."""
        camera = self.camera(socket)
        (output,) = camera._outputs
        initial = camera._initial
        return CameraRequest(
            sensor_resolution=camera._sensor_resolution,
            sensor_fps=camera._sensor_fps,
            output_size=output._size,
            frame_type=output._type.name,
            output_fps=output._fps,
            queues=tuple((q._max_size, q._blocking) for q in output._queues),
            frame_sync_mode=initial.frameSyncMode.name,
            trigger=(initial.lowPowerNumFramesBurst, initial.lowPowerNumFramesDiscard),
            initial_exposure=_exposure(initial),
            runtime_exposures=tuple(e for c in camera._controls if (e := _exposure(c))),
        )

    def emit(self, socket: str, image: np.ndarray, stride: int | None = None) -> fake.ImgFrame:
        """The camera on ``socket`` takes a frame (a trigger edge or FSIN pulse arrived).

        ``image`` is BGR (H, W, 3) or grey (H, W); ``stride`` (bytes per row, default the
        width) may exceed the width, as device buffers do. Returns the frame delivered.
        """
        camera = self.camera(socket)
        if not camera._pipeline.isRunning():
            raise RuntimeError(f"the pipeline on {self.device_id} is not running")
        frame = None
        for output in camera._outputs:
            frame = fake.new_imgframe(camera, output, image, stride or image.shape[1])
            for queue in output._queues:
                queue._put(frame)
        if frame is None:
            raise LookupError(f"the camera on {socket} has no output")
        return frame

    def imu_node(self) -> fake.IMU:
        """The IMU node in the open device's pipeline."""
        pipelines = self.device._pipelines if self.device else []
        found = [node for p in pipelines if (node := p._imu()) is not None]
        if not found:
            raise LookupError(f"no IMU node on {self.device_id}")
        return found[-1]

    def imu_request(self) -> ImuRequest:
        """What the backend asked of the IMU node."""
        node = self.imu_node()
        queues = tuple((q._max_size, q._blocking) for q in node.out._queues)
        return ImuRequest(dict(node._sensors), node._threshold, node._max_batch, queues)

    def imu_packets(self, count: int) -> list[fake.IMUPacket]:
        """The IMU's next ``count`` packets (see FakeImu), sampled from when first asked."""
        node = self.imu_node()
        if not node._pipeline.isRunning():
            raise RuntimeError(f"the pipeline on {self.device_id} is not running")
        if self._imu is None or self._imu[0] is not node:
            now_us = time.monotonic_ns() / 1000 - self.device_clock_behind_us
            self._imu = node, FakeImu(node._sensors, now_us)
        return self._imu[1].packets(count)

    def send_imu(self, packets: list[fake.IMUPacket]) -> fake.IMUData:
        """The IMU node sends ``packets`` as one IMUData message to its host queues."""
        node = self.imu_node()
        data = fake.IMUData._new(packets=list(packets))
        for queue in node.out._queues:
            queue._put(data)
        return data


class OakBench:
    """The boards the fake depthai sees, and errors to raise at given stub calls."""

    def __init__(self) -> None:
        self.boards: list[FakeBoard] = []
        self._faults: dict[str, list[BaseException]] = {}

    def add_board(
        self,
        sensors: dict[str, str] | None = None,
        device_id: str = "14442C10D13EABCE00",
        eeprom: tuple[str, str] | None = FFC4P_EEPROM,
        imu: str = "BNO086",
    ) -> FakeBoard:
        """Plug in a board (default: an OAK-FFC-4P R7, IMX378 on CAM_A, OV9282 on CAM_B, and
        its BNO086 IMU)."""
        sensors = sensors or {"CAM_A": "IMX378", "CAM_B": "OV9282"}
        board = FakeBoard(device_id, sensors, eeprom, imu)
        self.boards.append(board)
        return board

    def fail(self, call: str, error: BaseException) -> None:
        """Raise ``error`` at the next call of the stub ``call`` ("Pipeline.stop")."""
        self._faults.setdefault(call, []).append(error)

    def before(self, call: str) -> None:
        """Raise the error injected for ``call``, if any (the fakes call this)."""
        if self._faults.get(call):
            raise self._faults[call].pop(0)


def install(monkeypatch: pytest.MonkeyPatch) -> OakBench:
    """Make ``import depthai`` give the fake for this test; returns its empty bench."""
    bench = OakBench()
    monkeypatch.setitem(sys.modules, "depthai", fake.fake_depthai())
    monkeypatch.setattr(fake, "_bench", bench)
    monkeypatch.setattr(checked, "_fault_hook", bench.before)
    return bench
