"""Running the LED timing sweep on the rig (``rig calibrate timing --live``).

The daemon drives the MCU through the schedules of :func:`calibration.led_timing.plan_sweep`,
collects both cameras' frames through a frame tap, attributes each frame to the LED
delay of its RS frame, fits the timing, and then verifies it: an anchor is commanded with
the fitted timing and an LED pulse fired at the GS mid-exposure must light the anchor row.
"""

from __future__ import annotations

import contextlib
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from calibration.led_timing import (
    TimingCalibrationError,
    TimingResult,
    band_centroid_row,
    fit_timing,
    frame_brightness,
    plan_sweep,
)
from calibration.model import TimingCalibration
from calibration.timing_model import gs_delay_for_row_us, image_row_to_readout_row
from firmware_protocol.messages import GsMode, SetSchedule
from rig.backends.base import Frame

if TYPE_CHECKING:
    from rig.daemon.daemon import RigDaemon

SETTLE_FRAMES = 2  # frames after a START before the LED delays are trusted


class FrameTap:
    """A bounded queue the daemon's camera readers feed while a calibration runs."""

    def __init__(self, size: int = 4096) -> None:
        self._queue: queue.Queue[tuple[str, Frame]] = queue.Queue(size)

    def __call__(self, camera: str, frame: Frame) -> None:
        """Called by a camera reader for every frame; drops when full."""
        with contextlib.suppress(queue.Full):
            self._queue.put_nowait((camera, frame))

    def drain(self) -> list[tuple[str, Frame]]:
        """Everything queued so far."""
        items = []
        while True:
            try:
                items.append(self._queue.get_nowait())
            except queue.Empty:
                return items


@dataclass(frozen=True)
class SweepOutcome:
    """The fit, the verification and the raw samples (for the report)."""

    result: TimingResult
    verify_anchor_row: float
    verify_measured_row: float | None
    rs_samples: list[tuple[float, float]]
    gs_samples: list[tuple[float, float]]


def _run_schedule(
    daemon: RigDaemon, tap: FrameTap, schedule: SetSchedule, frames: int
) -> tuple[int, list[tuple[str, Frame]]]:
    """Run ``schedule`` for ``frames`` RS periods; return its start ticks and the frames."""
    sync = daemon.sync
    tap.drain()
    start = sync.run_schedule(schedule)
    period_s = schedule.rs_period_ticks / sync.info.capabilities.tick_hz
    time.sleep(0.1 + (frames + 2) * period_s + 0.15)
    sync.stop()
    time.sleep(0.1)
    return start, tap.drain()


def _frame_index(
    daemon: RigDaemon, frame: Frame, start_ticks: int, schedule: SetSchedule, latency_us: float
) -> int | None:
    tick_us = 1e6 / daemon.sync.info.capabilities.tick_hz
    device_us = daemon.sync.device_us_at(frame.host_time_ns)
    if device_us is None:
        return None
    period_us = schedule.rs_period_ticks * tick_us
    return round((device_us - latency_us - start_ticks * tick_us) / period_us)


def _sensor_row(daemon: RigDaemon, image_row: float | None) -> float | None:
    """Readout-order row of an image row (a bottom-up sensor reads the last image row first)."""
    if image_row is None:
        return None
    sensor = daemon.rs_sensor
    return image_row_to_readout_row(image_row, sensor.height, sensor.readout_direction)


def _mean_frames(frames: list[Frame]) -> np.ndarray:
    return np.mean([f.image.astype(np.float64) for f in frames], axis=0)


def run_led_sweep(
    daemon: RigDaemon,
    tap: FrameTap,
    *,
    pulse_us: float = 200.0,
    progress: Callable[[str], None] = lambda _: None,
) -> SweepOutcome:
    """Sweep, fit and verify; TimingCalibrationError when the LED is not seen."""
    sync = daemon.sync
    caps = sync.info.capabilities
    guess: TimingCalibration = daemon.calibration.timing
    cams = daemon.config.cameras
    fps = daemon.config.capture.fps
    e_rs, e_gs = cams.rs.exposure_us, cams.gs.exposure_us
    rows = daemon.rs_sensor.rows_read_out
    steps = plan_sweep(
        fps=fps,
        tick_hz=caps.tick_hz,
        rows=rows,
        line_time_guess_us=guess.line_time_us,
        rs_latency_guess_us=guess.rs_latency_us,
        gs_latency_guess_us=guess.gs_latency_us,
        rs_exposure_us=e_rs,
        gs_exposure_us=e_gs,
        pulse_us=pulse_us,
    )
    ticks_per_us = caps.tick_hz / 1e6
    period_ticks = round(1e6 / fps * ticks_per_us)
    gs_offset_ticks = steps[0].schedule.gs_offsets_ticks[0]
    dark_schedule = SetSchedule(
        period_ticks,
        round(100 * ticks_per_us),
        round(100 * ticks_per_us),
        0,
        GsMode.PER_FRAME,
        1,
        0,
        0,
        (gs_offset_ticks,),
        (),
    )
    progress("dark frames")
    _, dark_frames = _run_schedule(daemon, tap, dark_schedule, 8)
    dark = {name: _mean_frames([f for n, f in dark_frames if n == name]) for name in ("rs", "gs")}
    rs_samples: list[tuple[float, float]] = []
    gs_samples: list[tuple[float, float]] = []
    for number, step in enumerate(steps, 1):
        progress(f"sweep step {number}/{len(steps)}")
        n = step.schedule.led_count
        start, frames = _run_schedule(daemon, tap, step.schedule, SETTLE_FRAMES + n)
        for name, frame in frames:
            # Exposure start after the RS edge: the GS also waits for its own offset.
            latency = (
                guess.rs_latency_us if name == "rs" else step.gs_offset_us + guess.gs_latency_us
            )
            f = _frame_index(daemon, frame, start, step.schedule, latency)
            if f is None or f < SETTLE_FRAMES:
                continue
            delay = step.led_delays_us[f % n]
            if name == "rs":
                row = _sensor_row(daemon, band_centroid_row(frame.image, dark["rs"]))
                if row is not None:
                    rs_samples.append((delay, row))
            else:
                gs_samples.append(
                    (delay - step.gs_offset_us, frame_brightness(frame.image, dark["gs"]))
                )
    result = fit_timing(rs_samples, gs_samples, pulse_us, e_rs)
    progress("verifying")
    anchor_row, measured = _verify(daemon, tap, result, pulse_us, dark["rs"], rows)
    return SweepOutcome(result, anchor_row, measured, rs_samples, gs_samples)


def _verify(
    daemon: RigDaemon,
    tap: FrameTap,
    result: TimingResult,
    pulse_us: float,
    dark_rs: np.ndarray,
    rows: int,
) -> tuple[float, float | None]:
    """Command the middle anchor with the fitted timing; fire the LED at the GS mid-exposure."""
    caps = daemon.sync.info.capabilities
    ticks_per_us = caps.tick_hz / 1e6
    e_rs = daemon.config.cameras.rs.exposure_us
    e_gs = result.gs_exposure_us
    fitted = TimingCalibration(
        result.line_time_us, result.rs_latency_us, result.gs_latency_us, rows
    )
    anchor_row = (rows - 1) / 2
    delay_us = gs_delay_for_row_us(anchor_row, fitted, e_rs, e_gs)
    gs_mid_us = delay_us + result.gs_latency_us + e_gs / 2
    led_us = gs_mid_us - pulse_us / 2  # pulse centred on the GS mid-exposure
    period_ticks = round(1e6 / daemon.config.capture.fps * ticks_per_us)
    schedule = SetSchedule(
        period_ticks,
        round(100 * ticks_per_us),
        round(100 * ticks_per_us),
        round(pulse_us * ticks_per_us),
        GsMode.PER_FRAME,
        1,
        1,
        0,
        (round(delay_us * ticks_per_us),),
        (round(led_us * ticks_per_us),),
    )
    _, frames = _run_schedule(daemon, tap, schedule, 6)
    measured = [
        _sensor_row(daemon, band_centroid_row(f.image, dark_rs))
        for name, f in frames
        if name == "rs"
    ]
    measured = [m for m in measured if m is not None]
    if not measured:
        raise TimingCalibrationError("verification: the LED band was not seen on the RS camera")
    return anchor_row, float(np.median(measured))
