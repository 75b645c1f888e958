"""Tests of the depthai backend: pure parts run against the installed depthai; hardware tests
run only with ``--hardware``. The device path on a fake depthai held to the wheel's stubs is
``tests/test_oak_device_path.py``."""

from __future__ import annotations

import datetime
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import rig.backends.oak
from calibration.timing_model import ReadoutDirection
from rig.backends.base import (
    CameraConfig,
    CameraError,
    CameraNotFoundError,
    ConfigurationRefusedError,
    DisconnectedError,
    NoFramesError,
    ShutterType,
    TriggerMode,
)
from rig.backends.oak.camera import DepthaiCameraBackend
from rig.backends.oak.depthai_api import DEPTHAI_ATTRIBUTES_USED
from rig.backends.oak.device import FSYNC_WAKE_S, DepthaiDevice
from rig.backends.oak.errors import map_depthai_error, no_frames_message
from rig.backends.oak.frames import (
    ExposurePoint,
    frame_from_imgframe,
    shift_exposure_point_ns,
    timedelta_to_ns,
)
from rig.backends.oak.fsin import (
    check_fsin_wiring,
    fsin_group,
    fsin_split_gpio,
    parse_board_revision,
)
from rig.backends.oak.planning import apply_plan_to_control, plan_camera
from rig.backends.oak.sensors import SENSORS, SensorMode, sensor_info
from tests.depthai_fake import stub_surface

dai = pytest.importorskip("depthai")

RS_CONTINUOUS = CameraConfig(
    width=1920, height=1080, fps=30.0, exposure_us=5000, iso_gain=400,
    trigger_mode=TriggerMode.CONTINUOUS_SYNC,
)  # fmt: skip
GS_SNAPSHOT = CameraConfig(
    width=1280, height=800, fps=60.0, exposure_us=2000, iso_gain=200,
    trigger_mode=TriggerMode.SNAPSHOT, frames_to_discard=1,
)  # fmt: skip


def _config(base: CameraConfig, **changes: object) -> CameraConfig:
    return CameraConfig(**{**base.__dict__, **changes})


# --- depthai API surface -------------------------------------------------------------------


def _resolve(path: str) -> object:
    value: object = dai
    for part in path.split("."):
        value = getattr(value, part)
    return value


@pytest.mark.parametrize("path", DEPTHAI_ATTRIBUTES_USED)
def test_every_used_depthai_attribute_exists(path: str) -> None:
    assert _resolve(path) is not None


@pytest.mark.parametrize("path", DEPTHAI_ATTRIBUTES_USED)
def test_every_used_depthai_attribute_is_in_the_stubs(path: str) -> None:
    assert stub_surface().has_path(path)  # what the fake of test_oak_device_path holds to


def test_attribute_list_covers_every_dai_reference_in_the_source() -> None:
    oak_dir = Path(rig.backends.oak.__file__).parent
    source = "".join(path.read_text() for path in sorted(oak_dir.glob("*.py")))
    referenced = set(re.findall(r"\b(?:dai|depthai)\.([A-Za-z_][\w.]*[A-Za-z_0-9])", source))
    declared = DEPTHAI_ATTRIBUTES_USED
    missing = {
        ref for ref in referenced if not any(d == ref or d.startswith(ref + ".") for d in declared)
    }
    assert not missing, f"add to DEPTHAI_ATTRIBUTES_USED: {sorted(missing)}"


def test_module_import_does_not_import_depthai() -> None:
    code = (
        "import sys, rig.backends.oak, rig.backends.registry, rig.config; "
        "print('depthai' in sys.modules)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert result.stdout.strip() == "False"


def test_rig_help_does_not_import_depthai() -> None:
    code = (
        "import sys; from rig.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print('depthai' in sys.modules)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert result.stdout.strip().splitlines()[-1] == "False"


# --- configuration mapping -----------------------------------------------------------------


def test_rs_continuous_plan() -> None:
    plan = plan_camera(_config(RS_CONTINUOUS, frames_to_discard=2), "imx378", "CAM_A")
    assert (plan.sensor, plan.socket, plan.width, plan.height, plan.fps) == (
        "IMX378", "CAM_A", 1920, 1080, 30.0,
    )  # fmt: skip
    assert (plan.frame_sync_mode, plan.frame_type) == ("INPUT", "NV12")
    assert (plan.sensor_fps, plan.output_fps) == (30.0, 30.0)
    assert (plan.trigger_burst_frames, plan.trigger_discard_frames) == (0, 0)
    assert plan.host_discard_frames == 2
    assert (plan.manual_exposure_us, plan.iso) == (5000, 400)
    assert plan.frame_period_us == pytest.approx(33333.33, abs=0.01)


def test_gs_snapshot_plan_bursts_discard_plus_one_frame() -> None:
    plan = plan_camera(GS_SNAPSHOT, "OV9282", "CAM_B")
    assert (plan.frame_sync_mode, plan.frame_type) == ("INPUT", "GRAY8")  # mono: no NV12
    assert (plan.trigger_burst_frames, plan.trigger_discard_frames) == (2, 1)
    assert plan.host_discard_frames == 0


def test_free_run_with_zero_exposure_is_auto_exposure() -> None:
    config = CameraConfig(width=1920, height=1200, fps=30, exposure_us=0)
    plan = plan_camera(config, "AR0234", "CAM_B")
    assert (plan.manual_exposure_us, plan.iso, plan.frame_sync_mode) == (0, 0, "OFF")


@pytest.mark.parametrize(
    ("sensor", "config", "socket", "expected"),
    [
        ("IMX378", _config(RS_CONTINUOUS, trigger_mode=TriggerMode.SNAPSHOT), "CAM_A",
         r"IMX378 \(rolling shutter\) supports only continuous_sync and free_run, not snapshot"
         r".*CONTINUOUS_SYNC.*OV9282 / AR0234"),
        ("IMX477", _config(RS_CONTINUOUS, trigger_mode=TriggerMode.SNAPSHOT), "CAM_A",
         r"IMX477 .*only continuous"),
        ("IMX378", _config(RS_CONTINUOUS, exposure_us=40000), "CAM_A",
         r"exposure 40000 us .*frame period 33333.3 us at 30 fps; shorten"),
        ("OV9282", _config(GS_SNAPSHOT, width=1920, height=1080), "CAM_B",
         r"1920x1080 is not a OV9282 sensor mode; use one of 1280x800, 1280x720, 640x400"),
        ("OV9282", _config(GS_SNAPSHOT, fps=200.0), "CAM_B",
         r"fps 200 is out of range for OV9282 at 1280x800; use 1..120 fps"),
        ("OV9282", _config(GS_SNAPSHOT, width=640, height=400), "CAM_B",
         r"640x400 \(luxonis/depthai-core#897\); use 1280x800"),
        ("OV9282", _config(GS_SNAPSHOT, exposure_us=0), "CAM_B",
         r"exposure_us=0 .*exposure_us >= 1 and iso_gain in 100..1600"),
        ("OV9282", _config(GS_SNAPSHOT, iso_gain=0), "CAM_B",
         r"iso_gain=0: a manual exposure needs both"),
        ("OV9282", _config(GS_SNAPSHOT, iso_gain=3200), "CAM_B",
         r"iso_gain 3200 is out of range for OV9282; use 100..1600"),
        ("OV9282", _config(GS_SNAPSHOT, exposure_us=0.5), "CAM_B", r"0.5 us is below 1 us"),
        ("OV9282", _config(GS_SNAPSHOT, frames_to_discard=-1), "CAM_B",
         r"frames_to_discard -1 is negative"),
        ("IMX999", RS_CONTINUOUS, "CAM_A", r"unknown sensor 'IMX999'; supported: IMX378"),
        ("IMX378", RS_CONTINUOUS, "RGB", r"unknown socket 'RGB'; use one of CAM_A"),
    ],
)  # fmt: skip
def test_impossible_configurations_are_refused_with_value_and_fix(
    sensor: str, config: CameraConfig, socket: str, expected: str
) -> None:
    with pytest.raises(ConfigurationRefusedError, match=expected):
        plan_camera(config, sensor, socket)


@pytest.mark.parametrize("mode", list(TriggerMode))
def test_ar0234_takes_every_trigger_mode(mode: TriggerMode) -> None:
    """Luxonis' "Frame Synchronization" table: AR0234 FSYNC input, continuous and snapshot."""
    config = _config(GS_SNAPSHOT, width=1920, height=1200, trigger_mode=mode)
    plan = plan_camera(config, "AR0234", "CAM_B")
    assert plan.trigger_mode is mode and plan.frame_type == "NV12"  # a colour sensor


def test_device_reported_modes_take_precedence() -> None:
    modes = (SensorMode(1920, 1080, 1.4, 25.0),)
    with pytest.raises(ConfigurationRefusedError, match=r"use 1.4..25 fps"):
        plan_camera(RS_CONTINUOUS, "IMX378", "CAM_A", device_modes=modes)


def test_plan_is_written_into_a_real_camera_control() -> None:
    control = dai.CameraControl()
    apply_plan_to_control(control, plan_camera(GS_SNAPSHOT, "OV9282", "CAM_B"))
    assert (control.lowPowerNumFramesBurst, control.lowPowerNumFramesDiscard) == (2, 1)
    assert control.expManual.exposureTimeUs == 2000
    assert control.expManual.sensitivityIso == 200
    assert control.frameSyncMode == dai.CameraControl.FrameSyncMode.INPUT  # never AUTO

    control = dai.CameraControl()
    apply_plan_to_control(control, plan_camera(RS_CONTINUOUS, "IMX378", "CAM_A"))
    assert control.frameSyncMode == dai.CameraControl.FrameSyncMode.INPUT
    assert control.lowPowerNumFramesBurst == 0


# --- FSIN wiring ---------------------------------------------------------------------------


def _rs_gs_plans(rs_socket: str = "CAM_A", gs_socket: str = "CAM_B"):
    return [
        plan_camera(RS_CONTINUOUS, "IMX378", rs_socket),
        plan_camera(GS_SNAPSHOT, "OV9282", gs_socket),
    ]


def test_triggered_cameras_on_one_fsin_net_are_refused() -> None:
    with pytest.raises(ConfigurationRefusedError, match=r"CAM_A and CAM_D share .*FSIN_4LANE"):
        check_fsin_wiring(_rs_gs_plans(gs_socket="CAM_D"), "", None, split=False)


def test_ffc4p_needs_the_fsin_nets_split() -> None:
    with pytest.raises(ConfigurationRefusedError, match=r"rig.oak_ffc4p_board_revision = 7"):
        check_fsin_wiring(_rs_gs_plans(), "DD2090", 7, split=False)
    assert check_fsin_wiring(_rs_gs_plans(), "DD2090", 7, split=True) == []
    assert check_fsin_wiring(_rs_gs_plans(), "OTHER", None, split=False) == []
    assert check_fsin_wiring(_rs_gs_plans()[:1], "DD2090", 7, split=False) == []


def test_unknown_board_is_a_warning_not_a_pass() -> None:
    (warning,) = check_fsin_wiring(_rs_gs_plans(), "", None, split=False)
    assert "unknown" in warning and "rig doctor" in warning
    assert check_fsin_wiring(_rs_gs_plans(), "", None, split=True) == []


def test_board_revision_and_split_gpio() -> None:
    assert parse_board_revision("R7M1E7") == 7
    assert parse_board_revision("") is None
    assert [fsin_split_gpio(rev) for rev in (3, 5, 6, 7)] == [6, 6, 38, 38]
    assert fsin_group("CAM_C") == "FSIN_2LANE"
    assert fsin_group("CAM_E") == "CAM_E"


# --- timestamps ----------------------------------------------------------------------------


def test_timedelta_to_ns_is_exact_for_large_values() -> None:
    value = datetime.timedelta(days=400, seconds=12, microseconds=345_678)
    assert timedelta_to_ns(value) == ((400 * 86_400 + 12) * 10**6 + 345_678) * 1000
    assert timedelta_to_ns(datetime.timedelta(microseconds=-1)) == -1000


@pytest.mark.parametrize(
    ("point", "expected_ns"),
    [(ExposurePoint.START, 990_000_000), (ExposurePoint.MIDDLE, 995_000_000),
     (ExposurePoint.END, 1_000_000_000)],
)  # fmt: skip
def test_shift_exposure_point(point: ExposurePoint, expected_ns: int) -> None:
    shifted = shift_exposure_point_ns(10**9, 10_000, ExposurePoint.END, point)
    assert shifted == expected_ns
    back = shift_exposure_point_ns(shifted, 10_000, point, ExposurePoint.END)
    assert back == 10**9


def _imgframe(
    image: np.ndarray, exposure_us: int = 8000, sequence: int = 41, iso: int = 400
) -> object:
    img = dai.ImgFrame()
    img.setCvFrame(image, dai.ImgFrame.Type.NV12)
    settings = img.cam
    settings.exposureTimeUs = exposure_us
    settings.sensitivityIso = iso
    img.cam = settings
    img.setTimestamp(datetime.timedelta(seconds=100, microseconds=250))
    img.setTimestampDevice(datetime.timedelta(seconds=7, microseconds=1))
    img.setSequenceNum(sequence)
    return img


@pytest.mark.parametrize("point", list(ExposurePoint))
def test_shift_matches_depthai_exposure_offset(point: ExposurePoint) -> None:
    img = _imgframe(np.zeros((4, 8, 3), np.uint8))
    offset = getattr(dai.CameraExposureOffset, point.name)
    end_ns = timedelta_to_ns(img.getTimestamp(dai.CameraExposureOffset.END))
    ours = shift_exposure_point_ns(end_ns, 8000, ExposurePoint.END, point)
    assert ours == timedelta_to_ns(img.getTimestamp(offset))


def test_depthai_host_clock_is_the_host_monotonic_clock() -> None:
    before = time.monotonic_ns()
    now = timedelta_to_ns(dai.Clock.now())
    after = time.monotonic_ns()
    assert before - 1000 <= now <= after + 1000  # 1 us: timedelta resolution


def test_frame_from_mono_imgframe() -> None:
    grey = np.arange(6 * 8, dtype=np.uint8).reshape(6, 8)
    img = _imgframe(np.dstack([grey] * 3))
    info = sensor_info("OV9282", 8, 6)
    frame = frame_from_imgframe(img, info, ExposurePoint.START, discarded_per_trigger=1)
    y_plane = img.getFrame()[:6, :8]
    assert frame.image.shape == (6, 8)
    assert np.array_equal(frame.image, y_plane)  # the NV12 luma plane, not a colour conversion
    assert np.all(np.diff(frame.image.astype(int).ravel()) >= 0)  # follows the grey ramp
    assert frame.sequence == 41
    assert frame.host_time_ns == 100_000_250_000 - 8_000_000
    assert frame.device_time_ns == 7_000_001_000 - 8_000_000
    assert frame.exposure_us == 8000
    assert frame.timestamp_reference == "exposure_start"
    assert frame.extra == {
        "iso": 400,
        "device_to_host_offset_ns": 93_000_249_000,
        "frames_discarded_per_trigger": 1,
        "fsync": "NONE",  # a host-built frame; a frame taken under FSIN reports INPUT
    }


def test_frame_from_gray8_imgframe_reads_rows_at_the_stride() -> None:
    """A real ImgFrame padded to 16 bytes a row: the 10-wide image, a view of its buffer."""
    grey = np.arange(4 * 10, dtype=np.uint8).reshape(4, 10)
    padded = np.zeros((4, 16), np.uint8)
    padded[:, :10] = grey
    img = dai.ImgFrame()
    img.setType(dai.ImgFrame.Type.GRAY8)
    img.setWidth(10)
    img.setHeight(4)
    img.setStride(16)
    img.setData(padded.reshape(-1))
    frame = frame_from_imgframe(img, sensor_info("OV9282", 10, 4), ExposurePoint.END, 0)
    assert np.array_equal(frame.image, grey)
    assert np.shares_memory(frame.image, img.getData())


def test_frame_from_colour_imgframe_is_bgr() -> None:
    img = _imgframe(np.full((6, 8, 3), (10, 120, 240), np.uint8))
    info = sensor_info("IMX378", 8, 6)
    frame = frame_from_imgframe(img, info, ExposurePoint.MIDDLE, discarded_per_trigger=0)
    assert frame.image.shape == (6, 8, 3)
    assert frame.timestamp_reference == "exposure_middle"
    assert frame.host_time_ns == 100_000_250_000 - 4_000_000


# --- error mapping -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("message", "expected"),
    [
        ("No available devices", CameraNotFoundError),
        ("Cannot find any device with given deviceInfo", CameraNotFoundError),
        ("Camera not detected on socket: 3", CameraNotFoundError),
        ("Failed to connect: X_LINK_DEVICE_ALREADY_IN_USE", CameraNotFoundError),
        ("Communication exception - possible device error/misconfiguration. Original message "
         "'Couldn't read data from stream: 'rgb' (X_LINK_ERROR)'", DisconnectedError),
        ("Couldn't write data to stream: 'ctrl' (X_LINK_COMMUNICATION_NOT_OPEN)",
         DisconnectedError),
    ],
)  # fmt: skip
def test_depthai_errors_map_to_rig_errors(message: str, expected: type) -> None:
    error = map_depthai_error(RuntimeError(message), "reading CAM_A")
    assert type(error) is expected
    assert str(error).startswith("reading CAM_A: ")
    assert message in str(error)


def test_error_hints_and_fallback() -> None:
    in_use = map_depthai_error(RuntimeError("X_LINK_DEVICE_ALREADY_IN_USE"), "x")
    assert "another process" in str(in_use)
    perms = map_depthai_error(RuntimeError("X_LINK_INSUFFICIENT_PERMISSIONS"), "x")
    assert "udev" in str(perms)
    other = map_depthai_error(ValueError("odd"), "x")
    assert type(other) is CameraError


def test_closed_depthai_queue_maps_to_disconnected() -> None:
    queue = dai.MessageQueue("frames", 4, False)
    queue.close()
    with pytest.raises(dai.MessageQueue.QueueException) as caught:
        queue.get(datetime.timedelta(milliseconds=1))
    assert isinstance(map_depthai_error(caught.value, "x"), DisconnectedError)


# --- sensor info and messages --------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "shutter", "color"),
    [("IMX378", ShutterType.ROLLING, True), ("IMX477", ShutterType.ROLLING, True),
     ("OV9282", ShutterType.GLOBAL, False), ("AR0234", ShutterType.GLOBAL, True)],
)  # fmt: skip
def test_sensor_info(name: str, shutter: ShutterType, color: bool) -> None:
    mode = SENSORS[name].modes[0]
    info = sensor_info(name.lower(), mode.width, mode.height, ReadoutDirection.BOTTOM_UP)
    assert (info.name, info.shutter, info.color) == (name, shutter, color)
    assert info.rows_read_out == mode.height
    assert info.readout_direction is ReadoutDirection.BOTTOM_UP


def test_no_frames_message_points_at_wiring_voltage_and_mode() -> None:
    gs = no_frames_message(plan_camera(GS_SNAPSHOT, "OV9282", "CAM_B"), 1.5)
    for needle in ("CAM_B", "FSIN", "FSIN_2LANE", "COM_AUX_IO2", "1.8 V", "level shifter",
                   "common ground", "OV9282 or AR0234", "1.5 s"):  # fmt: skip
        assert needle in gs
    rs = no_frames_message(plan_camera(RS_CONTINUOUS, "IMX378", "CAM_A"), 2.0)
    assert "exactly 30 Hz" in rs and "FSIN_4LANE" in rs


# --- the no-frames watchdog, with real depthai queues and no device -------------------------


class _RunningDevice:
    """Stands in for DepthaiDevice once the pipeline is running."""

    running = True


def _armed_backend(config: CameraConfig, sensor: str, armed_s_ago: float):
    camera = DepthaiCameraBackend("CAM_B", sensor, device=_RunningDevice())
    camera.plan = plan_camera(config, sensor, "CAM_B")
    camera._info = sensor_info(sensor, config.width, config.height)
    camera._queue = dai.MessageQueue("frames", 4, False)
    camera._armed_at_s = time.monotonic() - armed_s_ago
    return camera


def test_armed_but_silent_camera_raises_no_frames() -> None:
    camera = _armed_backend(GS_SNAPSHOT, "OV9282", armed_s_ago=1.6)
    with pytest.raises(NoFramesError, match=r"CAM_B \(OV9282, snapshot\) armed but no frame"):
        camera.get_frame(0.01)


def test_silence_shorter_than_the_limit_returns_none() -> None:
    camera = _armed_backend(GS_SNAPSHOT, "OV9282", armed_s_ago=0.0)
    assert camera.get_frame(0.01) is None


def test_frames_are_delivered_and_snapshot_pauses_are_allowed() -> None:
    camera = _armed_backend(GS_SNAPSHOT, "OV9282", armed_s_ago=5.0)
    camera._queue.send(_imgframe(np.zeros((800, 1280, 3), np.uint8), sequence=3))
    frame = camera.get_frame(0.1)
    assert frame is not None and frame.sequence == 3 and frame.image.shape == (800, 1280)
    camera._last_frame_s = time.monotonic() - 10
    assert camera.get_frame(0.01) is None


def test_continuous_sync_silence_after_frames_raises_no_frames() -> None:
    camera = _armed_backend(RS_CONTINUOUS, "IMX378", armed_s_ago=0.0)
    camera._last_frame_s = time.monotonic() - 2.0
    with pytest.raises(NoFramesError, match=r"exactly 30 Hz"):
        camera.get_frame(0.01)


def test_closed_queue_raises_disconnected() -> None:
    camera = _armed_backend(GS_SNAPSHOT, "OV9282", armed_s_ago=0.0)
    camera._queue.close()
    with pytest.raises(DisconnectedError):
        camera.get_frame(0.01)


def test_get_frame_before_start_is_an_error() -> None:
    camera = DepthaiCameraBackend("CAM_B", "OV9282", device=_RunningDevice())
    with pytest.raises(CameraError, match=r"start\(\) before get_frame"):
        camera.get_frame(0.01)


# --- hardware ------------------------------------------------------------------------------
# Lab set-up: OAK-FFC-4P, IMX378 on CAM_A, OV9282 on CAM_B, sync MCU armed and firing the RS at
# 30 Hz and the GS once per RS frame. Override with RIG_OAK_DEVICE_ID, RIG_OAK_FFC4P_REV.


def _lab_cameras():
    revision = os.environ.get("RIG_OAK_FFC4P_REV")
    device = DepthaiDevice(os.environ.get("RIG_OAK_DEVICE_ID"), int(revision) if revision else None)
    rs = DepthaiCameraBackend("CAM_A", "IMX378", device)
    gs = DepthaiCameraBackend("CAM_B", "OV9282", device)
    return rs, gs


@pytest.mark.hardware
def test_hardware_open_reports_the_expected_sensors() -> None:
    rs, gs = _lab_cameras()
    try:
        assert rs.open().shutter is ShutterType.ROLLING
        assert gs.open().shutter is ShutterType.GLOBAL
    finally:
        rs.close()
        gs.close()


def bring_up(rs: DepthaiCameraBackend, gs: DepthaiCameraBackend) -> None:
    """Open, configure (RS continuous FSIN sync, GS snapshot) and start both cameras."""
    rs.open()
    gs.open()
    rs.configure(RS_CONTINUOUS)
    gs.configure(GS_SNAPSHOT)
    rs.start()
    gs.start()


@pytest.mark.hardware
def test_hardware_frames_under_trigger() -> None:
    rs, gs = _lab_cameras()
    try:
        bring_up(rs, gs)
        for camera in (rs, gs):
            frames = [camera.get_frame(1.0) for _ in range(10)]
            assert all(f is not None for f in frames)
            sequences = [f.sequence for f in frames]
            assert sequences == sorted(sequences)
            assert abs(frames[-1].host_time_ns - time.monotonic_ns()) < 10**9
    finally:
        rs.close()
        gs.close()


# --- the GS in snapshot mode, the board revision, the start order -----------------------------


def test_snapshot_gs_sensor_runs_at_the_mode_maximum_and_output_is_uncapped() -> None:
    plan = plan_camera(_config(GS_SNAPSHOT, fps=30.0), "OV9282", "CAM_B")
    assert (plan.fps, plan.sensor_fps, plan.output_fps) == (30.0, 120.0, None)
    # anchors 0.5 then 0.0 at 30 fps: triggers 16.7 ms apart, shorter than 1/30 s
    assert 1e6 / plan.sensor_fps < 0.5 * 1e6 / plan.fps


class _StubDevice:
    """A dai.Device whose EEPROM cannot be read."""

    def readCalibration2(self):  # noqa: N802 (depthai's name)
        raise RuntimeError("no calibration flashed")


def test_unreadable_eeprom_with_a_revision_warns_and_does_not_refuse() -> None:
    device = DepthaiDevice(ffc4p_board_revision=7)
    device._device = _StubDevice()
    device._read_board()
    assert (device.board_name, device.board_revision) == ("", None)
    device.check_wiring(_rs_gs_plans())  # split by the configured revision: no refusal
    device_unknown = DepthaiDevice()
    device_unknown.check_wiring(_rs_gs_plans())
    assert any("rig doctor" in w for w in device_unknown.warnings)


def test_config_key_reaches_the_device() -> None:
    from rig.backends.registry import _open_oak
    from rig.config_file import load_rig_config

    config = load_rig_config(Path(__file__).parent.parent / "configs" / "oak.toml", ())
    assert config.rig.oak_ffc4p_board_revision == 7
    devices = _open_oak(config)
    try:
        assert devices.rs_camera.device.ffc4p_board_revision == 7
        assert devices.gs_camera.device is devices.rs_camera.device
        assert devices.wake_pulses_s == FSYNC_WAKE_S > 0  # the daemon pulses right after start
    finally:
        devices.close()


class _StubPipeline:
    def __init__(self) -> None:
        self.started = False

    def isRunning(self) -> bool:  # noqa: N802
        return self.started

    def start(self) -> None:
        self.started = True


class _StubCamera:
    """A camera backend on a DepthaiDevice: configure() plans, start() starts the device."""

    def __init__(self, socket: str, device: DepthaiDevice, log: list[str]) -> None:
        self.socket = socket
        self.plan = None
        self.device = device
        self._log = log
        device._users.append(self)

    @property
    def configured(self) -> bool:
        return self.plan is not None

    def configure(self, config: CameraConfig) -> None:
        sensor = "IMX378" if self.socket == "CAM_A" else "OV9282"
        self.plan = plan_camera(config, sensor, self.socket)
        self._log.append(f"configure {self.socket}")

    def start(self) -> None:
        self.device.start(self)
        self._log.append(f"start {self.socket}")


def test_daemon_configures_both_cameras_before_starting_and_pulses_at_once() -> None:
    from rig.daemon.daemon import bring_up_cameras

    device = DepthaiDevice()
    device._pipeline = _StubPipeline()
    log: list[str] = []
    rs, gs = _StubCamera("CAM_A", device, log), _StubCamera("CAM_B", device, log)
    with pytest.raises(ConfigurationRefusedError, match="configure CAM_B before starting"):
        rs.configure(RS_CONTINUOUS)
        rs.start()  # the old order: RS configured and started before the GS is configured
    log.clear()
    bring_up_cameras([(rs, RS_CONTINUOUS), (gs, GS_SNAPSHOT)], lambda: log.append("pulses"))
    assert log == ["configure CAM_A", "configure CAM_B", "start CAM_A", "start CAM_B", "pulses"]
    assert device.running
