"""Camera exposure and gain changed on a running rig (``rig camera set``).

A change is checked before anything is applied: each value against the config's limits
(the ``[cameras.rs]``/``[cameras.gs]`` schema), then the anchor plans the new exposures
give, the configured capture's and the aligning preview's, which must stay feasible (an
RS exposure that no longer fits the frame period, or a GS exposure that cannot reach an
anchor, is refused with the planner's reason).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from capture_sessions.timing import InfeasiblePlanError, plan_timing
from rig.config import CameraSection, RigConfig
from rig.engine.alignment import ALIGNMENT_ANCHOR
from rig.engine.schedule_run import RunPorts
from strictdata import ConfigError, from_dict

CONTROLS = ("exposure_us", "iso_gain")


def with_camera_settings(config: RigConfig, settings: dict[str, dict[str, float]]) -> RigConfig:
    """``config`` with ``settings`` ({"rs": {"exposure_us": 1500.0}, ...}); ConfigError
    naming a value outside the config's limits."""
    cameras = config.cameras
    changed: dict[str, CameraSection] = {}
    for name, values in settings.items():
        if name not in ("rs", "gs") or not set(values) <= set(CONTROLS):
            keys = ", ".join(f"{name}.{key}" for key in values)
            raise ConfigError(f"{keys}: the live controls are rs/gs.exposure_us and .iso_gain")
        section = getattr(cameras, name)
        merged = {**dataclasses.asdict(section), **values}
        changed[name] = from_dict(CameraSection, merged, f"cameras.{name}")
    return dataclasses.replace(config, cameras=dataclasses.replace(cameras, **changed))


def check_feasible(ports: RunPorts) -> None:
    """InfeasiblePlanError unless the configured capture and the aligning preview can be
    planned with the exposures of ``ports``' config."""
    context = ports.context
    capture = context.config.capture
    runs = ((capture.anchors, capture.mode, "the configured capture"),
            ((ALIGNMENT_ANCHOR,), "per_frame", "the aligning preview"))  # fmt: skip
    for anchors, mode, what in runs:
        try:
            plan_timing(
                context.session_timing(anchors, mode),
                context.calibration.timing,
                context.session_geometry().geometry,
                ports.sync.info.capabilities,
            )
        except InfeasiblePlanError as error:
            message = f"not applied: {what} would not be feasible: {error}"
            raise InfeasiblePlanError(message, error.nearest) from None


def camera_settings(config: RigConfig) -> dict[str, dict[str, Any]]:
    """The live controls of each camera in ``config``."""
    return {
        name: {key: getattr(getattr(config.cameras, name), key) for key in CONTROLS}
        for name in ("rs", "gs")
    }
