"""The board's IMU against the RS camera: its rotation, time offset and gyroscope bias.

``rig calibrate imu`` compares the camera's rotation between GS frames (measured from the
images, :mod:`calibration.frame_rotation`) with the gyroscope integrated over the same
intervals (:class:`GyroAttitude`). The camera turns by ``R @ G @ R.T`` when the gyro
integrates to ``G``, with ``R`` the IMU-to-RS rotation, once the gyro's clock is shifted by
the time offset and its bias taken out. :func:`calibrate_imu` finds them in turn:

1. the time offset: the camera's angular speed over every interval against the gyro's over
   the same interval at a trial offset (speeds do not depend on ``R``); the offset that
   correlates them best, on a coarse grid and then a fine one;
2. the rotation: Kabsch (orthogonal Procrustes) of the gyro's rotation vectors onto the
   camera's;
3. all three refined together by Gauss-Newton on the rotation left over in every interval;
   intervals left with far more than the others (a poor image match) are dropped and the
   fit redone, and the gyro is integrated again with the bias taken out;
4. the uncertainties: a jackknife over stretches of the session.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.charuco import CalibrationInputError
from calibration.rotations import (
    best_rotation,
    rotation_angle_deg,
    rotation_from_rotvec,
    rotvec_from_rotation,
)

MAX_GAP_US = 20_000.0  # a gap in the gyro this long (lost reports) breaks an interval
COARSE_STEP_US = 1000.0
FINE_SPAN_US = 2000.0  # the fine search covers the coarse peak +- this
FINE_STEP_US = 50.0
OUTLIER_FACTOR = 3.0  # residual beyond this many times the median: left out
GAUSS_NEWTON_STEPS = 8
BIAS_PASSES = 2  # integrations of the gyro with the bias found so far taken out
JACKKNIFE_BLOCKS = 10  # stretches of the session left out in turn for the uncertainties


class ImuCalibrationError(CalibrationInputError):
    """The session does not allow an IMU calibration; the message says what to record."""


@dataclass(frozen=True)
class CameraIntervals:
    """The camera's rotation over intervals between frames, on the MCU clock.

    ``rotation[i]`` is the camera's attitude at ``end_us[i]`` in its axes at
    ``start_us[i]``: a direction fixed in the world, ``d`` in the camera's axes at the
    start, is ``rotation[i].T @ d`` at the end (the gyro's integral has the same form).
    """

    start_us: np.ndarray  # (M,)
    end_us: np.ndarray  # (M,)
    rotation: np.ndarray  # (M, 3, 3)

    def __len__(self) -> int:
        return len(self.start_us)

    def subset(self, keep: np.ndarray) -> CameraIntervals:
        """The intervals where ``keep`` (a boolean mask) is true."""
        return CameraIntervals(self.start_us[keep], self.end_us[keep], self.rotation[keep])


@dataclass(frozen=True)
class GyroSamples:
    """Gyroscope samples on the MCU clock, as recorded (IMU axes)."""

    time_us: np.ndarray  # (N,) increasing
    rate_rad_s: np.ndarray  # (N, 3)


@dataclass(frozen=True)
class ImuLimits:
    """What a session must offer for an IMU calibration."""

    min_intervals: int = 30
    min_rate_deg_s: float = 10.0  # RMS angular rate about the least-turned axis
    max_offset_us: float = 50_000.0  # the time offsets searched: +- this


class GyroAttitude:
    """The gyro's attitude over time: its samples integrated (trapezoidal rates) from the
    first, with ``bias_rad_s`` taken out, and interpolated between samples."""

    def __init__(self, gyro: GyroSamples, bias_rad_s: np.ndarray) -> None:
        self.time_us = gyro.time_us
        step_s = np.diff(gyro.time_us)[:, None] * 1e-6
        rates = 0.5 * (gyro.rate_rad_s[1:] + gyro.rate_rad_s[:-1]) - bias_rad_s
        self._step_rotvec = rates * step_s
        steps = rotation_from_rotvec(self._step_rotvec)
        attitude = np.empty((len(gyro.time_us), 3, 3))
        attitude[0] = np.eye(3)
        for k, step in enumerate(steps):
            attitude[k + 1] = attitude[k] @ step
        self._attitude = attitude
        gap_starts = np.flatnonzero(np.diff(gyro.time_us) > MAX_GAP_US)
        self._gap_start_us = gyro.time_us[gap_starts]
        self._gap_end_us = gyro.time_us[gap_starts + 1]

    def at(self, time_us: np.ndarray) -> np.ndarray:
        """Attitudes (N, 3, 3) at MCU times inside the samples."""
        k = np.clip(
            np.searchsorted(self.time_us, time_us, side="right") - 1, 0, len(self.time_us) - 2
        )
        fraction = (time_us - self.time_us[k]) / (self.time_us[k + 1] - self.time_us[k])
        return self._attitude[k] @ rotation_from_rotvec(self._step_rotvec[k] * fraction[:, None])

    def between(self, start_us: np.ndarray, end_us: np.ndarray) -> np.ndarray:
        """The rotations (N, 3, 3) the gyro integrates to from each start to its end."""
        return np.transpose(self.at(start_us), (0, 2, 1)) @ self.at(end_us)

    def covers(self, start_us: np.ndarray, end_us: np.ndarray) -> np.ndarray:
        """Whether each interval lies inside the samples, away from gaps in them."""
        inside = (start_us >= self.time_us[0]) & (end_us <= self.time_us[-1])
        overlap_gap = np.zeros(len(start_us), dtype=bool)
        for gap_start, gap_end in zip(self._gap_start_us, self._gap_end_us, strict=True):
            overlap_gap |= (start_us < gap_end) & (end_us > gap_start)
        return inside & ~overlap_gap


@dataclass(frozen=True)
class ImuFit:
    """The IMU's rotation, time offset and bias, with how well they explain the images."""

    rs_from_imu: np.ndarray  # (3, 3): v_rs = R @ v_imu
    time_offset_us: float  # the IMU's recorded times minus the cameras' for one instant
    gyro_bias_rad_s: np.ndarray  # (3,) IMU axes
    rotation_uncertainty_deg: float  # one standard error, jackknifed (the largest axis')
    time_offset_uncertainty_us: float
    gyro_bias_uncertainty_rad_s: float  # the largest axis'

    residual_rms_deg: float  # rotation the fit leaves per interval
    speed_correlation: float  # of the camera's and the gyro's angular speeds, at the offset
    intervals_used: int
    intervals_dropped: int  # a poor image match: far more residual than the others
    rate_rms_deg_s: tuple[float, float, float]  # about the camera's principal axes, largest first

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures (``rig calibrate imu --json``, the calibration's residuals)."""
        return {
            "rs_from_imu": self.rs_from_imu.round(9).tolist(),
            "rotation_deg": np.rad2deg(rotvec_from_rotation(self.rs_from_imu)[0]).round(4).tolist(),
            "time_offset_us": round(self.time_offset_us, 2),
            "gyro_bias_rad_s": self.gyro_bias_rad_s.round(7).tolist(),
            "rotation_uncertainty_deg": round(self.rotation_uncertainty_deg, 4),
            "time_offset_uncertainty_us": round(self.time_offset_uncertainty_us, 2),
            "gyro_bias_uncertainty_rad_s": round(self.gyro_bias_uncertainty_rad_s, 7),
            "residual_rms_deg": round(self.residual_rms_deg, 4),
            "speed_correlation": round(self.speed_correlation, 4),
            "intervals_used": self.intervals_used,
            "intervals_dropped": self.intervals_dropped,
            "rate_rms_deg_s": [round(v, 2) for v in self.rate_rms_deg_s],
        }


def calibrate_imu(
    camera: CameraIntervals, gyro: GyroSamples, limits: ImuLimits = ImuLimits()
) -> ImuFit:
    """The IMU's rotation, time offset and gyro bias from the camera's rotations and the gyro.

    ImuCalibrationError (naming the value and what to record) when the gyro does not cover
    enough intervals, or the camera did not turn enough about each of its axes.
    """
    if len(gyro.time_us) < 2:
        raise ImuCalibrationError(
            f"{len(gyro.time_us)} gyroscope samples: record the session on a rig whose board "
            "has an IMU (rig status shows it)"
        )
    margin_us = limits.max_offset_us
    covered = GyroAttitude(gyro, np.zeros(3)).covers(
        camera.start_us - margin_us, camera.end_us + margin_us
    )
    camera = camera.subset(covered)
    if len(camera) < limits.min_intervals:
        raise ImuCalibrationError(
            f"{len(camera)} intervals between GS frames with their images matched and the "
            f"gyroscope recorded over them (needs {limits.min_intervals}): record a longer "
            "session (10 s or more), with the IMU recording (rig status)"
        )
    rates = _principal_rates_deg_s(camera)
    if rates[-1] < limits.min_rate_deg_s:
        raise ImuCalibrationError(
            f"the camera turned at {rates[-1]:.1f} deg/s RMS about its least-turned axis "
            f"(needs {limits.min_rate_deg_s:g}; about the others {rates[0]:.1f} and "
            f"{rates[1]:.1f}): record a session turning the rig about all three axes (pan, "
            "tilt and roll, a few seconds each)"
        )
    bias = np.zeros(3)
    attitude = GyroAttitude(gyro, bias)
    offset_us, correlation = _time_offset_us(camera, attitude, limits.max_offset_us)
    gyro_rotation = attitude.between(camera.start_us + offset_us, camera.end_us + offset_us)
    rotation = best_rotation(
        rotvec_from_rotation(camera.rotation), rotvec_from_rotation(gyro_rotation)
    )
    keep = np.ones(len(camera), dtype=bool)
    for _ in range(BIAS_PASSES):
        attitude = GyroAttitude(gyro, bias)
        for _ in range(2):  # fit, leave out the poor matches, fit again
            fit = _refine(camera.subset(keep), attitude, rotation, offset_us)
            rotation, offset_us, bias_step = fit.rotation, fit.offset_us, fit.bias_step
            norms = np.linalg.norm(
                _residuals(camera, attitude, rotation, offset_us, bias_step), axis=1
            )
            keep = norms <= OUTLIER_FACTOR * float(np.median(norms))
        bias = bias + bias_step
    residual = _residuals(camera.subset(keep), attitude, rotation, offset_us, bias_step)
    rotation_se_deg, offset_se_us, bias_se_rad_s = _jackknife(camera.subset(keep), attitude, fit)
    return ImuFit(
        rs_from_imu=rotation,
        time_offset_us=offset_us,
        gyro_bias_rad_s=bias,
        rotation_uncertainty_deg=rotation_se_deg,
        time_offset_uncertainty_us=offset_se_us,
        gyro_bias_uncertainty_rad_s=bias_se_rad_s,
        residual_rms_deg=float(np.rad2deg(np.sqrt((residual**2).sum(axis=1).mean()))),
        speed_correlation=correlation,
        intervals_used=int(keep.sum()),
        intervals_dropped=int((~keep).sum()),
        rate_rms_deg_s=(float(rates[0]), float(rates[1]), float(rates[2])),
    )


def _principal_rates_deg_s(camera: CameraIntervals) -> np.ndarray:
    """RMS angular rate (3,) deg/s about the principal axes of the camera's turning, largest
    first."""
    duration_s = (camera.end_us - camera.start_us)[:, None] * 1e-6
    rates = rotvec_from_rotation(camera.rotation) / duration_s
    second_moment = rates.T @ rates / len(rates)
    return np.rad2deg(np.sqrt(np.clip(np.linalg.eigvalsh(second_moment)[::-1], 0.0, None)))


def _time_offset_us(
    camera: CameraIntervals, attitude: GyroAttitude, max_offset_us: float
) -> tuple[float, float]:
    """The offset (us) at which the gyro's angular speeds correlate best with the camera's,
    and that correlation."""
    camera_angle = rotation_angle_deg(camera.rotation)

    def correlation(offset_us: float) -> float:
        gyro_angle = rotation_angle_deg(
            attitude.between(camera.start_us + offset_us, camera.end_us + offset_us)
        )
        return float(np.corrcoef(camera_angle, gyro_angle)[0, 1])

    coarse = np.arange(-max_offset_us, max_offset_us + COARSE_STEP_US / 2, COARSE_STEP_US)
    best = coarse[int(np.argmax([correlation(t) for t in coarse]))]
    fine = best + np.arange(-FINE_SPAN_US, FINE_SPAN_US + FINE_STEP_US / 2, FINE_STEP_US)
    scores = np.array([correlation(t) for t in fine])
    peak = int(np.argmax(scores))
    if 0 < peak < len(fine) - 1:  # the parabola through the peak and its neighbours
        left, middle, right = scores[peak - 1 : peak + 2]
        curvature = left - 2.0 * middle + right
        shift = 0.5 * (left - right) / curvature if curvature < 0 else 0.0
        return float(fine[peak] + shift * FINE_STEP_US), float(middle)
    return float(fine[peak]), float(scores[peak])


def _residuals(
    camera: CameraIntervals,
    attitude: GyroAttitude,
    rotation: np.ndarray,
    offset_us: float,
    bias_step_rad_s: np.ndarray,
) -> np.ndarray:
    """Per interval (M, 3), the rotation vector from the camera's measured rotation to the
    one the gyro predicts (the bias step taken out to first order)."""
    gyro = attitude.between(camera.start_us + offset_us, camera.end_us + offset_us)
    duration_s = (camera.end_us - camera.start_us)[:, None] * 1e-6
    gyro = gyro @ rotation_from_rotvec(-bias_step_rad_s[None, :] * duration_s)
    predicted = rotation @ gyro @ rotation.T
    return rotvec_from_rotation(np.transpose(camera.rotation, (0, 2, 1)) @ predicted)


@dataclass(frozen=True)
class _Refined:
    rotation: np.ndarray
    offset_us: float
    bias_step: np.ndarray  # the bias left in the gyro integrated with the bias so far


# The steps of the numerical derivatives: rotation (rad), offset (us), bias (rad/s).
_STEPS = np.array([1e-6, 1e-6, 1e-6, 5.0, 1e-4, 1e-4, 1e-4])


def _refine(
    camera: CameraIntervals, attitude: GyroAttitude, rotation: np.ndarray, offset_us: float
) -> _Refined:
    """Gauss-Newton on (rotation, offset, bias step) from ``rotation`` and ``offset_us``."""
    params = np.zeros(7)  # rotation change (rotvec), offset change, bias step

    def residuals(p: np.ndarray) -> np.ndarray:
        turned = rotation_from_rotvec(p[:3])[0] @ rotation
        return _residuals(camera, attitude, turned, offset_us + p[3], p[4:]).ravel()

    for _ in range(GAUSS_NEWTON_STEPS):
        base = residuals(params)
        jacobian = np.column_stack(
            [(residuals(params + np.eye(7)[j] * _STEPS[j]) - base) / _STEPS[j] for j in range(7)]
        )
        step = np.linalg.lstsq(jacobian, -base, rcond=None)[0]
        params = params + step
        if np.abs(step / _STEPS).max() < 1e-2:
            break
    return _Refined(rotation_from_rotvec(params[:3])[0] @ rotation, offset_us + float(params[3]),
                    params[4:])  # fmt: skip


def _jackknife(
    camera: CameraIntervals, attitude: GyroAttitude, fit: _Refined
) -> tuple[float, float, float]:
    """Standard errors of the rotation (deg, the largest axis'), the offset (us) and the bias
    (rad/s, the largest axis') from refits leaving out one of ``JACKKNIFE_BLOCKS`` stretches
    of the session in turn (neighbouring intervals share frames and motion, so their errors
    are not independent; a stretch holds such neighbours together)."""
    order = np.argsort(camera.start_us, kind="stable")
    estimates = []
    for block in np.array_split(order, JACKKNIFE_BLOCKS):
        keep = np.ones(len(camera), dtype=bool)
        keep[block] = False
        refit = _refine(camera.subset(keep), attitude, fit.rotation, fit.offset_us)
        turn = rotvec_from_rotation((refit.rotation @ fit.rotation.T)[None])[0]
        estimates.append(np.concatenate([turn, [refit.offset_us], refit.bias_step]))
    spread = np.asarray(estimates) - np.mean(estimates, axis=0)
    n = len(estimates)
    covariance = spread.T @ spread * (n - 1) / n
    return (
        float(np.rad2deg(np.sqrt(np.linalg.eigvalsh(covariance[:3, :3]).max()))),
        float(np.sqrt(covariance[3, 3])),
        float(np.sqrt(np.diag(covariance)[4:].max())),
    )
