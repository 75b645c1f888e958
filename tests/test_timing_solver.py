"""The anchor timing solver: row mapping, the timing model, schedules and every refusal."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given
from hypothesis import strategies as st

from calibration.model import TimingCalibration
from calibration.timing_model import (
    OutputGeometry,
    ReadoutDirection,
    anchor_from_trigger_times,
    anchor_row_from_delay,
    gs_delay_for_row_us,
    output_row_to_sensor_row,
    sensor_row_to_output_row,
)
from capture_sessions import timing as timing_module
from capture_sessions.timing import (
    InfeasiblePlanError,
    SessionTiming,
    TimingPlan,
    plan_timing,
)
from firmware_protocol.messages import Channel, GsMode, NackCode
from firmware_protocol.schedule import (
    Capabilities,
    ScheduleViolation,
    frame_edges,
    validate_schedule,
)

CAPS = Capabilities(
    tick_hz=10_000_000,
    min_pulse_ticks=10,
    max_gs_offsets=8,
    max_led_pulses=16,
    has_led=True,
    strobe_inputs=2,
    trigger_channels=3,
)
TICK_US = 0.1
CAL = TimingCalibration(
    line_time_us=14.8,
    rs_latency_us=60.0,
    gs_latency_us=25.0,
    rows_read_out=1080,
)
E_RS_US = 2_000.0
E_GS_US = 1_000.0
START_TICKS = 123_456_789


def geometry(**overrides: object) -> OutputGeometry:
    """1920x1080 RS image, full frame, no resize; override any field."""
    fields = {
        "sensor_width": 1920,
        "sensor_height": 1080,
        "crop_x": 0,
        "crop_y": 0,
        "crop_width": 1920,
        "crop_height": 1080,
        "output_width": 1920,
        "output_height": 1080,
    }
    return OutputGeometry(**{**fields, **overrides})


IDENTITY = geometry()
# 1920x1080 -> centre crop 1080x1080 -> 300x300 (the REAL-style dataset image).
SQUARE_300 = geometry(crop_x=420, crop_width=1080, output_width=300, output_height=300)


def session(anchors: tuple[float, ...], **overrides: object) -> SessionTiming:
    fields = {"fps": 30.0, "rs_exposure_us": E_RS_US, "gs_exposure_us": E_GS_US}
    return SessionTiming(anchor_fractions=anchors, **{**fields, **overrides})


def refusal(
    anchors: tuple[float, ...],
    cal: TimingCalibration = CAL,
    geom: OutputGeometry = IDENTITY,
    caps: Capabilities = CAPS,
    **overrides: object,
) -> InfeasiblePlanError:
    with pytest.raises(InfeasiblePlanError) as info:
        plan_timing(session(anchors, **overrides), cal, geom, caps)
    return info.value


# --- Row mapping -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("geom", "row_output", "row_sensor"),
    [
        (IDENTITY, 0.0, 0.0),
        (IDENTITY, 539.5, 539.5),
        (IDENTITY, 1079.0, 1079.0),
        # Crop rows 100..699, no resize: output row 0 is image row 100.
        (geometry(crop_y=100, crop_height=600, output_height=600), 0.0, 100.0),
        (geometry(crop_y=100, crop_height=600, output_height=600), 599.0, 699.0),
        # 1080 crop rows -> 300 output rows, 3.6 crop rows per output row, pixel centres.
        (SQUARE_300, 0.0, 1.3),
        (SQUARE_300, 149.5, 539.5),
        (SQUARE_300, 299.0, 1077.7),
        # Sensor mounted upside down: image row 1079 is read first.
        (geometry(readout_direction=ReadoutDirection.BOTTOM_UP), 0.0, 1079.0),
        (geometry(readout_direction=ReadoutDirection.BOTTOM_UP), 1079.0, 0.0),
        # Output flipped upside down relative to the crop.
        (geometry(flip_vertical=True), 0.0, 1079.0),
        (geometry(flip_vertical=True), 200.0, 879.0),
        # Flip and bottom-up readout cancel.
        (
            geometry(flip_vertical=True, readout_direction=ReadoutDirection.BOTTOM_UP),
            200.0,
            200.0,
        ),
        # Binning 2: 540 image rows, image row y spans sensor rows 2y and 2y+1.
        (geometry(sensor_height=540, crop_height=540, output_height=540, binning=2), 0.0, 0.5),
        (geometry(sensor_height=540, crop_height=540, output_height=540, binning=2), 539.0, 1078.5),
        # A windowed mode: 20 rows read out before the delivered image starts.
        (geometry(first_sensor_row=20), 10.0, 30.0),
    ],
)
def test_output_row_maps_to_sensor_row(
    geom: OutputGeometry, row_output: float, row_sensor: float
) -> None:
    assert output_row_to_sensor_row(row_output, geom) == pytest.approx(row_sensor, abs=1e-9)
    assert sensor_row_to_output_row(row_sensor, geom) == pytest.approx(row_output, abs=1e-9)


geometries = st.builds(
    OutputGeometry,
    sensor_width=st.integers(1, 4000),
    sensor_height=st.integers(1, 4000),
    crop_x=st.integers(-100, 4000),
    crop_y=st.integers(-100, 4000),
    crop_width=st.integers(1, 4000),
    crop_height=st.integers(1, 4000),
    output_width=st.integers(1, 4000),
    output_height=st.integers(1, 4000),
    binning=st.integers(1, 4),
    flip_vertical=st.booleans(),
    readout_direction=st.sampled_from(ReadoutDirection),
    first_sensor_row=st.integers(0, 200),
)
rows = st.floats(-100.0, 20_000.0, allow_nan=False)


@given(geometries, rows)
def test_output_to_sensor_round_trip(geom: OutputGeometry, row: float) -> None:
    assert sensor_row_to_output_row(output_row_to_sensor_row(row, geom), geom) == pytest.approx(
        row, abs=1e-6
    )


@given(geometries, rows)
def test_sensor_to_output_round_trip(geom: OutputGeometry, row: float) -> None:
    assert output_row_to_sensor_row(sensor_row_to_output_row(row, geom), geom) == pytest.approx(
        row, abs=1e-6
    )


# --- Timing model ------------------------------------------------------------------------


def test_delay_formula_matches_mid_exposures() -> None:
    k = 539.5
    d = gs_delay_for_row_us(k, CAL, E_RS_US, E_GS_US)
    assert d == pytest.approx(60.0 - 25.0 + 500.0 + k * 14.8)
    # m_rs(k) = m_gs with t_rs = 0 and t_gs = d (docs/timing-model.md, Anchor formula).
    m_rs = CAL.rs_latency_us + k * CAL.line_time_us + E_RS_US / 2
    m_gs = d + CAL.gs_latency_us + E_GS_US / 2
    assert m_rs == pytest.approx(m_gs)


@given(st.floats(-2_000.0, 3_000.0), st.floats(1.0, 30_000.0), st.floats(1.0, 30_000.0))
def test_delay_and_anchor_row_are_inverses(k: float, e_rs: float, e_gs: float) -> None:
    d = gs_delay_for_row_us(k, CAL, e_rs, e_gs)
    assert anchor_row_from_delay(d, CAL, e_rs, e_gs) == pytest.approx(k, abs=1e-6)


def test_anchor_at_row_zero_can_need_a_negative_delay() -> None:
    # L_gs = 700 us > L_rs + (E_rs - E_gs)/2 = 560 us: the GS must fire before the RS.
    cal = dataclasses.replace(CAL, gs_latency_us=700.0)
    assert gs_delay_for_row_us(0.0, cal, E_RS_US, E_GS_US) == pytest.approx(-140.0)
    plan = plan_timing(session((0.0,)), cal, IDENTITY, CAPS)
    assert plan.schedule.gs_offsets_ticks == (-1_400,)
    assert validate_schedule(plan.schedule, CAPS) is None
    sensor_rows = achieved_sensor_rows(plan, cal, IDENTITY, frames=3)
    assert sensor_rows == pytest.approx([0.0] * 3, abs=1e-9)


def test_anchor_from_trigger_times() -> None:
    d = gs_delay_for_row_us(539.5, CAL, E_RS_US, E_GS_US)
    k, row_output = anchor_from_trigger_times(
        1_000.0, 1_000.0 + d, CAL, E_RS_US, E_GS_US, SQUARE_300
    )
    assert k == pytest.approx(539.5)
    assert row_output == pytest.approx(149.5)


# --- Plans -------------------------------------------------------------------------------


def achieved_sensor_rows(
    plan: TimingPlan, cal: TimingCalibration, geom: OutputGeometry, frames: int
) -> list[float]:
    """The anchor row implied by each GS edge the schedule produces, frame by frame."""
    result = []
    for f in range(frames):
        edges = frame_edges(plan.schedule, START_TICKS, f)
        (rs,) = [e for e in edges if e.channel == Channel.RS]
        for gs in (e for e in edges if e.channel == Channel.GS):
            k, _ = anchor_from_trigger_times(
                rs.device_time_ticks * TICK_US,
                gs.device_time_ticks * TICK_US,
                cal,
                E_RS_US,
                E_GS_US,
                geom,
            )
            assert k == pytest.approx(plan.anchors[gs.slot].anchor_row_sensor_commanded, abs=1e-6)
            result.append(k)
    return result


def test_single_anchor_plan() -> None:
    plan = plan_timing(session((0.5,)), CAL, SQUARE_300, CAPS, "imx378-test")
    assert plan.mode == "per_frame"
    assert plan.schedule.rs_period_ticks == 333_333
    assert plan.schedule.rs_pulse_ticks == 1_000 and plan.schedule.gs_pulse_ticks == 1_000
    assert plan.frame_period_us == pytest.approx(33_333.3)
    assert plan.readout_us == pytest.approx(60.0 + 1079 * 14.8 + 2_000.0)
    (anchor,) = plan.anchors
    assert anchor.anchor_row_output == pytest.approx(149.5)
    assert anchor.anchor_row_image == pytest.approx(539.5)
    assert anchor.anchor_row_sensor == pytest.approx(539.5)
    assert anchor.gs_delay_us_exact == pytest.approx(535.0 + 539.5 * 14.8)
    assert anchor.gs_offset_ticks == round(anchor.gs_delay_us_exact * 10)
    assert anchor.gs_delay_us_commanded == pytest.approx(anchor.gs_offset_ticks * TICK_US)
    assert validate_schedule(plan.schedule, CAPS) is None
    assert "per_frame" in plan.describe() and "imx378-test" in plan.describe()


@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=3, unique=True))
def test_commanded_row_within_half_a_tick(fractions: list[float]) -> None:
    plan = plan_timing(session(tuple(fractions), mode="round_robin"), CAL, SQUARE_300, CAPS)
    assert validate_schedule(plan.schedule, CAPS) is None
    half_tick_rows = 0.5 * TICK_US / CAL.line_time_us
    for anchor in plan.anchors:
        error = abs(anchor.anchor_row_sensor_commanded - anchor.anchor_row_sensor)
        assert error <= half_tick_rows + 1e-9


def test_auto_picks_per_frame_when_anchors_fit_one_frame() -> None:
    # Rows 0 and 1079 are 15.97 ms apart, the wrap to the next frame 17.36 ms: both >= 8 ms.
    plan = plan_timing(session((1.0, 0.0)), CAL, IDENTITY, CAPS)
    assert plan.mode == "per_frame" and plan.schedule.gs_mode == GsMode.PER_FRAME
    assert [a.anchor_fraction for a in plan.anchors] == [0.0, 1.0]  # sorted by delay
    assert [a.slot for a in plan.anchors] == [0, 1]
    offsets = plan.schedule.gs_offsets_ticks
    assert list(offsets) == sorted(offsets)
    assert validate_schedule(plan.schedule, CAPS) is None
    rows = achieved_sensor_rows(plan, CAL, IDENTITY, frames=4)
    assert rows == pytest.approx([0.0, 1079.0] * 4, abs=0.5 * TICK_US / CAL.line_time_us)


def test_auto_picks_round_robin_when_anchors_are_too_close() -> None:
    # Rows 0, 539.5 and 1079 trigger the GS 7.98 ms apart: below the 8 ms GS interval.
    plan = plan_timing(session((0.0, 0.5, 1.0)), CAL, IDENTITY, CAPS)
    assert plan.mode == "round_robin" and plan.schedule.gs_mode == GsMode.ROUND_ROBIN
    assert [a.anchor_fraction for a in plan.anchors] == [0.0, 0.5, 1.0]  # given order
    assert validate_schedule(plan.schedule, CAPS) is None
    rows = achieved_sensor_rows(plan, CAL, IDENTITY, frames=6)
    assert rows == pytest.approx([0.0, 539.5, 1079.0] * 2, abs=0.5 * TICK_US / CAL.line_time_us)


def test_per_frame_slots_follow_delay_not_request_order() -> None:
    # With the output flipped, anchor 0 (top of the output) is the last row read out.
    geom = dataclasses.replace(SQUARE_300, flip_vertical=True)
    plan = plan_timing(session((0.0, 1.0)), CAL, geom, CAPS)
    assert plan.mode == "per_frame"
    assert [(a.slot, a.anchor_fraction) for a in plan.anchors] == [(0, 1.0), (1, 0.0)]
    assert plan.anchors[1].anchor_row_sensor == pytest.approx(1077.7)
    assert validate_schedule(plan.schedule, CAPS) is None


def test_end_to_end_output_rows_through_frame_edges() -> None:
    plan = plan_timing(session((0.0, 0.25, 0.5)), CAL, SQUARE_300, CAPS)
    assert plan.mode == "round_robin"
    for f in range(6):
        edges = frame_edges(plan.schedule, START_TICKS, f)
        (rs,) = [e for e in edges if e.channel == Channel.RS]
        (gs,) = [e for e in edges if e.channel == Channel.GS]
        assert gs.slot == f % 3
        _, row_output = anchor_from_trigger_times(
            rs.device_time_ticks * TICK_US,
            gs.device_time_ticks * TICK_US,
            CAL,
            E_RS_US,
            E_GS_US,
            SQUARE_300,
        )
        requested = plan.anchors[gs.slot].anchor_row_output
        # Half a tick is 0.0034 sensor rows, i.e. under 0.001 output rows here.
        assert row_output == pytest.approx(requested, abs=1e-3)


# --- Refusals ----------------------------------------------------------------------------


def test_refuses_fraction_outside_unit_interval() -> None:
    error = refusal((0.5, 1.2))
    assert "1.2" in str(error) and "[0, 1]" in str(error)
    assert error.nearest == {"anchor_fraction": 1.0}
    assert isinstance(error, ValueError)


def test_refuses_crop_beyond_the_sensor() -> None:
    geom = geometry(crop_y=600, crop_height=600, output_height=600)  # rows 600..1199 of 1080
    error = refusal((1.0,), geom=geom)
    message = str(error)
    assert "1199.0" in message and "1080 rows" in message and "crop_y 480" in message
    assert error.nearest == {"anchor_fraction": 0.8, "crop_y": 480}
    plan_timing(session((0.8,)), CAL, geom, CAPS)
    plan_timing(session((1.0,)), CAL, dataclasses.replace(geom, crop_y=480), CAPS)


def test_refuses_row_beyond_the_rows_read_out() -> None:
    geom = geometry(first_sensor_row=100)  # image row 1079 would be readout row 1179 of 1080
    error = refusal((1.0,), geom=geom)
    assert "1179.0" in str(error) and "1080 rows read out" in str(error)
    assert error.nearest == {"anchor_fraction": 0.9}
    plan_timing(session((0.9,)), CAL, geom, CAPS)


def test_refuses_frame_period_too_short() -> None:
    error = refusal((0.5,), fps=60.0)
    message = str(error)
    # 0.06 + 1079 * 0.0148 + 2 + 0.5 = 18.53 ms needed, 16.67 ms available.
    assert "16.67 ms" in message and "18.53 ms" in message and "53.96 fps" in message
    assert error.nearest == {"fps": 53.96, "rs_exposure_us": 137}
    plan_timing(session((0.5,), fps=53.96), CAL, IDENTITY, CAPS)
    plan_timing(session((0.5,), fps=60.0, rs_exposure_us=137), CAL, IDENTITY, CAPS)


def test_refuses_non_positive_frame_rate() -> None:
    error = refusal((0.5,), fps=0.0)
    assert "0 fps" in str(error) and error.nearest == {"fps": 53.96}


@pytest.mark.parametrize("name", ["rs_exposure_us", "gs_exposure_us"])
@pytest.mark.parametrize("value", [0.0, -5.0])
def test_refuses_non_positive_exposure(name: str, value: float) -> None:
    error = refusal((0.5,), **{name: value})
    assert name in str(error) and f"{value:g} us" in str(error) and "positive" in str(error)
    assert error.nearest == {name: TICK_US}


def test_refuses_gs_exposure_longer_than_its_trigger_interval() -> None:
    error = refusal((0.5,), gs_exposure_us=9_000.0)
    assert "9 ms" in str(error) and "8 ms" in str(error)
    assert error.nearest == {"gs_exposure_us": 8_000.0}
    plan_timing(session((0.5,), gs_exposure_us=8_000.0), CAL, IDENTITY, CAPS)


def test_refuses_gs_delay_beyond_the_frame_period() -> None:
    # A GS camera with 40 ms trigger latency: row 0 needs d = 60 - 40000 + 500 = -39.44 ms.
    cal = dataclasses.replace(CAL, gs_latency_us=40_000.0)
    error = refusal((0.0,), cal=cal)
    message = str(error)
    assert "-39.44 ms" in message and "33.33 ms frame period at 30 fps" in message
    assert "0.39" in message and "25.35 fps" in message
    # |d| < P needs row > (39440 - 33333.2) / 14.8 = 412.6, i.e. fraction > 0.3824.
    assert error.nearest == {"anchor_fraction": 0.39, "fps": 25.35}
    plan_timing(session((0.39,)), cal, IDENTITY, CAPS)
    plan = plan_timing(session((0.0,), fps=25.35), cal, IDENTITY, CAPS)
    assert plan.schedule.gs_offsets_ticks == (-394_400,)


def test_refuses_more_anchors_than_the_mcu_takes() -> None:
    caps = dataclasses.replace(CAPS, max_gs_offsets=2)
    error = refusal((0.0, 0.5, 1.0), caps=caps)
    assert "3 anchors" in str(error) and "at most 2" in str(error)
    assert error.nearest == {"anchor_count": 2}


def test_refuses_duplicate_anchors() -> None:
    error = refusal((0.5, 0.0, 0.5))
    assert "0.5" in str(error) and "more than once" in str(error)
    assert error.nearest == {"anchor_fractions": (0.5, 0.0)}


def test_refuses_no_anchors() -> None:
    assert refusal(()).nearest == {"anchor_fractions": (0.5,)}


def test_refuses_per_frame_anchors_closer_than_gs_interval() -> None:
    error = refusal((0.0, 0.5, 1.0), mode="per_frame")
    message = str(error)
    # 539.5 rows * 14.8 us = 7.985 ms < 8 ms; 8 ms is 540.5 rows = 0.501 of 1079 rows.
    assert "7.985 ms" in message and "8 ms" in message and "round_robin" in message
    assert error.nearest == {"mode": "round_robin", "anchor_spacing_fraction": 0.501}
    plan_timing(session((0.0, 0.501), mode="per_frame"), CAL, IDENTITY, CAPS)


def test_refuses_per_frame_wrap_to_next_frame_too_close() -> None:
    # Rows 0 and 1079 are 15.97 ms apart (>= 15 ms), but at 33 fps the last GS trigger of a
    # frame and the first of the next are 30.30 - 15.97 = 14.33 ms apart.
    error = refusal((0.0, 1.0), mode="per_frame", fps=33.0, gs_min_trigger_interval_us=15_000.0)
    message = str(error)
    assert "14.33 ms" in message and "15 ms" in message and "32.29 fps" in message
    assert error.nearest == {"fps": 32.29}  # round robin has the same gap: not offered
    plan_timing(
        session((0.0, 1.0), mode="per_frame", fps=32.29, gs_min_trigger_interval_us=15_000.0),
        CAL,
        IDENTITY,
        CAPS,
    )


def test_refuses_round_robin_triggers_closer_than_gs_interval() -> None:
    # Frame period 33.33 ms + offset difference -15.97 ms = 17.36 ms < 20 ms.
    error = refusal((0.0, 1.0), gs_min_trigger_interval_us=20_000.0)
    message = str(error)
    assert "round_robin" in message and "17.36 ms" in message and "20 ms" in message
    assert "27.8 fps" in message
    assert error.nearest == {"fps": 27.8}
    plan = plan_timing(
        session((0.0, 1.0), fps=27.8, gs_min_trigger_interval_us=20_000.0), CAL, IDENTITY, CAPS
    )
    assert plan.mode == "round_robin"


def test_refuses_pulse_below_the_mcu_minimum() -> None:
    error = refusal((0.5,), rs_pulse_us=0.5)
    assert "0.5 us" in str(error) and "1 us" in str(error)
    assert error.nearest == {"rs_pulse_us": 1.0}


def test_refuses_gs_pulse_as_long_as_the_gs_interval() -> None:
    error = refusal((0.5,), gs_pulse_us=8_000.0)
    assert "8 ms" in str(error) and "7999" in str(error)
    assert error.nearest == {"gs_pulse_us": 7_999.0}


def test_refuses_schedule_the_mcu_would_reject(monkeypatch: pytest.MonkeyPatch) -> None:
    violation = ScheduleViolation(NackCode.GS_OFFSET_OUT_OF_RANGE, 0, 400_000, 333_332)
    monkeypatch.setattr(timing_module, "validate_schedule", lambda schedule, caps: violation)
    error = refusal((0.5,))
    assert violation.describe() in str(error) and error.nearest == {}


def test_bad_configuration_values_raise_value_error() -> None:
    with pytest.raises(ValueError, match="mode"):
        session((0.5,), mode="sometimes")
    with pytest.raises(ValueError, match="binning"):
        geometry(binning=0)
    with pytest.raises(ValueError, match="line_time_us"):
        dataclasses.replace(CAL, line_time_us=0.0)
