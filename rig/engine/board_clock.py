"""The camera board's clock on the MCU clock, fitted from RS frames paired with their edges.

Each paired RS frame gives one point: its exposure start on the board's clock (the frame's
``device_time_ns``) against the same instant on the MCU clock, its RS trigger edge plus the
RS latency of the calibration in force. A line ``mcu_us = offset_us + rate * (board_us -
reference_us)`` over the newest ``window`` points gives the offset and the drift; points
more than ``OUTLIER_SIGMAS`` robust sigmas off a first fit (a mispaired frame) are left
out. The uncertainty at a time is three standard errors of the line there (from the
points' scatter) plus the RS latency's calibrated uncertainty, which shifts every point
alike and which the scatter cannot show. IMU samples are placed on the MCU clock through it.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass

import numpy as np

DEFAULT_WINDOW = 900  # points: 30 s of RS frames at 30 fps
MIN_POINTS = 10
OUTLIER_SIGMAS = 5.0
MIN_SIGMA_US = 0.5  # floor of the robust scatter (us)


@dataclass(frozen=True)
class BoardClockEstimate:
    """The fitted map from board time to MCU time, and how far to trust it."""

    reference_board_us: float  # the points' mean board time
    offset_us: float  # MCU time at the reference
    rate: float  # MCU microseconds per board microsecond (1 + drift)
    slope_se: float  # standard errors of the line's two coefficients
    offset_se_us: float
    scatter_us: float  # residual standard deviation of the points used
    latency_uncertainty_us: float  # the RS latency's, from the calibration
    points: int
    span_s: float  # board time the points cover

    @property
    def drift_ppm(self) -> float:
        """MCU clock minus board clock, in parts per million."""
        return (self.rate - 1.0) * 1e6

    def mcu_us(self, board_ns: np.ndarray | int) -> np.ndarray:
        """MCU times (us) of board times (ns)."""
        board_us = np.asarray(board_ns, dtype=np.float64) / 1e3
        return self.offset_us + self.rate * (board_us - self.reference_board_us)

    def uncertainty_us(self, board_ns: np.ndarray | int) -> np.ndarray:
        """Three standard errors of the fitted line at ``board_ns``, plus the latency's."""
        dx = np.asarray(board_ns, dtype=np.float64) / 1e3 - self.reference_board_us
        line_se = np.sqrt(self.offset_se_us**2 + (dx * self.slope_se) ** 2)
        return 3.0 * line_se + self.latency_uncertainty_us


class BoardClockFit:
    """The running fit (thread-safe): points come from the pairer, estimates go to the IMU."""

    def __init__(self, window: int = DEFAULT_WINDOW, latency_uncertainty_us: float = 0.0) -> None:
        self._points: collections.deque[tuple[float, float]] = collections.deque(maxlen=window)
        self._lock = threading.Lock()
        self.latency_uncertainty_us = latency_uncertainty_us

    def add(self, board_ns: int, mcu_us: float) -> None:
        """One RS frame: its exposure start on the board clock and on the MCU clock."""
        with self._lock:
            self._points.append((board_ns / 1e3, mcu_us))

    def estimate(self) -> BoardClockEstimate | None:
        """The fit of the points so far; None with fewer than ``MIN_POINTS`` good ones."""
        with self._lock:
            points = np.array(self._points, dtype=np.float64).reshape(-1, 2)
        if len(points) < MIN_POINTS:
            return None
        board_us, mcu_us = points[:, 0], points[:, 1]
        keep = np.ones(len(points), dtype=bool)
        for _ in range(2):  # fit, drop the outliers, fit again
            fit = _line(board_us[keep], mcu_us[keep])
            if fit is None:
                return None
            residual = mcu_us - (fit[0] + fit[1] * (board_us - fit[2]))
            sigma = 1.4826 * float(np.median(np.abs(residual[keep]))) + MIN_SIGMA_US
            keep = np.abs(residual) <= OUTLIER_SIGMAS * sigma
            if keep.sum() < MIN_POINTS:
                return None
        offset, rate, reference = _line(board_us[keep], mcu_us[keep]) or (0.0, 1.0, 0.0)
        used_board, used_mcu = board_us[keep], mcu_us[keep]
        residual = used_mcu - (offset + rate * (used_board - reference))
        n = len(used_board)
        scatter = float(np.sqrt((residual @ residual) / max(n - 2, 1)))
        spread = float(((used_board - reference) ** 2).sum())
        return BoardClockEstimate(
            reference_board_us=reference,
            offset_us=offset,
            rate=rate,
            slope_se=scatter / np.sqrt(spread) if spread > 0 else float("inf"),
            offset_se_us=scatter / np.sqrt(n),
            scatter_us=scatter,
            latency_uncertainty_us=self.latency_uncertainty_us,
            points=n,
            span_s=float(used_board.max() - used_board.min()) / 1e6,
        )


def _line(board_us: np.ndarray, mcu_us: np.ndarray) -> tuple[float, float, float] | None:
    """(offset at the mean board time, rate, that mean) of the least-squares line."""
    if len(board_us) < 2:
        return None
    reference = float(board_us.mean())
    dx = board_us - reference
    spread = float(dx @ dx)
    if spread <= 0:
        return None
    rate = float(dx @ (mcu_us - mcu_us.mean())) / spread
    return float(mcu_us.mean()), rate, reference
