"""Host model of the MCU clock: device time = host time + offset + drift * elapsed.

Fitted on ping exchanges. Each exchange gives the host send and receive times and the
device time the MCU stamped in between; its midpoint is the sample, its round-trip time
(RTT) bounds how wrong the midpoint can be. Samples whose RTT is well above the best
seen are discarded (they met a busy USB stack), then a least-squares line is fitted and
refitted without residual outliers (more than 4 robust sigmas).

The reported uncertainty is three standard errors of the prediction plus an allowance
for an asymmetric link (up and down latencies that differ on average), taken as
``asymmetry_fraction`` (default 10 %) of half the smallest RTT. Half the smallest RTT is
the hard bound no asymmetry can exceed; it is reported as ``bound_us``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

MIN_SAMPLES = 8
MIN_SPAN_S = 1.0


@dataclass(frozen=True)
class _Fit:
    """Least-squares line y = intercept + slope * x, x in s since t_ref, y in us."""

    t_ref_ns: float
    slope: float
    intercept: float
    s2: float  # residual variance, us^2
    x_mean: float
    sxx: float
    n_used: int


@dataclass(frozen=True)
class ClockEstimate:
    """The clock model's current fit; ``converged`` False comes with the reason."""

    offset_us: float  # device time minus host time at the evaluation instant
    drift_ppm: float
    drift_uncertainty_ppm: float  # three standard errors of the fitted drift
    uncertainty_us: float
    bound_us: float  # half the smallest RTT: the error no link asymmetry can exceed
    rtt_min_us: float
    rtt_median_us: float
    n_samples: int
    n_used: int
    span_s: float
    converged: bool
    reason: str

    def as_dict(self) -> dict:
        """JSON-ready form."""
        return dict(self.__dict__)


class ClockModel:
    """Estimates MCU time from host monotonic time; feed it :meth:`add_sample`."""

    def __init__(
        self,
        tick_hz: int,
        *,
        window: int = 400,
        rtt_gate: float = 1.5,
        target_uncertainty_us: float = 250.0,
        asymmetry_fraction: float = 0.1,
    ) -> None:
        self.tick_hz = tick_hz
        self.rtt_gate = rtt_gate
        self.asymmetry_fraction = asymmetry_fraction
        self.target_uncertainty_us = target_uncertainty_us
        self._samples: deque[tuple[int, float, float]] = deque(maxlen=window)
        self._fit: _Fit | None = None

    def reset(self) -> None:
        """Forget every sample (after an MCU reset its clock restarted)."""
        self._samples.clear()
        self._fit = None

    def add_sample(self, host_send_ns: int, host_recv_ns: int, device_ticks: int) -> None:
        """Add one ping exchange (host send/receive times, device stamp in ticks)."""
        mid_ns = (host_send_ns + host_recv_ns) // 2
        rtt_us = (host_recv_ns - host_send_ns) / 1000.0
        device_us = device_ticks * 1e6 / self.tick_hz
        self._samples.append((mid_ns, device_us - mid_ns / 1000.0, rtt_us))
        self._fit = None

    def _fitted(self) -> _Fit:
        if self._fit is None:
            self._fit = self._solve()
        return self._fit

    def _solve(self) -> _Fit:
        data = np.array(self._samples, dtype=np.float64)
        t_ref_ns = data[0, 0]
        x = (data[:, 0] - t_ref_ns) / 1e9
        y = data[:, 1]
        rtt = data[:, 2]
        keep = rtt <= max(rtt.min() * self.rtt_gate, rtt.min() + 20.0)
        for _ in range(3):
            if keep.sum() < 3:
                break
            slope, intercept = np.polyfit(x[keep], y[keep], 1)
            residual = y - (intercept + slope * x)
            sigma = 1.4826 * np.median(np.abs(residual[keep])) + 1e-3
            new_keep = keep & (np.abs(residual) <= 4 * sigma)
            if np.array_equal(new_keep, keep):
                break
            keep = new_keep
        xs, ys = x[keep], y[keep]
        n = len(xs)
        if n < 3:
            return _Fit(t_ref_ns, 0.0, float(np.median(y)), float("inf"), 0.0, 0.0, n)
        slope, intercept = np.polyfit(xs, ys, 1)
        residual = ys - (intercept + slope * xs)
        s2 = float(residual @ residual) / max(n - 2, 1)
        x_mean = float(xs.mean())
        sxx = float(((xs - x_mean) ** 2).sum())
        return _Fit(t_ref_ns, float(slope), float(intercept), s2, x_mean, sxx, n)

    def estimate(self, host_ns: int | None = None) -> ClockEstimate:
        """Fit and evaluate at ``host_ns`` (default: the newest sample)."""
        if not self._samples:
            inf = float("inf")
            return ClockEstimate(
                0.0, 0.0, inf, inf, inf, 0.0, 0.0, 0, 0, 0.0, False, "no ping samples"
            )
        fit = self._fitted()
        rtts = np.array([s[2] for s in self._samples])
        host_ns = self._samples[-1][0] if host_ns is None else host_ns
        x = (host_ns - fit.t_ref_ns) / 1e9
        n_used = fit.n_used
        span_s = (self._samples[-1][0] - self._samples[0][0]) / 1e9
        if fit.sxx > 0:
            se = float(np.sqrt(fit.s2 * (1.0 / n_used + (x - fit.x_mean) ** 2 / fit.sxx)))
            uncertainty = 3.0 * se + self.asymmetry_fraction * float(rtts.min()) / 2
        else:
            uncertainty = float("inf")
        reason = ""
        if n_used < MIN_SAMPLES:
            reason = f"only {n_used} usable ping samples, need {MIN_SAMPLES}"
        elif span_s < MIN_SPAN_S:
            reason = f"samples span {span_s:.2f} s, need {MIN_SPAN_S:.1f} s to measure drift"
        elif uncertainty > self.target_uncertainty_us:
            reason = (
                f"uncertainty {uncertainty:.1f} us above the {self.target_uncertainty_us:.0f} us "
                "target (a noisy link: keep pinging, or check the USB cabling/hub)"
            )
        return ClockEstimate(
            offset_us=fit.intercept + fit.slope * x,
            drift_ppm=fit.slope,  # us of offset per second of host time == ppm
            drift_uncertainty_ppm=(
                3.0 * float(np.sqrt(fit.s2 / fit.sxx)) if fit.sxx > 0 else float("inf")
            ),
            uncertainty_us=uncertainty,
            bound_us=float(rtts.min()) / 2,
            rtt_min_us=float(rtts.min()),
            rtt_median_us=float(np.median(rtts)),
            n_samples=len(self._samples),
            n_used=n_used,
            span_s=span_s,
            converged=not reason,
            reason=reason or "converged",
        )

    def device_us_at(self, host_ns: int) -> float:
        """Device time (us) at host monotonic time ``host_ns``."""
        return host_ns / 1000.0 + self.estimate(host_ns).offset_us

    def host_ns_at(self, device_us: float) -> int:
        """Host monotonic time (ns) at device time ``device_us`` (inverse of device_us_at)."""
        fit = self._fitted()
        t_ref_ns, slope, intercept = fit.t_ref_ns, fit.slope, fit.intercept
        # device_us = h/1000 + intercept + slope*(h - t_ref)/1e9, solved for h.
        h_us = (device_us - intercept + slope * t_ref_ns / 1e9) / (1.0 + slope * 1e-6)
        return int(round(h_us * 1000.0))
