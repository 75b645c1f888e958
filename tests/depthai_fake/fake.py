"""Fakes of the depthai classes the oak backend uses, driven by a simulated OAK (a bench).

Each class carries depthai's name and stub path and is held to the stubs (see ``checked``).
Behaviour follows depthai 3.12 where it was checked on the installed wheel (the text of a
closed queue, ``getFrame`` honouring the stride, ``getData`` a view of the buffer, timestamps
at an exposure offset) or reported by Luxonis (the text of a lost device); the rest is the
least the backend needs. The hardware (boards, sensors, frames, unplugging) is
``tests.depthai_fake.bench``; a fake reaches it through its DeviceInfo's ``_board``, or the
installed bench for the static device listings.
"""

from __future__ import annotations

import collections
import datetime
import threading
import time
from typing import Any

import cv2
import numpy as np

from tests.depthai_fake.checked import Fake, FakeModule, check_exception, enum_member

QUEUE_CLOSED = "MessageQueue was closed"  # the installed depthai 3.12, on a closed queue
DEVICE_GONE = "Device already closed or disconnected: io error"  # luxonis/depthai-tutorials#12
DEFAULT_EXPOSURE_US = 10_000  # what a frame reports under auto exposure (a fake's choice)

_bench: Any = None  # set by tests.depthai_fake.bench.install for the length of a test


def installed_bench() -> Any:
    """The bench the fake depthai currently simulates."""
    if _bench is None:
        raise RuntimeError("no bench installed: use tests.depthai_fake.bench.install()")
    return _bench


class XLinkError(RuntimeError):
    """depthai.XLinkError: the XLink connection failed."""


class XLinkReadError(XLinkError):
    """depthai.XLinkReadError."""


class XLinkWriteError(XLinkError):
    """depthai.XLinkWriteError."""


class EepromError(RuntimeError):
    """depthai.EepromError."""


for _exception in (XLinkError, XLinkReadError, XLinkWriteError, EepromError):
    check_exception(_exception, _exception.__name__)


class BoardConfig(Fake, stub="BoardConfig"):
    """The boot-time board configuration; the fake keeps its GPIO map."""

    class GPIO(Fake, stub="BoardConfig.GPIO"):
        """One MyriadX GPIO's boot state."""

        def __init__(self, *args: Any) -> None:
            if args:
                self.direction = args[0]
            if len(args) > 1:
                self.level = args[1]

    class GPIOMap(Fake, stub="BoardConfig.GPIOMap"):
        """GPIO number -> BoardConfig.GPIO."""

        def __init__(self) -> None:
            self._items: dict[int, BoardConfig.GPIO] = {}

        def __setitem__(self, arg0: int, arg1: BoardConfig.GPIO) -> None:
            self._items[arg0] = arg1

        def __getitem__(self, arg0: int) -> BoardConfig.GPIO:
            return self._items[arg0]

        def __contains__(self, arg0: object) -> bool:
            return arg0 in self._items

    def __init__(self) -> None:
        self.gpio = BoardConfig.GPIOMap()


class DeviceInfo(Fake, stub="DeviceInfo"):
    """One entry of a device listing; ``_board`` is the bench board it describes."""

    def getDeviceId(self) -> str:
        return self.deviceId


class EepromData(Fake, stub="EepromData"):
    """The EEPROM fields the backend reads (boardName, boardRev)."""


class CalibrationHandler(Fake, stub="CalibrationHandler"):
    """A device's calibration, holding its EEPROM data."""

    def getEepromData(self) -> EepromData:
        return self._eeprom


class CameraSensorConfig(Fake, stub="CameraSensorConfig"):
    """One sensor mode as a device reports it."""


class CameraFeatures(Fake, stub="CameraFeatures"):
    """One connected camera: socket, sensor name, modes."""


class Device(Fake, stub="Device"):
    """An open connection to a bench board."""

    class Config(Fake, stub="Device.Config"):
        """The boot configuration (board GPIOs)."""

        def __init__(self) -> None:
            self.board = BoardConfig()

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        given = [*args, *kwargs.values()]
        info = next((v for v in given if isinstance(v, DeviceInfo)), None)
        if info is None:
            raise NotImplementedError("the fake opens a device by its DeviceInfo only")
        self._board = info._board
        self._config = next((v for v in given if isinstance(v, Device.Config)), Device.Config())
        self._closed = False
        self._pipelines: list[Pipeline] = []
        self._board.boot(self)  # raises what depthai raises when the device cannot be opened

    @staticmethod
    def getAllAvailableDevices() -> list[DeviceInfo]:
        return [board.info() for board in installed_bench().boards if board.available]

    @staticmethod
    def getAllConnectedDevices() -> list[DeviceInfo]:
        return [board.info() for board in installed_bench().boards if board.plugged]

    def getCameraSensorNames(self) -> dict:
        self._check_open()
        return {_socket(s): sensor.name for s, sensor in self._board.sensors.items()}

    def getConnectedCameraFeatures(self) -> list[CameraFeatures]:
        self._check_open()
        return [
            CameraFeatures._new(
                socket=_socket(socket),
                sensorName=sensor.name,
                configs=[
                    CameraSensorConfig._new(width=w, height=h, minFps=low, maxFps=high)
                    for w, h, low, high in sensor.modes
                ],
            )
            for socket, sensor in self._board.sensors.items()
        ]

    def getConnectedIMU(self) -> str:
        self._check_open()
        return self._board.imu

    def readCalibration2(self) -> CalibrationHandler:
        self._check_open()
        if self._board.eeprom is None:  # "Throws: std::runtime_error if no calibration is flashed"
            raise RuntimeError("No calibration flashed on the device")
        name, revision = self._board.eeprom
        return CalibrationHandler._new(_eeprom=EepromData._new(boardName=name, boardRev=revision))

    def isClosed(self) -> bool:
        return self._closed

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._board.release(self)

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(DEVICE_GONE)

    def _lose(self) -> None:
        """The board went away: depthai closes the connection and every queue."""
        self._closed = True
        for pipeline in self._pipelines:
            pipeline._halt()


class CameraControl(Fake, stub="CameraControl"):
    """A camera control message; the fields it sets are the stub's attributes."""

    def __init__(self) -> None:
        self.frameSyncMode = enum_member("CameraControl.FrameSyncMode", "AUTO")
        self.lowPowerNumFramesBurst = 0
        self.lowPowerNumFramesDiscard = 0
        self.expManual: CameraControl.ManualExposureParams | None = None

    class ManualExposureParams(Fake, stub="CameraControl.ManualExposureParams"):
        """Manual exposure time and ISO."""

    def setFrameSyncMode(self, mode: Any) -> CameraControl:
        self.frameSyncMode = mode
        return self

    def setExternalTrigger(self, numFramesBurst: int, numFramesDiscard: int) -> CameraControl:
        self.lowPowerNumFramesBurst = numFramesBurst
        self.lowPowerNumFramesDiscard = numFramesDiscard
        return self

    def setManualExposure(self, *args: Any, **kwargs: Any) -> CameraControl:
        exposure, iso = [*args, *kwargs.values()]
        if isinstance(exposure, datetime.timedelta):
            exposure = round(exposure.total_seconds() * 1e6)
        self.expManual = CameraControl.ManualExposureParams._new(
            exposureTimeUs=exposure, sensitivityIso=iso
        )
        return self


class MessageQueue(Fake, stub="MessageQueue"):
    """A bounded host queue of messages (a non-blocking one drops its oldest when full)."""

    class QueueException(Exception):
        """depthai's MessageQueue.QueueException (an Exception, not a RuntimeError)."""

    def __init__(self, name: str = "", maxSize: int = 16, blocking: bool = True) -> None:
        self._items: collections.deque = collections.deque()
        self._max_size = maxSize
        self._blocking = blocking
        self._closed = False
        self._changed = threading.Condition()

    def get(self, timeout: datetime.timedelta | float | None = None) -> Any:
        if isinstance(timeout, datetime.timedelta):
            timeout = timeout.total_seconds()
        with self._changed:
            self._changed.wait_for(lambda: self._items or self._closed, timeout)
            if self._closed:
                raise MessageQueue.QueueException(QUEUE_CLOSED)
            return self._items.popleft() if self._items else None

    def send(self, msg: Any, timeout: datetime.timedelta | None = None) -> None:
        if self._closed:
            raise MessageQueue.QueueException(QUEUE_CLOSED)
        self._put(msg)

    def isClosed(self) -> bool:
        return self._closed

    def _put(self, message: Any) -> None:
        with self._changed:
            if self._closed:
                return
            if len(self._items) >= self._max_size and not self._blocking:
                self._items.popleft()
            self._items.append(message)
            self._changed.notify_all()

    def _close(self) -> None:
        with self._changed:
            self._closed = True
            self._changed.notify_all()


class InputQueue(Fake, stub="InputQueue"):
    """A host-to-device queue; messages sent reach ``_deliver`` (the camera node)."""

    def send(self, msg: Any) -> None:
        if self._closed:
            raise MessageQueue.QueueException(QUEUE_CLOSED)
        self._deliver(msg)

    def _close(self) -> None:
        self._closed = True


class Node(Fake, stub="Node"):
    """Holds the fakes of depthai.Node.Input and depthai.Node.Output."""

    class Input(Fake, stub="Node.Input"):
        """A node input; its host queue feeds the node."""

        def createInputQueue(self, maxSize: int = 16, blocking: bool = False) -> InputQueue:
            queue = InputQueue._new(_closed=False, _deliver=self._deliver)
            self._queues.append(queue)
            return queue

    class Output(Fake, stub="Node.Output"):
        """A camera output: its size, frame type and fps; frames go to its host queues."""

        def createOutputQueue(self, maxSize: int = 16, blocking: bool = False) -> MessageQueue:
            queue = MessageQueue("", maxSize, blocking)
            self._queues.append(queue)
            return queue


class Camera(Fake, stub="node.Camera"):
    """A camera node; what it was built and asked for is kept for the bench and the tests."""

    @classmethod
    def _create(cls, pipeline: Pipeline) -> Camera:
        camera = cls._new(
            _pipeline=pipeline, _socket=None, _sensor_resolution=None, _sensor_fps=None,
            _initial=CameraControl(), _controls=[], _outputs=[], _sequence=0,
        )  # fmt: skip
        camera._input = Node.Input._new(_queues=[], _deliver=camera._controls.append)
        return camera

    def build(
        self,
        boardSocket: Any = None,
        sensorResolution: tuple[int, int] | None = None,
        sensorFps: float | None = None,
    ) -> Camera:
        self._socket = boardSocket
        self._sensor_resolution = sensorResolution
        self._sensor_fps = sensorFps
        return self

    @property
    def initialControl(self) -> CameraControl:
        return self._initial

    @property
    def inputControl(self) -> Node.Input:
        return self._input

    def requestOutput(
        self, size: tuple[int, int], type: Any = None, resizeMode: Any = None, fps: Any = None,
        **undistortion: Any,
    ) -> Node.Output:  # fmt: skip
        output = Node.Output._new(_size=tuple(size), _type=type, _fps=fps, _queues=[])
        self._outputs.append(output)
        return output

    def _all_queues(self) -> list[Any]:
        return [*self._input._queues, *(q for o in self._outputs for q in o._queues)]

    def _control(self) -> CameraControl:
        """The latest control with a manual exposure (runtime over initial), else initial."""
        exposed = [c for c in self._controls if c.expManual is not None]
        return exposed[-1] if exposed else self._initial


class IMU(Fake, stub="node.IMU"):
    """An IMU node: the sensors, rates and batching asked for; its messages go to ``out``."""

    @classmethod
    def _create(cls, pipeline: Pipeline) -> IMU:
        return cls._new(
            _pipeline=pipeline, _sensors={}, _threshold=1, _max_batch=5,
            _out=Node.Output._new(_queues=[]),
        )  # fmt: skip

    def enableIMUSensor(self, *args: Any, **kwargs: Any) -> None:
        given = [*args, *kwargs.values()]
        if len(given) != 2:
            raise NotImplementedError("the fake enables sensors with a report rate only")
        sensors, rate = given
        if isinstance(sensors, list):  # depthai: a list replaces, one sensor is added
            self._sensors.clear()
        for sensor in sensors if isinstance(sensors, list) else [sensors]:
            self._sensors[sensor.name] = rate

    def setBatchReportThreshold(self, batchReportThreshold: int) -> None:
        self._threshold = batchReportThreshold

    def setMaxBatchReports(self, maxBatchReports: int) -> None:
        self._max_batch = maxBatchReports

    @property
    def out(self) -> Node.Output:
        return self._out

    def _all_queues(self) -> list[Any]:
        return list(self._out._queues)


class IMUReport(Fake, stub="IMUReport"):
    """One sample of one IMU sensor: sequence number, device stamp (x, y, z: subclasses)."""

    def getSequenceNum(self) -> int:
        return self.sequence

    def getTimestampDevice(self) -> datetime.timedelta:
        return self._device_time


class IMUReportGyroscope(IMUReport, stub="IMUReportGyroscope"):
    """A gyroscope sample, rad/s."""


class IMUReportAccelerometer(IMUReport, stub="IMUReportAccelerometer"):
    """An accelerometer sample, m/s^2."""


class IMUPacket(Fake, stub="IMUPacket"):
    """The latest report of each sensor (``gyroscope``, ``acceleroMeter``)."""


class IMUData(Fake, stub="IMUData"):
    """One IMU message: its ``packets``."""


class ImgFrame(Fake, stub="ImgFrame"):
    """A frame the bench produced: a strided buffer and its metadata, read like depthai's."""

    def getType(self) -> Any:
        return self._type

    def getWidth(self) -> int:
        return self._width

    def getHeight(self) -> int:
        return self._height

    def getStride(self) -> int:
        return self._stride

    def getData(self) -> np.ndarray:
        return self._data  # depthai returns a view of the message's buffer, not a copy

    def getFrame(self) -> np.ndarray:
        rows = self._height * 3 // 2 if self._type.name == "NV12" else self._height
        strided = self._data[: rows * self._stride].reshape(rows, self._stride)
        return strided[:, : self._width].copy()  # depthai 3.12 honours the stride (checked)

    def getCvFrame(self) -> np.ndarray:
        if self._type.name == "NV12":
            return cv2.cvtColor(self.getFrame(), cv2.COLOR_YUV2BGR_NV12)
        return self.getFrame()

    def getSequenceNum(self) -> int:
        return self._sequence

    def getExposureTime(self) -> datetime.timedelta:
        return datetime.timedelta(microseconds=self._exposure_us)

    def getSensitivity(self) -> int:
        return self._iso

    def getFsync(self) -> Any:
        return self._fsync

    def getTimestamp(self, offset: Any = None) -> datetime.timedelta:
        return self._at(self._host_end, offset)

    def getTimestampDevice(self, offset: Any = None) -> datetime.timedelta:
        return self._at(self._device_end, offset)

    def _at(self, end: datetime.timedelta, offset: Any) -> datetime.timedelta:
        """depthai stamps the end of exposure; START and MIDDLE step back from it."""
        back = {None: 0.0, "END": 0.0, "MIDDLE": 0.5, "START": 1.0}[offset and offset.name]
        return end - datetime.timedelta(microseconds=back * self._exposure_us)


class Pipeline(Fake, stub="Pipeline"):
    """A pipeline on one device: camera nodes, started and stopped as a whole."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        devices = [v for v in [*args, *kwargs.values()] if isinstance(v, Device)]
        if not devices:
            raise NotImplementedError("the fake builds a pipeline on a given device only")
        self._device = devices[0]
        self._nodes: list[Camera | IMU] = []
        self._running = False
        self._device._pipelines.append(self)

    def create(self, arg0: type, *args: Any, **kwargs: Any) -> Any:
        if arg0 not in (Camera, IMU):
            raise NotImplementedError(f"the fake creates node.Camera and node.IMU only, not {arg0}")
        node = arg0._create(self)
        self._nodes.append(node)
        return node

    def remove(self, node: Any) -> None:
        self._nodes.remove(node)

    def start(self) -> None:
        self._device._check_open()
        board = self._device._board
        for node in self._nodes:
            if isinstance(node, IMU):
                continue
            if node._socket is None or node._socket.name not in board.sensors:
                raise RuntimeError(f"Camera not detected on socket: {node._socket}")
        self._running = True

    def stop(self) -> None:
        self._halt()

    def isRunning(self) -> bool:
        return self._running

    def _halt(self) -> None:
        self._running = False
        for node in self._nodes:
            for queue in node._all_queues():
                queue._close()

    def _camera_on(self, socket: str) -> Camera | None:
        cameras = [n for n in self._nodes if isinstance(n, Camera)]
        return next((n for n in cameras if n._socket and n._socket.name == socket), None)

    def _imu(self) -> IMU | None:
        return next((n for n in reversed(self._nodes) if isinstance(n, IMU)), None)


def _socket(name: str) -> Any:
    return enum_member("CameraBoardSocket", name)


def new_imgframe(camera: Camera, output: Node.Output, image: np.ndarray, stride: int) -> ImgFrame:
    """The frame a camera node would deliver on ``output``: ``image`` (BGR or grey) packed
    as the output's type (GRAY8, or NV12 with grey chroma for a grey image) with rows
    ``stride`` bytes apart, stamped now at the end of the exposure the controls set."""
    height, width = image.shape[:2]
    if (width, height) != output._size:
        raise ValueError(f"image {width}x{height} but the output is {output._size}")
    if output._type.name == "GRAY8":
        planes = image
    elif image.ndim == 2:
        planes = np.vstack([image, np.full((height // 2, width), 128, np.uint8)])
    else:
        i420 = cv2.cvtColor(image, cv2.COLOR_BGR2YUV_I420)
        chroma = i420[height:].reshape(2, -1)  # U then V, (H/2 * W/2) each
        nv12_chroma = np.stack([chroma[0], chroma[1]], axis=1).reshape(height // 2, width)
        planes = np.vstack([i420[:height], nv12_chroma])
    buffer = np.zeros((planes.shape[0], stride), np.uint8)
    buffer[:, :width] = planes
    control = camera._control()
    exposure_us = control.expManual.exposureTimeUs if control.expManual else DEFAULT_EXPOSURE_US
    iso = control.expManual.sensitivityIso if control.expManual else 100
    fsync = {"INPUT": "INPUT", "OUTPUT": "OUTPUT"}.get(camera._initial.frameSyncMode.name, "NONE")
    host_end = datetime.timedelta(microseconds=time.monotonic_ns() // 1000)
    board = camera._pipeline._device._board
    camera._sequence += 1
    return ImgFrame._new(
        _type=output._type, _width=width, _height=height, _stride=stride,
        _data=buffer.reshape(-1), _sequence=camera._sequence, _exposure_us=exposure_us,
        _iso=iso, _fsync=enum_member("ImgFrame.Fsync", fsync), _host_end=host_end,
        _device_end=host_end - datetime.timedelta(microseconds=board.device_clock_behind_us),
    )  # fmt: skip


def fake_depthai() -> FakeModule:
    """A fresh ``depthai`` module of the fakes (enums come from the stubs on demand)."""
    node = FakeModule("depthai.node", "node", {"Camera": Camera, "IMU": IMU})
    fakes: dict[str, object] = {
        cls.__name__: cls
        for cls in (
            BoardConfig, CalibrationHandler, CameraControl, CameraFeatures, CameraSensorConfig,
            Device, DeviceInfo, EepromData, EepromError, IMUData, IMUPacket, IMUReport,
            IMUReportAccelerometer, IMUReportGyroscope, ImgFrame, InputQueue, MessageQueue,
            Node, Pipeline, XLinkError, XLinkReadError, XLinkWriteError,
        )
    }  # fmt: skip
    return FakeModule("depthai", "", {**fakes, "node": node})
