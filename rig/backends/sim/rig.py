"""The whole simulated rig: MCU on a pty, world, RS and GS cameras, and its truth.

All physical truth lives in :class:`SimRigConfig` (the ``[sim]`` table of a rig config,
overridable with ``--set sim.rs.line_time_us=...``). Production code never reads it:
the daemon talks to the MCU through its pty and to the cameras through the backend
protocol; only ``rig sim truth``, ``rig sim calibration``, tests and benchmarks do.
"""

from __future__ import annotations

import datetime
import os
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calibration.model import CameraIntrinsics, RigCalibration, TimingCalibration
from rig.backends.sim.cameras import (
    SimGsCamera,
    SimGsConfig,
    SimRsCamera,
    SimRsConfig,
    SimWiringConfig,
    SimWorld,
)
from rig.backends.sim.imu import SimImu, SimImuConfig
from rig.backends.sim.mcu import SimMcu, SimMcuConfig
from rig.backends.sim.optics import Intrinsics, true_homography_gs_to_rs
from rig.backends.sim.scene import SceneConfig, build_scene
from rig.backends.sim.trajectory import trajectory_from_config
from strictdata import ConfigError, from_dict, to_dict


@dataclass(frozen=True)
class SimRigConfig:
    """Everything the simulator knows; the ``[sim]`` table of a rig config."""

    mcu: SimMcuConfig = field(default_factory=SimMcuConfig)
    rs: SimRsConfig = SimRsConfig()
    gs: SimGsConfig = SimGsConfig()
    wiring: SimWiringConfig = SimWiringConfig()
    scene: SceneConfig = SceneConfig()
    imu: SimImuConfig = SimImuConfig()
    trajectory: dict = field(default_factory=lambda: {"kind": "handheld"})

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> SimRigConfig:
        """Parse the ``[sim]`` table; ConfigError naming any bad key."""
        config = from_dict(cls, data or {}, "sim")
        try:
            trajectory_from_config(config.trajectory)
        except ValueError as error:
            raise ConfigError(f"sim.trajectory: {error}") from None
        return config


def _intrinsics(intr: Intrinsics, serial: str, sensor: str) -> CameraIntrinsics:
    return CameraIntrinsics(
        width_px=intr.width_px,
        height_px=intr.height_px,
        fx_px=intr.fx_px,
        fy_px=intr.fy_px,
        cx_px=intr.cx_px,
        cy_px=intr.cy_px,
        dist=tuple(intr.dist),
        serial=serial,
        sensor_mode=f"{sensor} {intr.width_px}x{intr.height_px}",
    )


def true_homography(config: SimRigConfig) -> np.ndarray:
    """The exact GS->RS homography of undistorted pixels (zero-baseline part)."""
    return true_homography_gs_to_rs(
        config.rs.intrinsics.K, config.gs.intrinsics.K, config.gs.beam_splitter
    )


def truth_calibration(config: SimRigConfig, software_version: str = "") -> RigCalibration:
    """A calibration equal to the simulator's truth (until real calibration replaces it)."""
    rs, gs = config.rs, config.gs
    h = true_homography(config)
    now = datetime.datetime.now(datetime.UTC)
    return RigCalibration(
        calibration_id=f"sim-truth-{now:%Y%m%dT%H%M%SZ}",
        created_utc=now.isoformat(timespec="seconds"),
        method="simulator truth",
        rs=_intrinsics(rs.intrinsics, SimRsCamera.serial, rs.sensor_name),
        gs=_intrinsics(gs.intrinsics, SimGsCamera.serial, gs.sensor_name),
        homography_gs_to_rs=tuple(tuple(float(v) for v in row) for row in h),
        timing=TimingCalibration(
            line_time_us=rs.line_time_us,
            rs_latency_us=rs.trigger_latency_us,
            gs_latency_us=gs.trigger_latency_us,
            rows_read_out=rs.intrinsics.height_px,
        ),
        software_version=software_version,
    )


def truth_dict(config: SimRigConfig) -> dict[str, Any]:
    """The full physical truth as plain data (``rig sim truth --json``)."""
    truth = to_dict(config)
    truth["true_homography_gs_to_rs"] = true_homography(config).tolist()
    truth["rs_readout_us"] = config.rs.line_time_us * (config.rs.intrinsics.height_px - 1)
    return truth


class SimRig:
    """The simulated devices, started together; use as a context manager.

    With ``sim.mcu.reenumerate_on_reset`` an MCU reset closes its pty and, after
    ``reenumerate_gap_s``, opens a new one (another path): :meth:`find_port` is how the
    host finds it, the way a port listing would.
    """

    def __init__(self, config: SimRigConfig) -> None:
        self.config = config
        self.mcu = SimMcu(config.mcu)
        self.world = SimWorld(build_scene(config.scene), trajectory_from_config(config.trajectory))
        clock = config.imu.board_clock  # the camera board's: frames and IMU samples
        self.rs_camera = SimRsCamera(self.mcu, self.world, config.rs, config.wiring, clock)
        self.gs_camera = SimGsCamera(self.mcu, self.world, config.gs, config.wiring, clock)
        self.imu = SimImu(self.mcu, self.world, config.imu)
        self._port_gone = threading.Event()
        self._stopping = threading.Event()
        self._usb_watch: threading.Thread | None = None

    @property
    def port(self) -> str:
        """The pty path of the simulated MCU (after start)."""
        return self.mcu.port

    def find_port(self) -> str | None:
        """The MCU's port now, None while it is re-enumerating (the sync driver's port finder)."""
        if self._port_gone.is_set() or not os.path.exists(self.mcu.port):
            return None
        return self.mcu.port

    def start(self) -> SimRig:
        """Start the MCU (the cameras start when the daemon starts them)."""
        self.mcu.start()
        if self.config.mcu.reenumerate_on_reset:
            self._usb_watch = threading.Thread(target=self._watch_usb, name="sim-usb", daemon=True)
            self._usb_watch.start()
        return self

    def _watch_usb(self) -> None:
        """On a reset (new boot id) the USB device goes away and comes back on a new pty."""
        boot_id = self.mcu.boot_id
        while not self._stopping.wait(0.01):
            if self.mcu.boot_id == boot_id:
                continue
            self._port_gone.set()
            self.mcu.stop()
            if self._stopping.wait(self.config.mcu.reenumerate_gap_s):
                return
            self.mcu.start()
            boot_id = self.mcu.boot_id
            self._port_gone.clear()

    def stop(self) -> None:
        """Close the cameras and stop the MCU."""
        self._stopping.set()
        if self._usb_watch is not None:
            self._usb_watch.join(timeout=5.0)
        self.rs_camera.close()
        self.gs_camera.close()
        self.imu.close()
        if not self._port_gone.is_set():
            self.mcu.stop()

    def __enter__(self) -> SimRig:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
