"""RS/GS timing calibration with the MCU's LED.

See docs/timing-model.md, "Timing calibration with the LED".

The MCU fires an LED pulse of width ``w`` at a swept delay after each RS trigger; a
diffuser panel in front of both cameras shows it.

- RS: row ``r`` is exposed over ``[L_rs + r*tau, L_rs + r*tau + E_rs]`` after its trigger,
  so the lit band's intensity over rows is a trapezoid whose centroid row ``r_c`` obeys
  ``d + w/2 = L_rs + r_c*tau + E_rs/2``. A line fit of ``d + w/2 - E_rs/2`` against
  ``r_c`` over the sweep gives ``tau`` (slope) and ``L_rs`` (intercept).
- GS: the frame's LED brightness against the delay after the GS trigger is a trapezoid;
  its 50 % rising point is ``L_gs - w/2`` and its 50 % width is ``E_gs``.

This module plans the sweep (MCU schedules) and analyses the frames; the daemon runs it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_protocol.messages import MAX_LED_PULSES, SetSchedule
from firmware_protocol.schedule import build_schedule

TRIGGER_PULSE_US = 100.0  # RS and GS trigger pulse width of the sweep's schedules


class TimingCalibrationError(ValueError):
    """The sweep's frames do not support a fit; the message says what to check."""


@dataclass(frozen=True)
class TimingResult:
    """Fitted timing with one-sigma uncertainties, all microseconds."""

    line_time_us: float
    line_time_uncertainty_us: float
    rs_latency_us: float
    rs_latency_uncertainty_us: float
    gs_latency_us: float
    gs_latency_uncertainty_us: float
    gs_exposure_us: float
    gs_exposure_uncertainty_us: float
    rs_samples: int
    gs_samples: int
    rs_residual_rms_rows: float


@dataclass(frozen=True)
class SweepStep:
    """One MCU schedule of the sweep: LED delays (us after the RS edge), one per frame.

    ``roles`` says what each delay was planned for ("rs": a band inside the RS frame,
    "gs": a point of the GS trapezoid); every frame may still be used for both.
    """

    schedule: SetSchedule
    led_delays_us: tuple[float, ...]
    roles: tuple[str, ...]
    gs_offset_us: float


def plan_sweep(
    *,
    fps: float,
    tick_hz: int,
    rows: int,
    line_time_guess_us: float,
    rs_latency_guess_us: float,
    gs_latency_guess_us: float,
    rs_exposure_us: float,
    gs_exposure_us: float,
    pulse_us: float = 200.0,
    rs_points: int = 32,
    gs_step_us: float = 10.0,
    gs_margin_us: float = 400.0,
) -> list[SweepStep]:
    """The schedules of a sweep: RS delays across the readout, GS delays across its window.

    Guesses only need to be right to within the margins (a few hundred microseconds):
    the fit measures the real values.
    """
    ticks_per_us = tick_hz / 1e6
    period_us = 1e6 / fps
    readout_us = rs_latency_guess_us + (rows - 1) * line_time_guess_us + rs_exposure_us
    # Keep the whole band (E_rs + w long, in rows) inside the frame, 3 rows from each edge.
    half_band_rows = (rs_exposure_us + pulse_us) / (2 * line_time_guess_us) + 3
    if rows < 2 * half_band_rows + rs_points:
        raise TimingCalibrationError(
            f"the LED band spans {2 * half_band_rows:.0f} of the {rows} rows: shorten the RS "
            "exposure or the pulse for timing calibration"
        )
    centre_us = rs_latency_guess_us + rs_exposure_us / 2 - pulse_us / 2
    rs_delays = list(
        np.linspace(
            centre_us + half_band_rows * line_time_guess_us,
            centre_us + (rows - 1 - half_band_rows) * line_time_guess_us,
            rs_points,
        )
    )
    gs_offset_us = period_us / 2  # GS fires mid-period; its window is swept separately
    window_start_us = gs_offset_us + gs_latency_guess_us
    window_end_us = window_start_us + gs_exposure_us + gs_margin_us
    gs_delays = list(np.arange(window_start_us - gs_margin_us, window_end_us, gs_step_us))
    if max(readout_us, window_end_us + pulse_us) >= period_us:
        raise TimingCalibrationError(
            f"the sweep needs {readout_us:.0f} us of RS readout and the GS window up to "
            f"{window_end_us:.0f} us within the {period_us:.0f} us frame period at {fps:g} "
            "fps; lower the frame rate for timing calibration"
        )
    delays = rs_delays + gs_delays
    roles = ["rs"] * len(rs_delays) + ["gs"] * len(gs_delays)
    steps = []
    for start in range(0, len(delays), MAX_LED_PULSES):
        chunk = tuple(delays[start : start + MAX_LED_PULSES])
        schedule = build_schedule(
            tick_hz=tick_hz,
            period_us=period_us,
            rs_pulse_us=TRIGGER_PULSE_US,
            gs_pulse_us=TRIGGER_PULSE_US,
            gs_offsets_us=(gs_offset_us,),
            led_pulse_us=pulse_us,
            led_offsets_us=chunk,
        )
        achieved = tuple(o / ticks_per_us for o in schedule.led_offsets_ticks)
        step_roles = tuple(roles[start : start + len(chunk)])
        gs_offset_achieved_us = schedule.gs_offsets_ticks[0] / ticks_per_us
        steps.append(SweepStep(schedule, achieved, step_roles, gs_offset_achieved_us))
    return steps


def band_centroid_row(frame: np.ndarray, dark: np.ndarray) -> float | None:
    """Intensity-weighted centre row of the lit band (None: no band, or cut by an edge)."""
    profile = _row_profile(frame) - _row_profile(dark)
    noise = 1.4826 * np.median(np.abs(profile - np.median(profile))) + 1e-6
    peak = profile.max()
    if peak < 8 * noise or peak < 1.0:
        return None
    lit = profile > 0.25 * peak
    if lit[0] or lit[-1]:
        return None  # the band is cut by the frame edge: its centroid would be biased
    weights = np.where(lit, profile, 0.0)
    rows = np.arange(len(profile), dtype=np.float64)
    return float((weights * rows).sum() / weights.sum())


def frame_brightness(frame: np.ndarray, dark: np.ndarray) -> float:
    """Mean brightness above the dark frame (DN)."""
    return float(_as_gray(frame).mean() - _as_gray(dark).mean())


def _as_gray(frame: np.ndarray) -> np.ndarray:
    data = frame.astype(np.float64)
    return data.mean(axis=2) if data.ndim == 3 else data


def _row_profile(frame: np.ndarray) -> np.ndarray:
    return _as_gray(frame).mean(axis=1)


def fit_rs(
    delays_us: list[float], centroid_rows: list[float], pulse_us: float, rs_exposure_us: float
) -> tuple[float, float, float, float, float]:
    """(tau, tau sigma, L_rs, L_rs sigma, residual RMS rows) from band centroids."""
    if len(delays_us) < 4:
        raise TimingCalibrationError(
            f"only {len(delays_us)} RS frames showed the LED band (need at least 4): is the "
            "LED in view of the RS camera, powered, and bright enough for the exposure?"
        )
    r = np.asarray(centroid_rows)
    y = np.asarray(delays_us) + pulse_us / 2 - rs_exposure_us / 2
    design = np.column_stack([r, np.ones_like(r)])
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    residual = y - design @ coef
    dof = max(len(r) - 2, 1)
    s2 = float(residual @ residual) / dof
    cov = s2 * np.linalg.inv(design.T @ design)
    tau, latency = float(coef[0]), float(coef[1])
    return (
        tau,
        math.sqrt(cov[0, 0]),
        latency,
        math.sqrt(cov[1, 1]),
        float(np.sqrt(np.mean((residual / tau) ** 2))),
    )


def fit_gs(
    delays_after_gs_us: list[float], brightness: list[float], pulse_us: float
) -> tuple[float, float, float, float]:
    """(L_gs, sigma, E_gs, sigma) from the brightness trapezoid's 50 % crossings."""
    d = np.asarray(delays_after_gs_us)
    b = np.asarray(brightness)
    order = np.argsort(d)
    d, b = d[order], b[order]
    if len(d) < 8 or b.max() <= 0:
        raise TimingCalibrationError(
            "the GS camera never saw the LED: check that the LED is in its view and the "
            "GS trigger works (rig status shows the GS frame rate)"
        )
    plateau = float(np.median(b[b > 0.8 * b.max()]))
    floor = float(np.median(b[b < 0.2 * plateau])) if (b < 0.2 * plateau).any() else 0.0
    half = floor + 0.5 * (plateau - floor)
    above = np.flatnonzero(b > half)
    if len(above) == 0 or above[0] == 0 or above[-1] == len(b) - 1:
        raise TimingCalibrationError(
            "the GS brightness trapezoid is not inside the sweep: the GS latency guess is off "
            "by more than the sweep margin; widen it (gs_margin_us)"
        )
    rise = _crossing(d, b, above[0] - 1, half)
    fall = _crossing(d, b, above[-1], half)
    # Noise from the flat parts (well off the ramps), propagated through the ramp slope.
    span = plateau - floor
    flat = np.concatenate(
        [b[b > floor + 0.98 * span] - plateau, b[b < floor + 0.02 * span] - floor]
    )
    noise_dn = float(np.std(flat)) if len(flat) > 2 else span
    sigma = noise_dn * pulse_us / span * math.sqrt(2)
    return rise + pulse_us / 2, sigma, fall - rise, sigma * math.sqrt(2)


def _crossing(d: np.ndarray, b: np.ndarray, i: int, level: float) -> float:
    """Delay where the polyline through (d[i], b[i]) and (d[i+1], b[i+1]) crosses level."""
    return float(d[i] + (level - b[i]) * (d[i + 1] - d[i]) / (b[i + 1] - b[i]))


def fit_timing(
    rs_samples: list[tuple[float, float]],
    gs_samples: list[tuple[float, float]],
    pulse_us: float,
    rs_exposure_us: float,
) -> TimingResult:
    """Fit from (LED delay after RS edge, band centroid row) and (delay after GS edge, DN)."""
    tau, tau_s, l_rs, l_rs_s, rms = fit_rs(
        [s[0] for s in rs_samples], [s[1] for s in rs_samples], pulse_us, rs_exposure_us
    )
    l_gs, l_gs_s, e_gs, e_gs_s = fit_gs(
        [s[0] for s in gs_samples], [s[1] for s in gs_samples], pulse_us
    )
    return TimingResult(
        tau, tau_s, l_rs, l_rs_s, l_gs, l_gs_s, e_gs, e_gs_s, len(rs_samples), len(gs_samples), rms
    )
