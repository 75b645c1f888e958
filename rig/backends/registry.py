"""The camera backends a rig config can name, and opening the devices of the named one.

``BACKENDS`` maps each ``rig.backend`` value to a :class:`Backend`: how it checks its own
part of the config and how it opens the sync MCU's port and the two cameras. A backend's
modules are imported only when it validates or opens, so the registry imports neither the
simulator nor ``depthai``. The simulated rig is a backend like any other: its MCU is reached
through its pty with the same serial code as a real board, its cameras through the camera
protocol.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from rig.backends.base import CameraBackend
from rig.backends.imu import ImuBackend
from strictdata import ConfigError

if TYPE_CHECKING:
    from rig.config import RigConfig


@dataclass
class Devices:
    """What the daemon drives; ``close`` releases whatever the backend opened."""

    mcu_port: str
    rs_camera: CameraBackend
    gs_camera: CameraBackend
    close: Callable[[], None]
    backend: str
    find_mcu_port: Callable[[], str | None] | None = None  # None: by USB serial / VID:PID
    wake_pulses_s: float = 0.0  # trigger pulses the sensors need right after they start
    imu: ImuBackend | None = None  # the camera board's IMU (its open() says if there is none)


@dataclass(frozen=True)
class Backend:
    """One backend: its name, its config check and its device factory (both import lazily)."""

    name: str
    summary: str
    validate: Callable[[RigConfig], None]  # raises ConfigError naming the bad key
    open_devices: Callable[[RigConfig], Devices]


def _validate_sim(config: RigConfig) -> None:
    """The simulator's truth is its ``[sim]`` table: parse it now, so errors show at load."""
    from rig.backends.sim.rig import SimRigConfig

    SimRigConfig.from_dict(config.sim)


def _open_sim(config: RigConfig) -> Devices:
    """Start the simulated rig (MCU on a pty, cameras rendering its triggers)."""
    from rig.backends.sim.rig import SimRig, SimRigConfig

    sim = SimRig(SimRigConfig.from_dict(config.sim)).start()
    return Devices(
        sim.port, sim.rs_camera, sim.gs_camera, sim.stop, "sim", sim.find_port, imu=sim.imu
    )


def _validate_oak(config: RigConfig) -> None:
    """The OAK rig has no table of its own: ``[rig]`` and ``[cameras]`` are checked by schema.

    The MCU port and the sensors are checked when the devices open (a config may be loaded
    on a machine without the rig).
    """


def _open_oak(config: RigConfig) -> Devices:
    """Open the OAK device and a camera backend on each of its RS and GS sockets."""
    from rig.backends.oak import DepthaiCameraBackend, DepthaiDevice
    from rig.backends.oak.device import FSYNC_WAKE_S
    from rig.backends.oak.imu import DepthaiImuBackend

    if not config.rig.mcu_port:
        raise ValueError("rig.mcu_port is empty: set it to the sync MCU's serial port")
    device = DepthaiDevice(
        config.rig.oak_device_id or None, config.rig.oak_ffc4p_board_revision or None
    )
    rs = DepthaiCameraBackend(config.rig.rs_socket, config.cameras.rs.sensor, device=device)
    gs = DepthaiCameraBackend(config.rig.gs_socket, config.cameras.gs.sensor, device=device)
    imu = DepthaiImuBackend(device)

    def close() -> None:
        imu.close()
        rs.close()
        gs.close()
        device.close()

    return Devices(config.rig.mcu_port, rs, gs, close, "oak", wake_pulses_s=FSYNC_WAKE_S, imu=imu)


BACKENDS: dict[str, Backend] = {
    backend.name: backend
    for backend in (
        Backend("sim", "the simulated rig", _validate_sim, _open_sim),
        Backend("oak", "sync MCU + OAK cameras through depthai", _validate_oak, _open_oak),
    )
}


def backend_named(name: str) -> Backend:
    """The registered backend called ``name``; ConfigError listing the known ones."""
    try:
        return BACKENDS[name]
    except KeyError:
        known = " or ".join(f"{n!r} ({b.summary})" for n, b in BACKENDS.items())
        raise ConfigError(f"rig.backend must be {known}, got {name!r}") from None


def open_devices(config: RigConfig) -> Devices:
    """Open the backend named by ``config.rig.backend``."""
    return backend_named(config.rig.backend).open_devices(config)
