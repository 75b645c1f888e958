"""Anchor timing solver: the MCU schedule that puts the GS mid-exposure on chosen RS rows.

Forward: a session's anchor fractions (on the output image) are mapped back to RS readout
rows and the GS trigger delay of each is solved with the timing model
(:mod:`calibration.timing_model`, explained in ``docs/timing-model.md``), rounded to MCU
ticks and packed into a ``SetSchedule`` (per frame or round robin). Every infeasible
request is refused here, before anything is armed, with the nearest feasible setting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from calibration.model import TimingCalibration
from calibration.timing_model import (
    OutputGeometry,
    anchor_row_from_delay,
    gs_delay_for_row_us,
    image_row_to_sensor_row,
    output_row_to_image_row,
    output_row_to_sensor_row,
)
from firmware_protocol.messages import MAX_GS_OFFSETS, GsMode, SetSchedule
from firmware_protocol.schedule import Capabilities, build_schedule, validate_schedule

US_PER_S = 1_000_000.0
MODES = ("auto", "per_frame", "round_robin")


class InfeasiblePlanError(ValueError):
    """A session timing the rig cannot meet; ``nearest`` holds the closest feasible settings.

    ``nearest`` maps a setting name (``fps``, ``anchor_fraction``, ``mode``, ...) to a value
    that passes the violated constraint; it is empty when no single setting fixes it.
    """

    def __init__(self, message: str, nearest: dict[str, object]) -> None:
        super().__init__(message)
        self.nearest = dict(nearest)


@dataclass(frozen=True, kw_only=True)
class SessionTiming:
    """The timing part of a session plan.

    ``anchor_fractions``: fraction ``a`` is output row ``a * (H_out - 1)``. ``mode``: "auto"
    picks "per_frame" when every anchor fits in one RS frame with the GS minimum trigger
    interval, else "round_robin". ``frame_margin_us`` 0 means no slack after the RS readout.
    """

    anchor_fractions: tuple[float, ...]
    fps: float
    rs_exposure_us: float
    gs_exposure_us: float
    rs_pulse_us: float = 100.0
    gs_pulse_us: float = 100.0
    gs_min_trigger_interval_us: float = 8_000.0  # ~1/max fps of the GS in snapshot mode
    frame_margin_us: float = 500.0
    mode: str = "auto"

    def __post_init__(self) -> None:
        object.__setattr__(self, "anchor_fractions", tuple(self.anchor_fractions))
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not self.gs_min_trigger_interval_us > 0:
            raise ValueError(
                "gs_min_trigger_interval_us must be positive, "
                f"got {self.gs_min_trigger_interval_us}"
            )
        if self.frame_margin_us < 0:
            raise ValueError(f"frame_margin_us must not be negative, got {self.frame_margin_us}")


@dataclass(frozen=True, kw_only=True)
class AnchorPlan:
    """One anchor: where it is in each row system, its exact and commanded GS delay."""

    anchor_fraction: float
    anchor_row_output: float  # requested output row a * (H_out - 1)
    anchor_row_image: float  # row in the RS image as delivered
    anchor_row_sensor: float  # readout-order sensor row k used by the formula
    gs_delay_us_exact: float  # d for k
    gs_offset_ticks: int  # d rounded to the MCU tick
    gs_delay_us_commanded: float  # gs_offset_ticks in microseconds
    anchor_row_sensor_commanded: float  # the fractional k the commanded delay gives
    slot: int  # index of this anchor's offset in the schedule


@dataclass(frozen=True, kw_only=True)
class TimingPlan:
    """A feasible schedule and what each of its GS offsets means."""

    schedule: SetSchedule
    anchors: tuple[AnchorPlan, ...]  # in slot order
    mode: str  # "per_frame" or "round_robin"
    frame_period_us: float  # the commanded period (whole ticks)
    readout_us: float  # L_rs + (R - 1) * tau + E_rs
    calibration_id: str

    def describe(self) -> str:
        """A short human summary: mode, frame rate, and each anchor's rows and delay."""
        lines = [
            f"{self.mode}, {US_PER_S / self.frame_period_us:.3f} fps "
            f"(period {_ms(self.frame_period_us)}, RS readout {_ms(self.readout_us)}), "
            f"{len(self.anchors)} anchor(s), calibration {self.calibration_id}"
        ]
        lines += [
            f"  slot {a.slot}: anchor {a.anchor_fraction:g} = output row "
            f"{a.anchor_row_output:.2f} = sensor row {a.anchor_row_sensor:.3f}; GS delay "
            f"{a.gs_delay_us_commanded:.1f} us ({a.gs_offset_ticks} ticks) -> sensor row "
            f"{a.anchor_row_sensor_commanded:.3f}"
            for a in self.anchors
        ]
        return "\n".join(lines)


# --- Planning ----------------------------------------------------------------------------


def plan_timing(
    timing: SessionTiming,
    cal: TimingCalibration,
    geom: OutputGeometry,
    caps: Capabilities,
    calibration_id: str = "",
) -> TimingPlan:
    """Solve the MCU schedule for ``timing``; raise InfeasiblePlanError before anything is sent."""
    tick_hz = caps.tick_hz
    _check_anchor_list(timing.anchor_fractions, min(caps.max_gs_offsets, MAX_GS_OFFSETS))
    _check_exposures(timing, tick_hz)
    readout_us = (
        cal.rs_latency_us + (cal.rows_read_out - 1) * cal.line_time_us + timing.rs_exposure_us
    )
    period_ticks = _check_frame_period(timing, cal, readout_us, tick_hz)
    rs_pulse_ticks, gs_pulse_ticks = _check_pulses(timing, caps, period_ticks)
    solved = [
        _solve_anchor(a, timing, cal, geom, tick_hz, period_ticks) for a in timing.anchor_fractions
    ]
    mode = _choose_mode(solved, timing, cal, geom, tick_hz, period_ticks)
    if mode == "per_frame":
        solved.sort(key=lambda a: a.gs_offset_ticks)
    anchors = tuple(replace(a, slot=i) for i, a in enumerate(solved))
    schedule = build_schedule(
        tick_hz=tick_hz,
        period_us=_ticks_to_us(period_ticks, tick_hz),
        rs_pulse_us=_ticks_to_us(rs_pulse_ticks, tick_hz),
        gs_pulse_us=_ticks_to_us(gs_pulse_ticks, tick_hz),
        gs_offsets_us=tuple(_ticks_to_us(a.gs_offset_ticks, tick_hz) for a in anchors),
        gs_mode=GsMode.PER_FRAME if mode == "per_frame" else GsMode.ROUND_ROBIN,
    )
    violation = validate_schedule(schedule, caps)
    if violation is not None:
        raise InfeasiblePlanError(
            f"the solved schedule breaks an MCU rule (a solver bug, please report it): "
            f"{violation.describe()}",
            {},
        )
    return TimingPlan(
        schedule=schedule,
        anchors=anchors,
        mode=mode,
        frame_period_us=_ticks_to_us(period_ticks, tick_hz),
        readout_us=readout_us,
        calibration_id=calibration_id,
    )


def _check_anchor_list(fractions: tuple[float, ...], max_anchors: int) -> None:
    if not fractions:
        raise InfeasiblePlanError(
            "no anchor fractions requested; give at least one, e.g. 0.5 (the middle row)",
            {"anchor_fractions": (0.5,)},
        )
    for a in fractions:
        if not 0.0 <= a <= 1.0:
            nearest = 0.0 if a < 0 else 1.0 if a > 1 else 0.5  # the last one: NaN
            raise InfeasiblePlanError(
                f"anchor fraction {a:g} is outside [0, 1] (0 = first output row, "
                f"1 = last); use {nearest:g}",
                {"anchor_fraction": nearest},
            )
    unique = tuple(dict.fromkeys(fractions))
    if len(unique) != len(fractions):
        repeated = sorted({a for a in fractions if fractions.count(a) > 1})
        raise InfeasiblePlanError(
            f"anchor fractions requested more than once: {', '.join(f'{a:g}' for a in repeated)}"
            f"; use {', '.join(f'{a:g}' for a in unique)}",
            {"anchor_fractions": unique},
        )
    if len(fractions) > max_anchors:
        raise InfeasiblePlanError(
            f"{len(fractions)} anchors requested, but the MCU takes at most {max_anchors} GS "
            f"offsets per schedule; use at most {max_anchors} anchors (or split the session)",
            {"anchor_count": max_anchors},
        )


def _check_exposures(timing: SessionTiming, tick_hz: int) -> None:
    tick_us = _ticks_to_us(1, tick_hz)
    for name, value in (
        ("rs_exposure_us", timing.rs_exposure_us),
        ("gs_exposure_us", timing.gs_exposure_us),
    ):
        if not value > 0:
            raise InfeasiblePlanError(
                f"{name} is {value:g} us; an exposure must be positive", {name: tick_us}
            )
    interval_us = timing.gs_min_trigger_interval_us
    if timing.gs_exposure_us > interval_us:
        raise InfeasiblePlanError(
            f"GS exposure of {_ms(timing.gs_exposure_us)} is longer than the GS minimum "
            f"trigger interval of {_ms(interval_us)}; shorten the GS exposure to "
            f"{_ms(interval_us)} or less",
            {"gs_exposure_us": interval_us},
        )


def _check_frame_period(
    timing: SessionTiming, cal: TimingCalibration, readout_us: float, tick_hz: int
) -> int:
    """Return the RS period in ticks; refuse a frame rate whose period the readout overruns."""
    needed_us = readout_us + timing.frame_margin_us
    min_period_ticks = math.floor(needed_us * tick_hz / US_PER_S) + 1  # strictly longer
    max_fps = _max_fps(min_period_ticks, tick_hz)
    if not timing.fps > 0:
        raise InfeasiblePlanError(
            f"frame rate {timing.fps:g} fps must be positive; the RS readout allows up to "
            f"{_fps(max_fps)} fps",
            {"fps": max_fps},
        )
    period_ticks = round(tick_hz / timing.fps)
    if period_ticks >= min_period_ticks:
        return period_ticks
    period_us = _ticks_to_us(period_ticks, tick_hz)
    readout_rows_us = (cal.rows_read_out - 1) * cal.line_time_us
    nearest: dict[str, object] = {"fps": max_fps}
    hint = ""
    max_rs_exposure_us = timing.rs_exposure_us - (needed_us - period_us) - _ticks_to_us(1, tick_hz)
    if max_rs_exposure_us > 0:
        nearest["rs_exposure_us"] = math.floor(max_rs_exposure_us)
        hint = f", or shorten the RS exposure to {math.floor(max_rs_exposure_us)} us"
    raise InfeasiblePlanError(
        f"frame period {_ms(period_us)} at {timing.fps:g} fps is too short for the RS frame: "
        f"L_rs {_ms(cal.rs_latency_us)} + (R-1) x tau {_ms(readout_rows_us)} + RS exposure "
        f"{_ms(timing.rs_exposure_us)} + margin {_ms(timing.frame_margin_us)} = "
        f"{_ms(needed_us)}; lower the frame rate to {_fps(max_fps)} fps or less{hint}",
        nearest,
    )


def _check_pulses(timing: SessionTiming, caps: Capabilities, period_ticks: int) -> tuple[int, int]:
    """Return (RS, GS) pulse widths in ticks; refuse widths the MCU or cameras cannot take."""
    tick_hz = caps.tick_hz
    min_pulse_us = _ticks_to_us(caps.min_pulse_ticks, tick_hz)
    limits = {  # the pulse must end, and stay low for a minimum pulse, before the next one
        "rs_pulse_us": (
            _ticks_to_us(period_ticks - caps.min_pulse_ticks, tick_hz),
            f"the {_ms(_ticks_to_us(period_ticks, tick_hz))} frame period",
        ),
        "gs_pulse_us": (
            timing.gs_min_trigger_interval_us - min_pulse_us,
            f"the {_ms(timing.gs_min_trigger_interval_us)} GS minimum trigger interval",
        ),
    }
    ticks = []
    for name, value in (("rs_pulse_us", timing.rs_pulse_us), ("gs_pulse_us", timing.gs_pulse_us)):
        pulse_ticks = _us_to_ticks(value, tick_hz)
        if pulse_ticks < caps.min_pulse_ticks:
            raise InfeasiblePlanError(
                f"{name} of {value:g} us is below the MCU's minimum pulse of {min_pulse_us:g} "
                f"us ({caps.min_pulse_ticks} ticks at {tick_hz / 1e6:g} MHz); use "
                f"{min_pulse_us:g} us or more",
                {name: min_pulse_us},
            )
        limit_us, what = limits[name]
        if value > limit_us:
            raise InfeasiblePlanError(
                f"{name} of {value:g} us does not fit {what} with the {min_pulse_us:g} us "
                f"minimum low time; use {limit_us:g} us or less",
                {name: limit_us},
            )
        ticks.append(pulse_ticks)
    return ticks[0], ticks[1]


def _solve_anchor(
    fraction: float,
    timing: SessionTiming,
    cal: TimingCalibration,
    geom: OutputGeometry,
    tick_hz: int,
    period_ticks: int,
) -> AnchorPlan:
    """Map one anchor fraction to its rows and GS delay; refuse rows not read out or |d| >= P."""
    row_output = fraction * (geom.output_height - 1)
    row_image = output_row_to_image_row(row_output, geom)
    row_sensor = image_row_to_sensor_row(row_image, geom)
    height = geom.sensor_height
    rows = cal.rows_read_out
    if not -0.5 <= row_image <= height - 0.5:
        crop_end = geom.crop_y + geom.crop_height - 1
        nearest = _nearest_fraction(fraction, timing, cal, geom, tick_hz, period_ticks)
        hint = ""
        if geom.crop_y < 0 or crop_end >= height:
            good_crop_y = min(max(geom.crop_y, 0), max(height - geom.crop_height, 0))
            nearest["crop_y"] = good_crop_y
            hint = (
                f" (crop rows {geom.crop_y}..{crop_end} reach beyond it; crop_y {good_crop_y} fits)"
            )
        raise InfeasiblePlanError(
            f"anchor {fraction:g} maps to RS image row {row_image:.1f}, outside the "
            f"{height} rows of the delivered image{hint}; {_fraction_advice(fraction, nearest)}",
            nearest,
        )
    if not -0.5 <= row_sensor <= rows - 0.5:
        nearest = _nearest_fraction(fraction, timing, cal, geom, tick_hz, period_ticks)
        raise InfeasiblePlanError(
            f"anchor {fraction:g} maps to sensor row {row_sensor:.1f}, outside the {rows} rows "
            f"read out; check binning and first_sensor_row "
            f"against the sensor mode, or {_fraction_advice(fraction, nearest)}",
            nearest,
        )
    delay_us = gs_delay_for_row_us(row_sensor, cal, timing.rs_exposure_us, timing.gs_exposure_us)
    offset_ticks = _us_to_ticks(delay_us, tick_hz)
    if abs(offset_ticks) >= period_ticks:
        nearest = _nearest_fraction(fraction, timing, cal, geom, tick_hz, period_ticks)
        max_fps = _max_fps(abs(offset_ticks) + 1, tick_hz)
        nearest["fps"] = max_fps
        before = " (GS before RS)" if delay_us < 0 else ""
        move = f"{_fraction_advice(fraction, nearest)} or " if "anchor_fraction" in nearest else ""
        raise InfeasiblePlanError(
            f"anchor {fraction:g} needs a GS delay of {_ms(delay_us)}{before}, beyond the "
            f"{_ms(_ticks_to_us(period_ticks, tick_hz))} frame period at {timing.fps:g} fps; "
            f"{move}lower the frame rate to {_fps(max_fps)} fps or less",
            nearest,
        )
    commanded_us = _ticks_to_us(offset_ticks, tick_hz)
    return AnchorPlan(
        anchor_fraction=fraction,
        anchor_row_output=row_output,
        anchor_row_image=row_image,
        anchor_row_sensor=row_sensor,
        gs_delay_us_exact=delay_us,
        gs_offset_ticks=offset_ticks,
        gs_delay_us_commanded=commanded_us,
        anchor_row_sensor_commanded=anchor_row_from_delay(
            commanded_us, cal, timing.rs_exposure_us, timing.gs_exposure_us
        ),
        slot=-1,  # assigned once the mode fixes the order
    )


def _nearest_fraction(
    fraction: float,
    timing: SessionTiming,
    cal: TimingCalibration,
    geom: OutputGeometry,
    tick_hz: int,
    period_ticks: int,
) -> dict[str, object]:
    """``{"anchor_fraction": f}``: the feasible fraction nearest ``fraction``, if any exists.

    Feasible: image row and sensor row within the rows delivered / read out, and |d| below the
    period by a tick. Every row system is affine in the fraction, so each bound is an interval.
    """

    def rows_at(a: float) -> tuple[float, float, float]:
        row_image = output_row_to_image_row(a * (geom.output_height - 1), geom)
        row_sensor = image_row_to_sensor_row(row_image, geom)
        delay = gs_delay_for_row_us(row_sensor, cal, timing.rs_exposure_us, timing.gs_exposure_us)
        return row_image, row_sensor, delay

    at0, at1 = rows_at(0.0), rows_at(1.0)
    max_delay_us = _ticks_to_us(period_ticks - 1, tick_hz)
    bounds = (
        (-0.5, geom.sensor_height - 0.5),
        (-0.5, cal.rows_read_out - 0.5),
        (-max_delay_us, max_delay_us),
    )
    lo, hi = 0.0, 1.0
    for v0, v1, (low, high) in zip(at0, at1, bounds, strict=True):
        slope = v1 - v0
        if slope == 0:
            if not low <= v0 <= high:
                return {}
            continue
        a_low, a_high = sorted(((low - v0) / slope, (high - v0) / slope))
        lo, hi = max(lo, a_low), min(hi, a_high)
    if lo > hi:
        return {}
    if fraction < lo:
        nearest = math.ceil(lo * 100) / 100
    elif fraction > hi:
        nearest = math.floor(hi * 100) / 100
    else:
        return {}
    return {"anchor_fraction": nearest if lo <= nearest <= hi else (lo if fraction < lo else hi)}


def _fraction_advice(fraction: float, nearest: dict[str, object]) -> str:
    if "anchor_fraction" not in nearest:
        return "no anchor fraction fits this geometry and calibration"
    value = nearest["anchor_fraction"]
    verb = "raise" if value > fraction else "lower"
    return f"{verb} the anchor fraction to {value:g}"


def _trigger_gaps(
    mode: str, offsets_ticks: list[int], period_ticks: int
) -> list[tuple[int, int, int]]:
    """(gap ticks, index, next index) between consecutive GS triggers in firing order.

    per_frame: all offsets every frame, then the last to the next frame's first;
    round_robin: offset i on one frame, offset i+1 on the next (period + o_next - o_this).
    """
    n = len(offsets_ticks)
    if mode == "per_frame":
        gaps = [(offsets_ticks[i + 1] - offsets_ticks[i], i, i + 1) for i in range(n - 1)]
        return [*gaps, (period_ticks + offsets_ticks[0] - offsets_ticks[-1], n - 1, 0)]
    return [
        (period_ticks + offsets_ticks[(i + 1) % n] - offsets_ticks[i], i, (i + 1) % n)
        for i in range(n)
    ]


def _choose_mode(
    solved: list[AnchorPlan],
    timing: SessionTiming,
    cal: TimingCalibration,
    geom: OutputGeometry,
    tick_hz: int,
    period_ticks: int,
) -> str:
    """Resolve "auto" and refuse a mode whose GS triggers come faster than the GS can take."""
    interval_us = timing.gs_min_trigger_interval_us
    interval_ticks = math.ceil(interval_us * tick_hz / US_PER_S)
    by_delay = sorted(solved, key=lambda a: a.gs_offset_ticks)
    candidates = {
        "per_frame": (by_delay, _trigger_gaps("per_frame", _ticks(by_delay), period_ticks)),
        "round_robin": (solved, _trigger_gaps("round_robin", _ticks(solved), period_ticks)),
    }
    fits = {
        mode: min(g[0] for g in gaps) >= interval_ticks for mode, (_, gaps) in candidates.items()
    }
    mode = timing.mode
    if mode == "auto":
        mode = "per_frame" if fits["per_frame"] else "round_robin"
    if fits[mode]:
        return mode
    order, gaps = candidates[mode]
    gap_ticks, i, j = min(gaps)
    gap_us = _ticks_to_us(gap_ticks, tick_hz)
    a_i, a_j = order[i].anchor_fraction, order[j].anchor_fraction
    offsets = _ticks(order)
    # Gaps that cross into the next frame grow with the period (all of them in round robin,
    # the last-to-first one in per frame): the longest period they need gives the max fps.
    crossing = gaps if mode == "round_robin" else gaps[-1:]
    max_fps = _max_fps(interval_ticks + max(period_ticks - g for g, _, _ in crossing), tick_hz)
    limit = f"below the GS minimum trigger interval of {_ms(interval_us)}"
    if mode == "round_robin":
        either = " (per_frame does not fit either)" if timing.mode == "auto" else ""
        raise InfeasiblePlanError(
            f"in round_robin mode the GS triggers of consecutive frames (anchor {a_i:g} on one "
            f"frame, anchor {a_j:g} on the next) are {_ms(gap_us)} apart (frame period "
            f"{_ms(_ticks_to_us(period_ticks, tick_hz))} + offset difference "
            f"{_ms(_ticks_to_us(offsets[j] - offsets[i], tick_hz))}), {limit}{either}; lower "
            f"the frame rate to {_fps(max_fps)} fps or less, or narrow the anchor range",
            {"fps": max_fps},
        )
    nearest: dict[str, object] = {"mode": "round_robin"} if fits["round_robin"] else {}
    use_rr = "use mode round_robin, or " if fits["round_robin"] else ""
    if j == i + 1:
        rows_per_fraction = abs(
            output_row_to_sensor_row(geom.output_height - 1, geom)
            - output_row_to_sensor_row(0.0, geom)
        )
        spacing = interval_us / (cal.line_time_us * rows_per_fraction) if rows_per_fraction else 1
        spacing = math.ceil(spacing * 1000) / 1000
        nearest["anchor_spacing_fraction"] = spacing
        raise InfeasiblePlanError(
            f"in per_frame mode anchors {a_i:g} and {a_j:g} trigger the GS {_ms(gap_us)} apart, "
            f"{limit}; {use_rr}space the anchors at least {spacing:g} of the image height apart",
            nearest,
        )
    nearest["fps"] = max_fps
    raise InfeasiblePlanError(
        f"in per_frame mode the last GS trigger of a frame (anchor {a_i:g}) and the first of "
        f"the next (anchor {a_j:g}) are {_ms(gap_us)} apart, {limit}; {use_rr}lower the frame "
        f"rate to {_fps(max_fps)} fps or less",
        nearest,
    )


# --- Units and formatting ------------------------------------------------------------------


def _ticks(anchors: list[AnchorPlan]) -> list[int]:
    return [a.gs_offset_ticks for a in anchors]


def _us_to_ticks(us: float, tick_hz: int) -> int:
    return round(us * tick_hz / US_PER_S)


def _ticks_to_us(ticks: int, tick_hz: int) -> float:
    return ticks * US_PER_S / tick_hz


def _max_fps(min_period_ticks: int, tick_hz: int) -> float:
    """Highest frame rate, floored to 0.01 fps, whose rounded period is >= min_period_ticks."""
    return math.floor(tick_hz / min_period_ticks * 100) / 100


def _fps(fps: float) -> str:
    return f"{fps:.2f}".rstrip("0").rstrip(".")


def _ms(us: float) -> str:
    return f"{us / 1000:.4g} ms"
