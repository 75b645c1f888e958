"""Host model of the MCU clock: device time = host time + offset + drift * elapsed.

Fitted on ping exchanges. Each exchange gives the host send and receive times and the
device time the MCU stamped in between; its midpoint is the sample, its round-trip time
(RTT) bounds how wrong the midpoint can be. Samples whose RTT is well above the best
seen are discarded (they met a busy USB stack), then a least-squares line is fitted and
refitted without residual outliers (more than 4 robust sigmas).

The fit has a third term, the exchange's RTT above the smallest: when the extra delay of
a slow exchange falls on one side (a busy host or firmware answers late, after the MCU
stamped), its midpoint is off by up to half that extra, and a load that changes during
the window would otherwise tilt the fitted drift. The offset is read off at the
smallest RTT, where that bias vanishes; with symmetric jitter the term fits to zero.

The reported uncertainty is three standard errors (the larger of the textbook and a
jackknife estimate, see :class:`_Fit`) of the prediction plus an allowance
for an asymmetric link (up and down latencies that differ on average), taken as
``asymmetry_fraction`` (default 25 %) of half the smallest RTT. Half the smallest RTT is
the hard bound no asymmetry can exceed; it is reported as ``bound_us``. The host's own
wake-up when a reply arrives falls on the way back only (tens of microseconds in Python):
on the simulated link the midpoint's bias reached 9-17 % of the bound on a quiet host.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

MIN_SAMPLES = 8
MIN_SPAN_S = 1.0
JACKKNIFE_BLOCKS = 10
MIN_RTT_SPREAD_US = 1.0  # RTTs closer together than this leave the RTT term out of the fit


@dataclass(frozen=True)
class _Fit:
    """Least squares y = intercept + slope * x + rtt_slope * (rtt - rtt_min).

    x in s since t_ref, y in us. ``covariances`` are two estimates of the covariance of
    (intercept, slope, rtt_slope): the textbook one (independent residuals) and a
    delete-a-block jackknife over time (residuals correlated in bursts, as a busy host
    makes them); predictions take the larger.
    """

    t_ref_ns: float
    slope: float
    intercept: float
    covariances: tuple[np.ndarray, ...]
    n_used: int

    def variance(self, v: np.ndarray) -> float:
        """Variance of ``v @ coefficients`` (us^2 for an offset, ppm^2 for the drift)."""
        if not self.covariances:
            return float("inf")
        return max(float(v @ c @ v) for c in self.covariances)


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
        asymmetry_fraction: float = 0.25,
    ) -> None:
        if tick_hz <= 0:
            raise ValueError(f"a clock model needs a positive tick rate, got {tick_hz} Hz")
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
        design = np.column_stack([np.ones_like(x), x, rtt - rtt.min()])
        keep = rtt <= max(rtt.min() * self.rtt_gate, rtt.min() + 20.0)
        for _ in range(3):
            if keep.sum() < 4:
                break
            coef = np.linalg.lstsq(design[keep], y[keep], rcond=None)[0]
            residual = y - design @ coef
            sigma = 1.4826 * np.median(np.abs(residual[keep])) + 1e-3
            new_keep = keep & (np.abs(residual) <= 4 * sigma)
            if np.array_equal(new_keep, keep):
                break
            keep = new_keep
        # Without an RTT spread (a link of constant delay) the RTT term is left out.
        terms = 3 if keep.any() and np.ptp(rtt[keep]) >= MIN_RTT_SPREAD_US else 2
        a, ys = design[keep][:, :terms], y[keep]
        n = len(ys)
        if n < terms + 1 or np.linalg.cond(a.T @ a) > 1e12:
            return _Fit(t_ref_ns, 0.0, float(np.median(y)), (), n)
        coef = np.linalg.lstsq(a, ys, rcond=None)[0]
        residual = ys - a @ coef
        s2 = float(residual @ residual) / max(n - terms, 1)
        covariances = [s2 * np.linalg.inv(a.T @ a)]
        blocks = np.array_split(np.arange(n), min(JACKKNIFE_BLOCKS, n))
        if len(blocks) >= 4:
            drop_one = []
            for block in blocks:
                rest = np.ones(n, dtype=bool)
                rest[block] = False
                drop_one.append(np.linalg.lstsq(a[rest], ys[rest], rcond=None)[0])
            spread = np.array(drop_one) - np.mean(drop_one, axis=0)
            covariances.append((len(blocks) - 1) / len(blocks) * spread.T @ spread)
        padded = []
        for covariance in covariances:  # as (intercept, slope, rtt_slope) in every case
            full = np.zeros((3, 3))
            full[:terms, :terms] = covariance
            padded.append(full)
        return _Fit(t_ref_ns, float(coef[1]), float(coef[0]), tuple(padded), n)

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
        se = float(np.sqrt(fit.variance(np.array([1.0, x, 0.0]))))
        uncertainty = 3.0 * se + self.asymmetry_fraction * float(rtts.min()) / 2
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
            drift_uncertainty_ppm=3.0 * float(np.sqrt(fit.variance(np.array([0.0, 1.0, 0.0])))),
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
