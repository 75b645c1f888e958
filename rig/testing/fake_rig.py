"""Engine runs without a daemon: a sync port on the host clock and cameras that follow it.

:class:`FakeRig` is the MCU and both cameras at once, in process: ``run_schedule`` starts a
thread that publishes an RS frame for every RS trigger and a GS frame for every GS trigger
of the schedule on the frame bus, at the instant each frame would arrive (its exposure
start plus a delivery delay), each a fresh copy of a template image of the sensor's real
size, until ``stop`` (the frames of triggers fired before it still arrive). MCU time is
host monotonic time (1 tick = 1 us), so the clock model is exact. :func:`fake_rig_ports`
builds the :class:`RunPorts` a session (or another run) gets from the daemon, for tests
and benchmarks of the session path (pairing, registration, the recorder) at the cameras'
real sizes and rates.
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from calibration.timing_model import ReadoutDirection
from firmware_protocol.clock import ClockEstimate
from firmware_protocol.link import DeviceInfo
from firmware_protocol.messages import Channel, SetSchedule
from firmware_protocol.schedule import Capabilities, frame_edges
from rig.backends.base import Frame, SensorInfo, ShutterType
from rig.backends.sim.optics import Intrinsics
from rig.backends.sim.rig import SimRigConfig, truth_calibration
from rig.config import CaptureSection, RigConfig, RigSection
from rig.engine.bus import FrameBus
from rig.engine.context import RigContext
from rig.engine.faults import FaultMonitor
from rig.engine.schedule_run import RunPorts

TICK_HZ = 1_000_000
START_DELAY_US = 30_000.0  # from run_schedule to the first trigger
DELIVERY_DELAY_US = 3_000.0  # from exposure start to the frame on the bus
CAPABILITIES = Capabilities(TICK_HZ, 10, 8, 16, True, 2, 3)
RS_SIZE = (1920, 1080)  # the rig's RS mode (IMX378 1080p), RGB
GS_SIZE = (1280, 800)  # the rig's GS mode (OV9282), mono
LINE_TIME_US = 14.8  # 1080 rows in 16 ms: fits 30 fps


def _estimate() -> ClockEstimate:
    """An exact, converged clock fit (MCU time is host time)."""
    return ClockEstimate(0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 10.0, 100, 100, 10.0, True, "exact")


class FakeRig:
    """The sync port of a run, playing both cameras on ``bus`` while a schedule runs."""

    def __init__(
        self,
        bus: FrameBus,
        rs_sensor: SensorInfo,
        gs_sensor: SensorInfo,
        rs_latency_us: float,
        gs_latency_us: float,
    ) -> None:
        self.info = DeviceInfo("fake", 0x1234, 1, "fake rig", CAPABILITIES)
        self.bus = bus
        self.sensors = {"rs": rs_sensor, "gs": gs_sensor}
        self.latency_us = {Channel.RS: rs_latency_us, Channel.GS: gs_latency_us}
        rng = np.random.default_rng(0)
        self.templates = {
            name: rng.integers(0, 256, _shape(sensor), dtype=np.uint8)
            for name, sensor in self.sensors.items()
        }
        self.frames_published = {"rs": 0, "gs": 0}  # one per trigger fired
        self._stopped = threading.Event()
        self._stop_us = float("inf")  # triggers from here on never fire
        self._player: threading.Thread | None = None
        self._sequence = {"rs": 0, "gs": 0}

    def run_schedule(self, schedule: SetSchedule) -> int:
        """Start triggering: the cameras deliver from ``START_DELAY_US`` on."""
        self.stop()
        self._stopped.clear()
        self._stop_us = float("inf")
        start_ticks = round(time.monotonic_ns() / 1000 + START_DELAY_US)
        self._player = threading.Thread(
            target=self._play, args=(schedule, start_ticks), name="fake-cameras", daemon=True
        )
        self._player.start()
        return start_ticks

    def stop(self) -> None:
        """Stop triggering; the frames of the triggers already fired still arrive."""
        self._stop_us = time.monotonic_ns() / 1000
        self._stopped.set()
        if self._player is not None and self._player is not threading.current_thread():
            self._player.join()
        self._player = None

    def stop_rs_train(self) -> None:
        """The fake has no train between runs: the same as :meth:`stop`."""
        self.stop()

    def device_us_at(self, host_ns: int) -> float | None:
        """MCU time is host monotonic time."""
        return host_ns / 1000

    def wait_converged(self, timeout_s: float) -> ClockEstimate:
        """The clock is exact from the start."""
        return _estimate()

    def estimate(self) -> ClockEstimate:
        """The clock is exact."""
        return _estimate()

    def _play(self, schedule: SetSchedule, start_ticks: int) -> None:
        frame_index = 0
        while True:
            edges = sorted(
                frame_edges(schedule, start_ticks, frame_index), key=lambda e: e.device_time_ticks
            )
            for edge in edges:
                if edge.channel not in self.latency_us:
                    continue
                exposure_us = edge.device_time_ticks + self.latency_us[edge.channel]
                wait_s = (exposure_us + DELIVERY_DELAY_US) / 1e6 - time.monotonic()
                self._stopped.wait(max(0.0, wait_s))
                if edge.device_time_ticks >= self._stop_us:
                    return
                time.sleep(max(0.0, (exposure_us + DELIVERY_DELAY_US) / 1e6 - time.monotonic()))
                self._deliver("rs" if edge.channel == Channel.RS else "gs", exposure_us)
            frame_index += 1

    def _deliver(self, camera: str, exposure_start_us: float) -> None:
        host_ns = round(exposure_start_us * 1000)
        image = self.templates[camera].copy()  # a camera fills a new buffer per frame
        frame = Frame(image, self._sequence[camera], host_ns, host_ns, 1000.0, self.sensors[camera])
        self._sequence[camera] += 1
        self.frames_published[camera] += 1
        self.bus.publish_frame(camera, frame)


def _shape(sensor: SensorInfo) -> tuple[int, ...]:
    return (sensor.height, sensor.width, 3) if sensor.color else (sensor.height, sensor.width)


def rig_sensors() -> tuple[SensorInfo, SensorInfo]:
    """The rig's RS (1920x1080 RGB) and GS (1280x800 mono) sensor modes."""
    rs = SensorInfo(
        "fake-rs", ShutterType.ROLLING, *RS_SIZE, RS_SIZE[1], ReadoutDirection.TOP_DOWN, True
    )
    gs = SensorInfo(
        "fake-gs", ShutterType.GLOBAL, *GS_SIZE, GS_SIZE[1], ReadoutDirection.TOP_DOWN, False
    )
    return rs, gs


def fake_rig_ports(
    data_root: Path, capture: CaptureSection | None = None
) -> tuple[RunPorts, FakeRig]:
    """Ports of a rig at the real sensor sizes, recording under ``data_root``; and its rig."""
    rs_sensor, gs_sensor = rig_sensors()
    base = SimRigConfig()
    sim = replace(
        base,
        rs=replace(base.rs, line_time_us=LINE_TIME_US, intrinsics=_intrinsics(RS_SIZE, 1200.0)),
        gs=replace(base.gs, intrinsics=_intrinsics(GS_SIZE, 800.0)),
    )
    calibration = truth_calibration(sim)
    config = RigConfig(
        rig=RigSection(data_root=str(data_root)), capture=capture or CaptureSection()
    )
    bus = FrameBus()
    timing = calibration.timing
    rig = FakeRig(bus, rs_sensor, gs_sensor, timing.rs_latency_us, timing.gs_latency_us)
    faults = FaultMonitor(lambda: True, rig.device_us_at)
    return RunPorts(RigContext(config, calibration, rs_sensor, gs_sensor), rig, bus, faults), rig


def _intrinsics(size: tuple[int, int], focal_px: float) -> Intrinsics:
    width, height = size
    return Intrinsics(width, height, focal_px, focal_px, (width - 1) / 2, (height - 1) / 2)
