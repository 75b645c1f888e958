"""What a run knows about the rig: config, calibration and the two sensors, as plain data.

Runs read the rig through a :class:`RigContext` instead of the daemon. It also holds the
one place that turns the config into a session's :class:`SessionTiming` and its output
geometry (crop, solver geometry, registration maps).
"""

from __future__ import annotations

from dataclasses import dataclass

from calibration.geometry import SessionGeometry, session_geometry
from calibration.model import RigCalibration
from capture_sessions.timing import SessionTiming
from rig.backends.base import SensorInfo
from rig.config import RigConfig


@dataclass(frozen=True)
class RigContext:
    """The rig config, the calibration in force and the cameras' sensor modes."""

    config: RigConfig
    calibration: RigCalibration
    rs_sensor: SensorInfo
    gs_sensor: SensorInfo

    def session_timing(self, anchor_fractions: tuple[float, ...], mode: str) -> SessionTiming:
        """The timing request of a run at the config's frame rate and exposures."""
        cameras = self.config.cameras
        return SessionTiming(
            anchor_fractions=tuple(anchor_fractions),
            fps=self.config.capture.fps,
            rs_exposure_us=cameras.rs.exposure_us,
            gs_exposure_us=cameras.gs.exposure_us,
            gs_min_trigger_interval_us=cameras.gs.min_trigger_interval_us,
            mode=mode,
        )

    def session_geometry(self) -> SessionGeometry:
        """Crop, solver geometry and registration of the config's output image."""
        capture = self.config.capture
        return session_geometry(
            self.calibration,
            capture.output_size,
            capture.crop,
            self.rs_sensor.readout_direction,
        )

    @property
    def pair_deadline_us(self) -> float:
        """How long a trigger waits for its frames before it is a drop."""
        return self.config.capture.pair_timeout_ms * 1000
