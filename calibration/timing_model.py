"""The timing model: which RS row a GS exposure is aligned to, in every row system.

This module is the one statement of the model the firmware schedules, the solver, the
simulator's checks and the recorded metadata agree on (``docs/timing-model.md`` explains
it). Times are microseconds on the MCU clock.

RS sensor row ``k`` (0 = first row read out) has mid-exposure
``m_rs(k) = t_rs + L_rs + k*tau + E_rs/2``; the GS frame ``m_gs = t_gs + L_gs + E_gs/2``. The
anchor row is the ``k`` with ``m_rs(k) = m_gs``:

    k = (d - L_rs + L_gs + (E_gs - E_rs)/2) / tau      with d = t_gs - t_rs
    d = L_rs - L_gs + (E_rs - E_gs)/2 + k*tau           (d < 0: the GS fires first)

Row systems (float coordinates of pixel centres), from the dataset image back to the sensor:

- output row ``y_o`` of an ``H_out``-row output made from a ``crop_h``-row crop sits on crop
  row ``(y_o + 0.5) * crop_h / H_out - 0.5``; a vertical flip maps crop row ``c`` to
  ``crop_h - 1 - c``; the crop starts at undistorted RS row ``crop_y``;
- the lens mapping takes an undistorted row to the raw (delivered) image row on the RS
  principal column (the registration undistorts);
- image rows are put in readout order (``TOP_DOWN``: unchanged, ``BOTTOM_UP``:
  ``H_img - 1 - row``); binning ``b`` is a resize by ``b`` with the same pixel-centre rule
  (readout image row ``q`` covers sensor rows ``b*q .. b*q + b - 1``, centre ``b*q + (b-1)/2``);
  ``first_sensor_row`` is added last, giving the readout-order sensor row ``k`` of the formula.

Rows read out cover ``k`` in ``[-0.5, R - 0.5]`` (their pixel edges).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol

from calibration.model import TimingCalibration


class ReadoutDirection(enum.Enum):
    """Order in which sensor rows are read out, in image coordinates."""

    TOP_DOWN = "top_down"
    BOTTOM_UP = "bottom_up"  # e.g. a sensor mounted upside down


def image_row_to_readout_row(
    row_image: float, height_px: int, direction: ReadoutDirection
) -> float:
    """Readout-order row of an image row (a bottom-up sensor reads the last image row first)."""
    if direction is ReadoutDirection.BOTTOM_UP:
        return height_px - 1 - row_image
    return row_image


class LensRows(Protocol):
    """Row mapping of an undistorting registration, on the RS principal column."""

    def to_raw_row(self, row_undistorted: float) -> float:
        """Raw (delivered) image row seen at an undistorted row."""
        ...

    def to_undistorted_row(self, row_raw: float) -> float:
        """Inverse of :meth:`to_raw_row`."""
        ...


@dataclass(frozen=True, kw_only=True)
class OutputGeometry:
    """How the dataset image is cut from the registered RS image (rows in RS image pixels).

    With ``lens`` set, the crop is in undistorted RS coordinates (the registration maps
    undistort), and ``lens`` maps those rows to the raw rows the sensor reads out.

    ``sensor_height`` counts image rows as delivered (after binning). ``binning`` is sensor
    rows per image row (1: none). ``first_sensor_row`` is the readout-order index of the first
    sensor row of the delivered image, i.e. rows read out before it (0: the image starts with
    the first row read out, the usual case; windowed or ISP-cropped modes may differ).
    """

    sensor_width: int
    sensor_height: int
    crop_x: int
    crop_y: int
    crop_width: int
    crop_height: int
    output_width: int
    output_height: int
    binning: int = 1
    flip_vertical: bool = False  # output is upside down relative to the crop
    readout_direction: ReadoutDirection = ReadoutDirection.TOP_DOWN
    first_sensor_row: int = 0
    lens: LensRows | None = None  # None: the crop is of the raw image (no undistortion)

    def __post_init__(self) -> None:
        sizes = {
            "sensor_width": self.sensor_width,
            "sensor_height": self.sensor_height,
            "crop_width": self.crop_width,
            "crop_height": self.crop_height,
            "output_width": self.output_width,
            "output_height": self.output_height,
            "binning": self.binning,
        }
        for name, value in sizes.items():
            if value < 1:
                raise ValueError(f"OutputGeometry.{name} must be at least 1, got {value}")


# --- Row systems -------------------------------------------------------------------------


def output_row_to_image_row(row_output: float, geom: OutputGeometry) -> float:
    """Raw RS image row (as delivered) of output row ``row_output``."""
    row_crop = (row_output + 0.5) * geom.crop_height / geom.output_height - 0.5
    if geom.flip_vertical:
        row_crop = geom.crop_height - 1 - row_crop
    row_image = geom.crop_y + row_crop
    return row_image if geom.lens is None else geom.lens.to_raw_row(row_image)


def image_row_to_output_row(row_image: float, geom: OutputGeometry) -> float:
    """Output row of raw RS image row ``row_image``; inverse of the above."""
    if geom.lens is not None:
        row_image = geom.lens.to_undistorted_row(row_image)
    row_crop = row_image - geom.crop_y
    if geom.flip_vertical:
        row_crop = geom.crop_height - 1 - row_crop
    return (row_crop + 0.5) * geom.output_height / geom.crop_height - 0.5


def image_row_to_sensor_row(row_image: float, geom: OutputGeometry) -> float:
    """Readout-order sensor row ``k`` of raw RS image row ``row_image``."""
    row_image = image_row_to_readout_row(row_image, geom.sensor_height, geom.readout_direction)
    return geom.first_sensor_row + (row_image + 0.5) * geom.binning - 0.5


def sensor_row_to_image_row(row_sensor: float, geom: OutputGeometry) -> float:
    """Raw RS image row of readout-order sensor row ``row_sensor``; inverse of the above."""
    row_readout = (row_sensor - geom.first_sensor_row + 0.5) / geom.binning - 0.5
    # the readout flip is its own inverse
    return image_row_to_readout_row(row_readout, geom.sensor_height, geom.readout_direction)


def output_row_to_sensor_row(row_output: float, geom: OutputGeometry) -> float:
    """Readout-order sensor row ``k`` of output row ``row_output`` (pixel centres)."""
    return image_row_to_sensor_row(output_row_to_image_row(row_output, geom), geom)


def sensor_row_to_output_row(row_sensor: float, geom: OutputGeometry) -> float:
    """Output row of readout-order sensor row ``row_sensor``; inverse of the above."""
    return image_row_to_output_row(sensor_row_to_image_row(row_sensor, geom), geom)


# --- The anchor formula ---------------------------------------------------------------


def gs_delay_for_row_us(
    k: float, cal: TimingCalibration, rs_exposure_us: float, gs_exposure_us: float
) -> float:
    """GS-minus-RS trigger delay putting the GS mid-exposure on sensor row ``k`` (may be < 0)."""
    # d = L_rs - L_gs + (E_rs - E_gs)/2 + k*tau
    return (
        cal.rs_latency_us
        - cal.gs_latency_us
        + (rs_exposure_us - gs_exposure_us) / 2
        + k * cal.line_time_us
    )


def anchor_row_from_delay(
    d_us: float, cal: TimingCalibration, rs_exposure_us: float, gs_exposure_us: float
) -> float:
    """Fractional sensor row ``k`` whose RS mid-exposure meets the GS mid-exposure at delay d."""
    # k = (t_gs - t_rs - L_rs + L_gs + (E_gs - E_rs)/2) / tau
    return (
        d_us - cal.rs_latency_us + cal.gs_latency_us + (gs_exposure_us - rs_exposure_us) / 2
    ) / cal.line_time_us


def anchor_from_trigger_times(
    t_rs_us: float,
    t_gs_us: float,
    cal: TimingCalibration,
    rs_exposure_us: float,
    gs_exposure_us: float,
    geom: OutputGeometry,
) -> tuple[float, float]:
    """(sensor row, output row) of the anchor that achieved RS and GS edge times imply."""
    k = anchor_row_from_delay(t_gs_us - t_rs_us, cal, rs_exposure_us, gs_exposure_us)
    return k, sensor_row_to_output_row(k, geom)
