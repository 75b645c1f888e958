"""Registration maps: undistortion, GS->RS homography, crop and resize folded into one remap.

The lens model (distort / undistort) is :mod:`calibration.distortion`.

The dataset image is the *undistorted* RS view, cropped to ``crop`` (undistorted RS pixel
coordinates) and resized to the output size. For each output pixel the RS map gives the
raw RS pixel to sample; the GS map goes output -> undistorted RS -> homography inverse ->
undistorted GS -> distorted raw GS pixel (docs/timing-model.md, "Registration through the
mirror"). Registering a frame is then one ``cv2.remap`` per camera.

Pixel centres: output pixel ``p`` covers crop pixels ``(p + 0.5) * crop / out - 0.5``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.distortion import distort_pixels, undistort_pixels
from calibration.model import CameraIntrinsics, RigCalibration


@dataclass(frozen=True)
class OutputCrop:
    """Crop of the undistorted RS image (pixels) and the output size it is resized to."""

    x_px: float
    y_px: float
    width_px: float
    height_px: float
    output_width_px: int
    output_height_px: int

    def output_to_rs(self, xy_out: np.ndarray) -> np.ndarray:
        """Output pixel coordinates (N, 2) -> undistorted RS pixel coordinates."""
        scale = np.array(
            [self.width_px / self.output_width_px, self.height_px / self.output_height_px]
        )
        return (np.asarray(xy_out, dtype=np.float64) + 0.5) * scale - 0.5 + [self.x_px, self.y_px]

    def camera_matrix(self, rs: CameraIntrinsics) -> np.ndarray:
        """3x3 K of the output image: a pinhole in the RS camera's axes (it is the
        undistorted RS view, cropped and resized; the GS image is registered onto it)."""
        sx = self.output_width_px / self.width_px
        sy = self.output_height_px / self.height_px
        return np.array(
            [
                [rs.fx_px * sx, 0.0, (rs.cx_px - self.x_px + 0.5) * sx - 0.5],
                [0.0, rs.fy_px * sy, (rs.cy_px - self.y_px + 0.5) * sy - 0.5],
                [0.0, 0.0, 1.0],
            ]
        )

    def rs_to_output(self, xy_rs: np.ndarray) -> np.ndarray:
        """Undistorted RS pixel coordinates (N, 2) -> output pixel coordinates."""
        scale = np.array(
            [self.output_width_px / self.width_px, self.output_height_px / self.height_px]
        )
        return (np.asarray(xy_rs, dtype=np.float64) - [self.x_px, self.y_px] + 0.5) * scale - 0.5


def centred_square_crop(width_px: int, height_px: int, output_px: int) -> OutputCrop:
    """The largest centred square crop of a ``width x height`` image, resized to ``output_px``."""
    side = min(width_px, height_px)
    return OutputCrop(
        (width_px - side) / 2, (height_px - side) / 2, side, side, output_px, output_px
    )


@dataclass(frozen=True)
class RegistrationMaps:
    """One remap per camera, from a calibration and an output crop."""

    calibration_id: str
    crop: OutputCrop
    rs_map: np.ndarray  # (H_out, W_out, 2) float32: raw RS pixel per output pixel
    gs_map: np.ndarray  # (H_out, W_out, 2) float32: raw GS pixel per output pixel

    def register(self, rs_raw: np.ndarray, gs_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (RS output, GS registered onto it), both at the output size."""
        return self.rs_output(rs_raw), self.gs_output(gs_raw)

    def rs_output(self, rs_raw: np.ndarray) -> np.ndarray:
        """The RS frame undistorted and cropped to the output."""
        return cv2.remap(
            rs_raw, self.rs_map, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )

    def gs_output(self, gs_raw: np.ndarray) -> np.ndarray:
        """The GS frame registered onto the RS output."""
        return cv2.remap(
            gs_raw, self.gs_map, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )


def build_maps(calibration: RigCalibration, crop: OutputCrop) -> RegistrationMaps:
    """Precompute the RS and GS remaps for ``crop`` from ``calibration``."""
    w, h = crop.output_width_px, crop.output_height_px
    grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), axis=-1).reshape(-1, 2)
    rs_undistorted = crop.output_to_rs(grid)
    rs_raw = distort_pixels(calibration.rs.camera_matrix, calibration.rs.dist, rs_undistorted)
    h_inv = np.linalg.inv(calibration.homography)
    homogeneous = np.column_stack([rs_undistorted, np.ones(len(grid))]) @ h_inv.T
    gs_undistorted = homogeneous[:, :2] / homogeneous[:, 2:3]
    gs_raw = distort_pixels(calibration.gs.camera_matrix, calibration.gs.dist, gs_undistorted)
    return RegistrationMaps(
        calibration_id=calibration.calibration_id,
        crop=crop,
        rs_map=rs_raw.reshape(h, w, 2).astype(np.float32),
        gs_map=gs_raw.reshape(h, w, 2).astype(np.float32),
    )


@dataclass(frozen=True)
class RsLensRows:
    """Undistorted <-> raw RS rows on the principal column (lens distortion bends rows).

    Implements ``calibration.timing_model.LensRows`` so the timing solver maps output rows
    through the same undistortion as the registration maps.
    """

    rs: CameraIntrinsics

    def _raw_rows(self, rows_undistorted: list[float]) -> np.ndarray:
        """Raw rows seen on the principal column at undistorted rows."""
        points = np.array([[self.rs.cx_px, row] for row in rows_undistorted])
        return distort_pixels(self.rs.camera_matrix, self.rs.dist, points)[:, 1]

    def to_raw_row(self, row_undistorted: float) -> float:
        """Raw RS image row seen at undistorted row ``row_undistorted``."""
        return float(self._raw_rows([row_undistorted])[0])

    def to_undistorted_row(self, row_raw: float) -> float:
        """Inverse of :meth:`to_raw_row`, by Newton steps along the principal column."""
        raw = np.array([[self.rs.cx_px, row_raw]])
        y = float(undistort_pixels(self.rs.camera_matrix, self.rs.dist, raw)[0, 1])
        for _ in range(20):
            here, ahead = self._raw_rows([y, y + 1e-3])
            step = (row_raw - here) / ((ahead - here) / 1e-3)
            y += step
            if abs(step) < 1e-10:
                break
        return y
