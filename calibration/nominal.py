"""Nominal values for the parts a new rig has not calibrated yet.

Before the first complete calibration the daemon still triggers, pairs, previews and runs
the calibration captures; where a run needs a value of a missing part it uses the nominal
one (:func:`working_calibration`), never for a session:

- intrinsics: an undistorted pinhole of the image size, focal length the image width;
- homography: the beam splitter's mirror alone (GS column ``x`` is RS column
  ``width - 1 - x``): the preview shows the GS image unmirrored but not registered;
- timing: latencies of :data:`NOMINAL_LATENCY_US` and the longest line time whose readout
  still fits in a frame period at the config's frame rate (continuous RS triggering
  allows no longer one), so an LED sweep planned on it spans every plausible line time.
"""

from __future__ import annotations

from dataclasses import replace

from calibration.model import CameraIntrinsics, RigCalibration, TimingCalibration

NOMINAL_LATENCY_US = 50.0  # RS and GS trigger latency guess
READOUT_SHARE = 0.8  # of the frame period left after the exposure and latency
UNCALIBRATED_ID = "uncalibrated"


def nominal_intrinsics(width_px: int, height_px: int, serial: str, sensor_mode: str):
    """An undistorted pinhole of the image size (focal length: the larger image side)."""
    focal = float(max(width_px, height_px))
    return CameraIntrinsics(
        width_px, height_px, focal, focal, (width_px - 1) / 2, (height_px - 1) / 2,
        serial=serial, sensor_mode=sensor_mode,
    )  # fmt: skip


def nominal_homography(gs_width_px: int) -> tuple[tuple[float, float, float], ...]:
    """The mirror alone: GS column x lands on RS column ``gs_width_px - 1 - x``."""
    return ((-1.0, 0.0, gs_width_px - 1.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def nominal_timing(rows_read_out: int, fps: float, rs_exposure_us: float) -> TimingCalibration:
    """Nominal latencies and the longest plausible line time (see the module docstring)."""
    period_us = 1e6 / fps
    spare_us = period_us - rs_exposure_us - NOMINAL_LATENCY_US
    line_time_us = READOUT_SHARE * spare_us / max(rows_read_out - 1, 1)
    return TimingCalibration(
        line_time_us=line_time_us,
        rs_latency_us=NOMINAL_LATENCY_US,
        gs_latency_us=NOMINAL_LATENCY_US,
        rows_read_out=rows_read_out,
    )


def working_calibration(
    calibration: RigCalibration | None,
    rs: CameraIntrinsics,
    gs: CameraIntrinsics,
    timing: TimingCalibration,
) -> RigCalibration:
    """``calibration`` with every missing part replaced by the nominal ``rs``/``gs``/``timing``.

    ``rs`` and ``gs`` are :func:`nominal_intrinsics` of the cameras, ``timing`` a
    :func:`nominal_timing`; without a calibration the id is ``uncalibrated``.
    """
    if calibration is None:
        calibration = RigCalibration(UNCALIBRATED_ID, "", "nominal", None, None, None, None)
    return replace(
        calibration,
        rs=calibration.rs or rs,
        gs=calibration.gs or gs,
        homography_gs_to_rs=calibration.homography_gs_to_rs or nominal_homography(gs.width_px),
        timing=calibration.timing or timing,
    )
