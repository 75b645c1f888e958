"""Opening the rig's devices for a config: the sync MCU's port and the two cameras.

The simulated rig is a backend like any other: its MCU is reached through its pty with
the same serial code as a real board, its cameras through the camera protocol.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from rig.backends.base import CameraBackend
from rig.config import RigConfig


@dataclass
class Devices:
    """What the daemon drives; ``close`` releases whatever the backend opened."""

    mcu_port: str
    rs_camera: CameraBackend
    gs_camera: CameraBackend
    close: Callable[[], None]
    backend: str


def open_devices(config: RigConfig) -> Devices:
    """Open the backend named by ``config.rig.backend``."""
    if config.rig.backend == "sim":
        from rig.backends.sim.rig import SimRig, SimRigConfig

        sim = SimRig(SimRigConfig.from_dict(config.sim)).start()
        return Devices(sim.port, sim.rs_camera, sim.gs_camera, sim.stop, "sim")
    from rig.backends.oak.backend import DepthaiCameraBackend, DepthaiDevice

    if not config.rig.mcu_port:
        raise ValueError("rig.mcu_port is empty: set it to the sync MCU's serial port")
    device = DepthaiDevice(config.rig.oak_device_id or None)
    rs = DepthaiCameraBackend(config.rig.rs_socket, config.cameras.rs.sensor, device=device)
    gs = DepthaiCameraBackend(config.rig.gs_socket, config.cameras.gs.sensor, device=device)

    def close() -> None:
        rs.close()
        gs.close()
        device.close()

    return Devices(config.rig.mcu_port, rs, gs, close, "oak")
