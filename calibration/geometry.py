"""The output geometry of a session: crop and size of the dataset image, and its rows.

One place decides how the dataset image is cut from the undistorted RS view, so that the
registration maps, the timing solver and the recorded metadata agree on every row:
:func:`session_geometry` builds the crop, the solver's geometry and the registration maps
of a session from the calibration and the capture settings.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from calibration.model import RigCalibration
from calibration.registration import (
    OutputCrop,
    RegistrationMaps,
    RsLensRows,
    build_maps,
    centred_square_crop,
)
from calibration.timing_model import OutputGeometry, ReadoutDirection


@dataclass(frozen=True)
class SessionGeometry:
    """The crop, the timing solver's geometry and (built on first use) the registration."""

    calibration: RigCalibration
    crop: OutputCrop
    geometry: OutputGeometry

    @cached_property
    def maps(self) -> RegistrationMaps:
        """The RS and GS remaps onto the output image (built once, on first use)."""
        return build_maps(self.calibration, self.crop)


def session_geometry(
    calibration: RigCalibration,
    output_size: int,
    crop: tuple[float, ...],
    readout_direction: ReadoutDirection,
) -> SessionGeometry:
    """Crop and geometry of the session image; ValueError if the crop does not fit."""
    output = output_crop(calibration, output_size, crop)
    return SessionGeometry(
        calibration, output, output_geometry(calibration, output, readout_direction)
    )


def output_crop(
    calibration: RigCalibration, output_size: int, crop: tuple[float, ...] = ()
) -> OutputCrop:
    """The crop (x, y, w, h in undistorted RS pixels; default the centred square) and size."""
    rs = calibration.rs
    if not crop:
        return centred_square_crop(rs.width_px, rs.height_px, output_size)
    x, y, w, h = crop
    if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > rs.width_px or y + h > rs.height_px:
        raise ValueError(
            f"capture.crop {list(crop)} does not fit the {rs.width_px}x{rs.height_px} RS image; "
            "give [x, y, width, height] inside it"
        )
    height_px = round(output_size * h / w)
    return OutputCrop(x, y, w, h, output_size, height_px)


def output_geometry(
    calibration: RigCalibration, crop: OutputCrop, readout_direction: ReadoutDirection
) -> OutputGeometry:
    """Geometry for the timing solver: crop and resize, lens rows, readout direction."""
    rs = calibration.rs
    if crop.y_px != int(crop.y_px) or crop.height_px != int(crop.height_px):
        raise ValueError(f"crop rows must be whole pixels, got y={crop.y_px}, h={crop.height_px}")
    return OutputGeometry(
        sensor_width=rs.width_px,
        sensor_height=rs.height_px,
        crop_x=int(crop.x_px),
        crop_y=int(crop.y_px),
        crop_width=int(crop.width_px),
        crop_height=int(crop.height_px),
        output_width=crop.output_width_px,
        output_height=crop.output_height_px,
        readout_direction=readout_direction,
        lens=RsLensRows(rs),
    )
