"""LED timing calibration against the simulator's truth (offline renders, exact LED)."""

from __future__ import annotations

import pytest

from calibration.led_timing import (
    TimingCalibrationError,
    band_centroid_row,
    fit_gs,
    fit_timing,
    frame_brightness,
    plan_sweep,
)
from firmware_protocol.schedule import Capabilities, validate_schedule
from rig.backends.sim.led import LedConfig
from rig.backends.sim.render import (
    GS_CAMERA_DEFAULT,
    RS_CAMERA_DEFAULT,
    Camera,
    render_gs,
    render_rs,
)
from rig.backends.sim.scene import SceneConfig, build_scene
from rig.backends.sim.trajectory import trajectory_from_config

TRUE_TAU_US, TRUE_L_RS_US, TRUE_L_GS_US = 37.3, 83.0, 41.0  # not the simulator defaults
E_RS_US, E_GS_US, PULSE_US = 2000.0, 1000.0, 200.0
PERIOD_US = 1e6 / 30
CAPS = Capabilities(10_000_000, 10, 8, 16, True, 2, 3)


def _sweep_samples():
    # A diffuser panel in front of both cameras carries the LED (fills the view).
    scene = build_scene(SceneConfig(led=LedConfig(centre_m=(0.0, 0.0, 1.0), radius_m=3.0)))
    trajectory = trajectory_from_config({"kind": "static"})
    rs_cam, gs_cam = Camera(RS_CAMERA_DEFAULT), Camera(GS_CAMERA_DEFAULT)
    steps = plan_sweep(
        fps=30.0,
        tick_hz=CAPS.tick_hz,
        rows=400,
        line_time_guess_us=40.0,
        rs_latency_guess_us=60.0,
        gs_latency_guess_us=25.0,
        rs_exposure_us=E_RS_US,
        gs_exposure_us=E_GS_US,
        pulse_us=PULSE_US,
    )
    for step in steps:
        assert validate_schedule(step.schedule, CAPS) is None
    dark = scene.with_led_on_intervals([])
    dark_rs = render_rs(dark, trajectory, rs_cam, TRUE_L_RS_US, TRUE_TAU_US, E_RS_US)
    rs_samples, gs_samples = [], []
    frame = 0
    for step in steps:
        dark_gs = render_gs(dark, trajectory, gs_cam, step.gs_offset_us + TRUE_L_GS_US, E_GS_US)
        for delay, role in zip(step.led_delays_us, step.roles, strict=True):
            frame += 1
            t_rs = frame * PERIOD_US  # each frame its own time, so its own sensor noise
            lit = scene.with_led_on_intervals([(t_rs + delay, t_rs + delay + PULSE_US)])
            if role == "rs":  # render only what each delay was planned for (test speed)
                rs = render_rs(lit, trajectory, rs_cam, t_rs + TRUE_L_RS_US, TRUE_TAU_US, E_RS_US)
                row = band_centroid_row(rs, dark_rs)
                if row is not None:
                    rs_samples.append((delay, row))
            else:
                gs_start = t_rs + step.gs_offset_us + TRUE_L_GS_US
                gs = render_gs(lit, trajectory, gs_cam, gs_start, E_GS_US)
                gs_samples.append((delay - step.gs_offset_us, frame_brightness(gs, dark_gs)))
    return rs_samples, gs_samples


def test_sweep_recovers_the_true_timing() -> None:
    rs_samples, gs_samples = _sweep_samples()
    result = fit_timing(rs_samples, gs_samples, PULSE_US, E_RS_US)
    assert result.rs_samples >= 20
    assert abs(result.line_time_us - TRUE_TAU_US) / TRUE_TAU_US < 0.002
    assert abs(result.rs_latency_us - TRUE_L_RS_US) < 5.0
    assert abs(result.gs_latency_us - TRUE_L_GS_US) < 5.0
    assert abs(result.gs_exposure_us - E_GS_US) < 10.0
    assert result.line_time_uncertainty_us < 0.01 * TRUE_TAU_US
    assert result.rs_residual_rms_rows < 0.5
    assert 0 < result.gs_latency_uncertainty_us < 5.0
    assert abs(result.gs_latency_us - TRUE_L_GS_US) < 3 * result.gs_latency_uncertainty_us + 0.5


def test_led_never_seen_is_a_clear_error() -> None:
    with pytest.raises(TimingCalibrationError, match="LED band"):
        fit_timing([], [(float(d), 0.0) for d in range(20)], PULSE_US, E_RS_US)
    with pytest.raises(TimingCalibrationError, match="GS camera never saw the LED"):
        fit_gs([float(d) for d in range(20)], [0.0] * 20, PULSE_US)


def test_sweep_that_cannot_fit_the_frame_is_refused() -> None:
    with pytest.raises(TimingCalibrationError, match="lower the frame rate"):
        plan_sweep(
            fps=90.0,
            tick_hz=CAPS.tick_hz,
            rows=400,
            line_time_guess_us=40.0,
            rs_latency_guess_us=60.0,
            gs_latency_guess_us=25.0,
            rs_exposure_us=2000.0,
            gs_exposure_us=1000.0,
        )
