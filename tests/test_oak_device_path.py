"""The OAK device path (DepthaiDevice, DepthaiCameraBackend) run on a fake depthai.

The fake (``tests/depthai_fake``) holds every class, call, keyword and enum member to the
stubs of the installed depthai wheel, parsed at test time; a call the stubs refuse fails
with the stub's name. The tests drive open / configure / start / frames / stop / close, a
camera that disappears and comes back, and errors depthai raises; the last ones apply known
broken depthai calls to a copy of the backend and check that the fake refuses each one.
"""

from __future__ import annotations

import datetime
import importlib
import re
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from rig.backends.base import (
    CameraError,
    CameraNotFoundError,
    ConfigurationRefusedError,
    DisconnectedError,
    Frame,
    ShutterType,
)
from rig.backends.oak.camera import DepthaiCameraBackend
from rig.backends.oak.device import DepthaiDevice
from tests.depthai_fake import OakBench, install, stub_surface
from tests.depthai_fake.checked import Fake
from tests.depthai_fake.fake import QUEUE_CLOSED, XLinkWriteError, fake_depthai
from tests.test_depthai_backend import GS_SNAPSHOT, RS_CONTINUOUS, bring_up

real_dai = pytest.importorskip("depthai")

FSIN_SPLIT_GPIO = 38  # FSIN_MODE_SELECT on an OAK-FFC-4P from R6


@pytest.fixture
def bench(monkeypatch: pytest.MonkeyPatch) -> OakBench:
    """The fake depthai installed as ``depthai``, with no board plugged in yet."""
    return install(monkeypatch)


def _rs_image() -> np.ndarray:
    """A smooth BGR test card (NV12's half-resolution chroma keeps it nearly intact)."""
    rows = np.linspace(0, 255, 1080, dtype=np.uint8)[:, None]
    columns = np.linspace(0, 255, 1920, dtype=np.uint8)[None, :]
    return np.dstack(np.broadcast_arrays(rows, columns, np.full((1080, 1920), 90, np.uint8)))


def _gs_image(width: int = 1280, height: int = 800) -> np.ndarray:
    return np.random.default_rng(7).integers(0, 256, (height, width), dtype=np.uint8)


def _cameras(
    camera_class: type[DepthaiCameraBackend] = DepthaiCameraBackend,
    device_class: type[DepthaiDevice] = DepthaiDevice,
) -> tuple[DepthaiCameraBackend, DepthaiCameraBackend]:
    """The lab pair on one OAK-FFC-4P R7: IMX378 on CAM_A, OV9282 on CAM_B."""
    device = device_class(ffc4p_board_revision=7)
    return camera_class("CAM_A", "IMX378", device), camera_class("CAM_B", "OV9282", device)


def _capture(
    bench: OakBench,
    camera_class: type[DepthaiCameraBackend] = DepthaiCameraBackend,
    device_class: type[DepthaiDevice] = DepthaiDevice,
) -> tuple[Frame | None, Frame | None]:
    """The device path end to end: open, configure, start, a frame each, stop, close."""
    board = bench.add_board()
    rs, gs = _cameras(camera_class, device_class)
    try:
        bring_up(rs, gs)
        board.emit("CAM_A", _rs_image())
        board.emit("CAM_B", _gs_image())
        frames = rs.get_frame(1.0), gs.get_frame(1.0)
        rs.stop()
        gs.stop()
    finally:
        rs.close()
        gs.close()
    return frames


# --- the stubs and the fake's checks --------------------------------------------------------


def test_the_stubs_of_the_installed_wheel_are_parsed() -> None:
    surface = stub_surface()
    assert surface.version == real_dai.__version__
    builds = [s.text for s in surface.classes["node.Camera"].methods["build"]]
    assert len(builds) == 3 and "sensorFps: Optional[float] = None" in builds[0]
    # The stub keeps one def; its docstring (pybind's own) has the offset overload too.
    stamps = surface.classes["ImgFrame"].methods["getTimestampDevice"]
    assert any("offset: depthai.CameraExposureOffset" in s.text for s in stamps)
    assert surface.classes["node.Camera"].methods["__init__"] == []  # no constructor
    assert {"CAM_A", "CAM_B", "CAM_C", "CAM_D"} <= set(surface.classes["CameraBoardSocket"].members)
    assert "QueueException" in surface.classes["MessageQueue"].attributes
    assert surface.classes["XLinkReadError"].bases == ("XLinkError",)
    assert [c.key for c in surface.mro("Node.Input")] == ["Node.Input", "MessageQueue"]


CallOnDepthai = Callable[[types.ModuleType], object]
_ONE_MS = datetime.timedelta(milliseconds=1)
_AGREEMENT: dict[str, CallOnDepthai] = {
    "setManualExposure(int, int)": lambda d: d.CameraControl().setManualExposure(2000, 200),
    "setManualExposure(float = timedelta s)": lambda d: d.CameraControl().setManualExposure(
        2000.0, 200
    ),
    "setManualExposure(str)": lambda d: d.CameraControl().setManualExposure("2000", 200),
    "setExternalTrigger(keywords)": lambda d: d.CameraControl().setExternalTrigger(
        numFramesBurst=2, numFramesDiscard=1
    ),
    "setExternalTrigger(one argument)": lambda d: d.CameraControl().setExternalTrigger(2),
    "setExternalTrigger(wrong keywords)": lambda d: d.CameraControl().setExternalTrigger(
        burst=2, discard=1
    ),
    "setExternalTrigger(float)": lambda d: d.CameraControl().setExternalTrigger(2.0, 1),
    "setFrameSyncMode(enum)": lambda d: d.CameraControl().setFrameSyncMode(
        d.CameraControl.FrameSyncMode.INPUT
    ),
    "setFrameSyncMode(str)": lambda d: d.CameraControl().setFrameSyncMode("INPUT"),
    "setFrameSyncMode(another enum)": lambda d: d.CameraControl().setFrameSyncMode(
        d.CameraBoardSocket.CAM_A
    ),
    "MessageQueue(keywords)": lambda d: d.MessageQueue(name="q", maxSize=4, blocking=False),
    "MessageQueue(max_size=)": lambda d: d.MessageQueue(max_size=4),
    "get(timedelta)": lambda d: d.MessageQueue("q", 4, False).get(_ONE_MS),
    "get(float)": lambda d: d.MessageQueue("q", 4, False).get(0.001),
    "get(int)": lambda d: d.MessageQueue("q", 4, False).get(1),
    "get(timeout=)": lambda d: d.MessageQueue("q", 4, False).get(timeout=_ONE_MS),
    "send(CameraControl)": lambda d: d.MessageQueue("q", 4, False).send(d.CameraControl()),
    "send(str)": lambda d: d.MessageQueue("q", 4, False).send("control"),
    "GPIO(direction, level)": lambda d: d.BoardConfig.GPIO(
        d.BoardConfig.GPIO.Direction.OUTPUT, d.BoardConfig.GPIO.Level.LOW
    ),
    "GPIO(arg0=)": lambda d: d.BoardConfig.GPIO(arg0=d.BoardConfig.GPIO.Direction.OUTPUT),
    "gpio[int] = GPIO": lambda d: d.Device.Config().board.gpio.__setitem__(
        38, d.BoardConfig.GPIO(d.BoardConfig.GPIO.Direction.OUTPUT)
    ),
    "gpio[str] = GPIO": lambda d: d.Device.Config().board.gpio.__setitem__(
        "38", d.BoardConfig.GPIO()
    ),
    "node.Camera()": lambda d: d.node.Camera(),
    "Pipeline(device=, bogus=)": lambda d: d.Pipeline(device=None, bogus=1),
}


@pytest.mark.parametrize("call", list(_AGREEMENT.values()), ids=list(_AGREEMENT))
def test_the_fake_accepts_and_refuses_what_the_wheel_does(call: CallOnDepthai) -> None:
    """Calls that need no device, run on the real depthai and on the fake: same outcome."""

    def refused(depthai: types.ModuleType) -> bool:
        try:
            call(depthai)
        except TypeError:
            return True
        return False

    assert refused(fake_depthai()) == refused(real_dai)


@pytest.mark.parametrize(
    ("read", "message"),
    [
        (lambda d: d.CameraBoardSocket.CAM_Z, "depthai.CameraBoardSocket has no attribute 'CAM_Z'"),
        (lambda d: d.ImgFrame.Type.GREY8, "depthai.ImgFrame.Type has no attribute 'GREY8'"),
        (lambda d: d.node.Kamera, "depthai.node has no attribute 'Kamera'"),
        (lambda d: d.Clock, "depthai.Clock is in the depthai .* stubs but the fake does not"),
        (lambda d: d.CameraControl().setFrameSyncModes, "depthai.CameraControl has no attr"),
    ],
)  # fmt: skip
def test_reading_what_the_stubs_lack_names_the_stub(read: CallOnDepthai, message: str) -> None:
    with pytest.raises(AttributeError, match=message):
        read(fake_depthai())


def test_a_fake_class_must_match_the_stubs() -> None:
    with pytest.raises(TypeError, match=r"depthai.ImgFrame.getStrides is a method but .* no such"):

        class _Invented(Fake, stub="ImgFrame"):
            def getStrides(self) -> int:
                return 0

    with pytest.raises(TypeError, match=r"node.Camera.initialControl is a method .* attribute"):

        class _WrongKind(Fake, stub="node.Camera"):
            def initialControl(self) -> None:
                return None


# --- open ------------------------------------------------------------------------------------


def test_open_boots_the_board_with_the_fsin_nets_split(bench: OakBench) -> None:
    board = bench.add_board()
    rs, gs = _cameras()
    info = rs.open()
    assert (info.name, info.shutter, info.width, info.height) == (
        "IMX378", ShutterType.ROLLING, 1920, 1080,
    )  # fmt: skip
    assert gs.open().shutter is ShutterType.GLOBAL
    assert (rs.device.board_name, rs.device.board_revision) == ("DD2090", 7)
    assert board.boot_config is not None
    gpio = board.boot_config.board.gpio[FSIN_SPLIT_GPIO]
    assert (gpio.direction.name, gpio.level.name) == ("OUTPUT", "LOW")  # FSIN_MODE_SELECT low
    assert not board.available  # held by this process
    rs.close()
    assert not board.available  # the GS still uses it
    gs.close()
    assert board.available


def test_open_without_a_device_lists_what_depthai_sees(bench: OakBench) -> None:
    rs, _ = _cameras()
    with pytest.raises(CameraNotFoundError, match=r"any OAK device not available; .* none"):
        rs.open()
    board = bench.add_board()
    board.held_elsewhere = True
    with pytest.raises(CameraNotFoundError, match=rf"found: {board.device_id} \(X_LINK_BOOTED\)"):
        rs.open()


def test_open_refuses_a_wrong_sensor_and_releases_the_board(bench: OakBench) -> None:
    board = bench.add_board({"CAM_A": "IMX378", "CAM_B": "AR0234"})
    _, gs = _cameras()
    with pytest.raises(CameraNotFoundError, match=r"expected OV9282 on CAM_B, found AR0234"):
        gs.open()
    assert board.available


def test_open_refuses_a_board_revision_the_eeprom_contradicts(bench: OakBench) -> None:
    board = bench.add_board(eeprom=("DD2090", "R5M1E5"))
    rs, _ = _cameras()
    with pytest.raises(ConfigurationRefusedError, match=r"reports board DD2090 rev 5"):
        rs.open()
    assert board.available


def test_an_unflashed_eeprom_is_a_warning(bench: OakBench) -> None:
    bench.add_board(eeprom=None)
    rs, _ = _cameras()
    rs.open()
    assert any("could not be checked" in w for w in rs.device.warnings)
    rs.close()


# --- configure, start, frames, stop, close -----------------------------------------------------


def test_configure_builds_what_the_plans_ask_for(bench: OakBench) -> None:
    board = bench.add_board()
    rs, gs = _cameras()
    bring_up(rs, gs)
    rs_request, gs_request = board.request("CAM_A"), board.request("CAM_B")
    assert rs_request.sensor_resolution == rs_request.output_size == (1920, 1080)
    assert (rs_request.sensor_fps, rs_request.output_fps) == (30.0, 30.0)
    assert (rs_request.frame_type, rs_request.frame_sync_mode) == ("NV12", "INPUT")
    assert rs_request.trigger == (0, 0)  # continuous sync: no snapshot trigger
    assert gs_request.output_size == (1280, 800)
    assert (gs_request.sensor_fps, gs_request.output_fps) == (120.0, None)  # mode maximum
    assert gs_request.frame_type == "GRAY8"  # a mono sensor: its luma, no NV12 conversion
    assert (gs_request.frame_sync_mode, gs_request.trigger) == ("INPUT", (2, 1))
    for request, exposure in ((rs_request, (5000, 400)), (gs_request, (2000, 200))):
        assert request.queues == ((8, False),)
        assert request.initial_exposure == exposure
        assert request.runtime_exposures == (exposure,)  # sent again after start
    rs.close()
    gs.close()


def test_exposure_and_gain_change_live_through_the_control_queue(bench: OakBench) -> None:
    board = bench.add_board()
    rs, gs = _cameras()
    bring_up(rs, gs)
    gs.set_controls(1500.4, 400.0)
    assert board.request("CAM_B").runtime_exposures == ((2000, 200), (1500, 400))
    board.emit("CAM_B", _gs_image())
    assert gs.get_frame(1.0).exposure_us == 1500  # the frame carries the new exposure
    with pytest.raises(ConfigurationRefusedError, match="iso_gain 50000 is out of range"):
        gs.set_controls(1500.0, 5e4)  # out of the sensor's ISO range: nothing is sent
    assert len(board.request("CAM_B").runtime_exposures) == 2
    rs.close()
    gs.close()


def test_frames_flow_from_both_cameras(bench: OakBench) -> None:
    rs_frame, gs_frame = _capture(bench)
    assert rs_frame is not None and gs_frame is not None
    assert rs_frame.image.shape == (1080, 1920, 3)
    error = np.abs(rs_frame.image.astype(int) - _rs_image().astype(int))
    assert error.mean() < 2  # NV12 to BGR: only chroma subsampling lost
    assert np.array_equal(gs_frame.image, _gs_image())
    assert (rs_frame.sequence, gs_frame.sequence) == (1, 1)
    assert rs_frame.exposure_us == 5000 and gs_frame.exposure_us == 2000
    assert rs_frame.extra["fsync"] == gs_frame.extra["fsync"] == "INPUT"
    assert gs_frame.extra["frames_discarded_per_trigger"] == 1
    assert rs_frame.extra["device_to_host_offset_ns"] == 5_000_000_000
    assert rs_frame.timestamp_reference == "exposure_start"
    assert abs(rs_frame.host_time_ns + 5_000_000 - time.monotonic_ns()) < 10**9
    assert bench.boards[0].available  # closed


def test_a_mono_frame_is_a_view_read_with_its_stride(bench: OakBench) -> None:
    """A device buffer padded to 1344 bytes a row gives the exact 1280-wide image."""
    board = bench.add_board()
    rs, gs = _cameras()
    bring_up(rs, gs)
    image = _gs_image()
    sent = board.emit("CAM_B", image, stride=1344)
    frame = gs.get_frame(1.0)
    assert frame is not None and np.array_equal(frame.image, image)
    assert np.shares_memory(frame.image, sent.getData())  # not copied
    by_width = sent.getData()[: 1280 * 800].reshape(800, 1280)
    assert not np.array_equal(by_width, image)  # what reading by the width would give
    rs.close()
    gs.close()


def test_stop_waits_for_both_cameras_and_a_restart_needs_a_reopen(bench: OakBench) -> None:
    board = bench.add_board()
    rs, gs = _cameras()
    bring_up(rs, gs)
    rs.stop()
    assert rs.device.running  # the GS still streams
    board.emit("CAM_B", _gs_image())
    assert gs.get_frame(1.0) is not None
    gs.stop()
    assert not rs.device.running
    with pytest.raises(CameraError, match=r"start\(\) before get_frame"):
        gs.get_frame(0.01)
    with pytest.raises(ConfigurationRefusedError, match=r"close\(\) and open\(\) the cameras"):
        rs.start()
    rs.close()
    gs.close()
    assert board.available


def test_a_camera_missing_at_start_is_not_found(bench: OakBench) -> None:
    board = bench.add_board()
    rs, gs = _cameras()
    rs.open()
    gs.open()
    rs.configure(RS_CONTINUOUS)
    gs.configure(GS_SNAPSHOT)
    del board.sensors["CAM_B"]  # its flex cable came loose
    with pytest.raises(CameraNotFoundError, match=r"starting the pipeline: Camera not detected"):
        rs.start()
    rs.close()
    gs.close()


# --- a camera that disappears, and comes back ------------------------------------------------


def test_an_unplugged_device_is_disconnected_and_can_be_reopened(bench: OakBench) -> None:
    board = bench.add_board()
    rs, gs = _cameras()
    bring_up(rs, gs)
    board.emit("CAM_A", _rs_image())
    assert rs.get_frame(1.0) is not None
    board.unplug()
    for camera in (rs, gs):
        with pytest.raises(DisconnectedError, match=rf"reading CAM_.: .*\({QUEUE_CLOSED}\)"):
            camera.get_frame(0.05)
        camera.stop()  # nothing left to stop: no error
        camera.close()
    with pytest.raises(CameraNotFoundError, match="not available"):
        rs.open()  # still unplugged
    board.plug()
    bring_up(rs, gs)
    board.emit("CAM_A", _rs_image())
    board.emit("CAM_B", _gs_image())
    rs_frame, gs_frame = rs.get_frame(1.0), gs.get_frame(1.0)
    assert rs_frame is not None and gs_frame is not None
    assert (rs_frame.sequence, gs_frame.sequence) == (1, 1)  # a new pipeline
    rs.close()
    gs.close()
    assert board.available


def test_a_closed_control_queue_is_a_disconnect(bench: OakBench) -> None:
    bench.add_board()
    rs, gs = _cameras()
    rs.open()
    gs.open()
    rs.configure(RS_CONTINUOUS)
    gs.configure(GS_SNAPSHOT)
    queue_exception = sys.modules["depthai"].MessageQueue.QueueException
    bench.fail("InputQueue.send", queue_exception(QUEUE_CLOSED))
    with pytest.raises(DisconnectedError, match=rf"controlling CAM_A: .*\({QUEUE_CLOSED}\)"):
        rs.start()
    rs.close()
    gs.close()


def test_a_failing_pipeline_stop_is_a_disconnect_and_close_still_releases(
    bench: OakBench,
) -> None:
    board = bench.add_board()
    rs, gs = _cameras()
    bring_up(rs, gs)
    lost = "Couldn't write data to stream: '__pipeline' (X_LINK_COMMUNICATION_NOT_OPEN)"
    bench.fail("Pipeline.stop", XLinkWriteError(lost))
    rs.stop()
    with pytest.raises(DisconnectedError, match=r"stopping the pipeline: device connection lost"):
        gs.stop()
    bench.fail("Pipeline.stop", XLinkWriteError(lost))  # close() tries again, in vain
    rs.close()
    gs.close()
    assert board.available  # the connection was closed although the pipeline did not stop


# --- the fake refuses broken depthai calls ----------------------------------------------------


def _broken_copy(module_name: str, correct: str, broken: str) -> types.ModuleType:
    """A copy of a backend module with one depthai call replaced by a broken one."""
    module = importlib.import_module(f"rig.backends.oak.{module_name}")
    path = Path(module.__file__ or "")
    source = path.read_text()
    assert source.count(correct) == 1, f"{correct!r} is no longer in {path}: update the test"
    copy = types.ModuleType(f"{module.__name__}_broken")
    sys.modules[copy.__name__] = copy  # while it runs: dataclasses look their module up
    try:
        exec(compile(source.replace(correct, broken), str(path), "exec"), copy.__dict__)
    finally:
        del sys.modules[copy.__name__]
    return copy


@pytest.mark.parametrize(
    ("module_name", "correct", "broken", "stub"),
    [
        pytest.param("camera", "sensorFps=plan.sensor_fps", "sensorFPS=plan.sensor_fps",
                     "depthai.node.Camera.build", id="build(sensorFPS=)"),
        pytest.param("camera", "createOutputQueue(maxSize=", "createOutputQueue(max_size=",
                     "depthai.Node.Output.createOutputQueue", id="createOutputQueue(max_size=)"),
        pytest.param("camera", "node.inputControl.createInputQueue()",
                     "node.inputControls.createQueue()",
                     "depthai.node.Camera has no attribute 'inputControls'", id="inputControls"),
        pytest.param("device", "dai.Pipeline(self._device)",
                     "dai.Pipeline(device=self._device, bogus=1)", "depthai.Pipeline.__init__",
                     id="Pipeline(device=, bogus=)"),
    ],
)  # fmt: skip
def test_a_broken_depthai_call_fails_naming_its_stub(
    bench: OakBench, module_name: str, correct: str, broken: str, stub: str
) -> None:
    copy = _broken_copy(module_name, correct, broken)
    classes = {"camera_class": copy.DepthaiCameraBackend} if module_name == "camera" else {}
    if module_name == "device":
        classes = {"device_class": copy.DepthaiDevice}
    with pytest.raises((TypeError, AttributeError), match=re.escape(stub)):
        _capture(bench, **classes)
    assert bench.boards[0].available  # the failed bring-up still closed the device
