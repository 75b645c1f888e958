"""One OAK device and its depthai pipeline, shared by the cameras on its sockets."""

from __future__ import annotations

import contextlib
import logging
from typing import Any, Protocol

from rig.backends.base import CameraError, CameraNotFoundError, ConfigurationRefusedError
from rig.backends.oak.errors import depthai_errors, map_depthai_error
from rig.backends.oak.fsin import check_fsin_wiring, fsin_split_gpio, parse_board_revision
from rig.backends.oak.planning import DepthaiCameraPlan

log = logging.getLogger(__name__)

# Some sensors fault when no FSYNC arrives within about a second of being enabled
# (docs/hardware.md): the MCU pulses both lines this long right after the pipeline starts.
FSYNC_WAKE_S = 0.5


def list_devices() -> list[str]:
    """Describe every OAK device visible to depthai ("<id> (<state>)")."""
    import depthai as dai

    return [
        f"{info.getDeviceId()} ({info.state.name})" for info in dai.Device.getAllConnectedDevices()
    ]


class DeviceUser(Protocol):
    """What the device needs of a backend on it: a camera on one of its sockets
    (DepthaiCameraBackend) or its IMU (DepthaiImuBackend)."""

    socket: str  # a camera's socket ("CAM_A"), "IMU" for the IMU
    plan: DepthaiCameraPlan | None  # a camera's, None until configured; the IMU has none

    @property
    def configured(self) -> bool:
        """Whether its nodes are in the pipeline (the pipeline can start for it)."""
        ...


class DepthaiDevice:
    """One OAK device and its pipeline, shared by the camera backends on its sockets and its IMU.

    depthai 3 builds a pipeline once: every backend on the device is configured before the
    first ``start()``, which starts the pipeline for all of them. After a stop, close and
    open the backends again to reconfigure. ``ffc4p_board_revision`` (an OAK-FFC-4P's "R7"
    = 7, the config key ``rig.oak_ffc4p_board_revision``) makes the device boot with
    FSIN_MODE_SELECT driven low, splitting the FSIN nets of CAM_A/CAM_D and CAM_B/CAM_C so
    the RS and GS can be triggered at different times. What cannot be checked (an
    unreadable EEPROM) is logged and kept in :attr:`warnings`, for ``rig doctor``.
    """

    def __init__(self, device_id: str | None = None, ffc4p_board_revision: int | None = None):
        self.device_id = device_id
        self.ffc4p_board_revision = ffc4p_board_revision
        self.board_name = ""
        self.board_revision: int | None = None
        self.warnings: list[str] = []
        self._device: Any = None
        self._pipeline: Any = None
        self._users: list[DeviceUser] = []
        self._stopped: set[int] = set()

    @property
    def pipeline(self) -> Any:
        """The dai.Pipeline bound to the open device."""
        if self._pipeline is None:
            raise CameraError("device is not open; call open() first")
        return self._pipeline

    @property
    def running(self) -> bool:
        """True while the pipeline runs."""
        return self._pipeline is not None and self._pipeline.isRunning()

    def attach(self, backend: DeviceUser) -> Any:
        """Open the device if needed, register a backend and return the dai.Device."""
        if self._device is None:
            self._open()
        if backend not in self._users:
            self._users.append(backend)
        return self._device

    def _open(self) -> None:
        import depthai as dai

        available = dai.Device.getAllAvailableDevices()
        matches = [i for i in available if self.device_id in (None, i.getDeviceId())]
        if not matches:
            wanted = self.device_id or "any OAK device"
            found = ", ".join(list_devices()) or "none"
            raise CameraNotFoundError(f"{wanted} not available; devices found: {found}")
        config = dai.Device.Config()
        if self.ffc4p_board_revision is not None:
            gpio = fsin_split_gpio(self.ffc4p_board_revision)
            config.board.gpio[gpio] = dai.BoardConfig.GPIO(
                dai.BoardConfig.GPIO.Direction.OUTPUT, dai.BoardConfig.GPIO.Level.LOW
            )
        try:
            self._device = dai.Device(config, matches[0])
            self._read_board()
            self._pipeline = dai.Pipeline(self._device)
        except RuntimeError as error:
            self.close()
            raise map_depthai_error(error, f"opening {matches[0].getDeviceId()}") from error
        if self.ffc4p_board_revision is not None and self.board_revision is None:
            self._warn(
                f"ffc4p_board_revision={self.ffc4p_board_revision} could not be checked: the "
                "device's EEPROM gave no board revision"
            )
        elif self.ffc4p_board_revision not in (None, self.board_revision):
            detected = (self.board_name, self.board_revision)
            self.close()
            raise ConfigurationRefusedError(
                f"ffc4p_board_revision={self.ffc4p_board_revision} but the device reports "
                f"board {detected[0]} rev {detected[1]}; pass the detected revision"
            )

    def _read_board(self) -> None:
        try:
            eeprom = self._device.readCalibration2().getEepromData()
        except RuntimeError:  # no calibration flashed: board unknown
            return
        self.board_name = eeprom.boardName
        self.board_revision = parse_board_revision(eeprom.boardRev)

    def _warn(self, message: str) -> None:
        if message not in self.warnings:
            self.warnings.append(message)
            log.warning("%s", message)

    def check_wiring(self, plans: list[DepthaiCameraPlan]) -> None:
        """Refuse plans whose triggers would collide on this board's FSIN nets; warn if unknown."""
        split = self.ffc4p_board_revision is not None
        for warning in check_fsin_wiring(plans, self.board_name, self.board_revision, split):
            self._warn(warning)

    def plans(self, excluding: DeviceUser) -> list[DepthaiCameraPlan]:
        """Plans of the other configured backends on this device."""
        return [u.plan for u in self._users if u is not excluding and u.plan is not None]

    def start(self, backend: DeviceUser) -> None:
        """Start the pipeline (once) when every attached backend is configured."""
        if self.running:
            self._stopped.discard(id(backend))
            return
        unconfigured = [u.socket for u in self._users if not u.configured]
        if unconfigured:
            raise ConfigurationRefusedError(
                f"configure {', '.join(unconfigured)} before starting: depthai builds the "
                "pipeline for all cameras of a device at once"
            )
        if self._stopped:
            raise ConfigurationRefusedError(
                "the pipeline was stopped; close() and open() the cameras to start again"
            )
        try:
            self.pipeline.start()
        except depthai_errors() as error:
            raise map_depthai_error(error, "starting the pipeline") from error

    def stop(self, backend: DeviceUser) -> None:
        """Stop the pipeline once every attached backend has asked to stop."""
        self._stopped.add(id(backend))
        if self.running and all(id(u) in self._stopped for u in self._users):
            try:
                self.pipeline.stop()
            except depthai_errors() as error:
                raise map_depthai_error(error, "stopping the pipeline") from error

    def detach(self, backend: DeviceUser) -> None:
        """Unregister a backend; close the device when none is left."""
        if backend in self._users:
            self._users.remove(backend)
        if not self._users:
            self.close()

    def close(self) -> None:
        """Stop the pipeline and close the device. Safe to call twice, even if unplugged."""
        if self._pipeline is not None or self._device is not None:
            errors = depthai_errors()
            with contextlib.suppress(*errors):  # a vanished device cannot be stopped cleanly,
                if self._pipeline is not None and self._pipeline.isRunning():
                    self._pipeline.stop()
            with contextlib.suppress(*errors):  # but its connection is released all the same
                if self._device is not None and not self._device.isClosed():
                    self._device.close()
        self._device = self._pipeline = None
        self._stopped.clear()
