"""Is the RS locked to FSIN? Its frames' phase against the MCU's RS trigger period, per run.

A locked RS starts each frame a fixed latency after its FSIN edge, so the phase of its
exposure starts (MCU time, modulo the RS period) stays put; a free-running RS (FSIN not
wired, not at 1.8 V, the sensor not in external sync) drifts through the period at the
difference of the two rates, and one on the wrong line (the GS line at another rate) jumps.
:class:`FsinLock` watches both from the start of a run and continuously: the phase spread
of the recent frames, and the phase drift fitted over the whole run. A constant phase off
the calibrated latency is not a lock problem (the frames are late or early: see
:mod:`rig.engine.pairing`).
"""

from __future__ import annotations

from collections import deque

FSIN_LOCK_FAULT = "RS not locked to FSIN"
MIN_FRAMES = 8  # frames before a verdict (the start of a run)
RECENT_FRAMES = 30
SPREAD_LIMIT_US = 2_000.0  # phase spread of the recent frames of a locked RS is far below
DRIFT_LIMIT_US = 1_000.0  # phase drift over the run, from a straight-line fit


class FsinLock:
    """The RS frames of one run against its RS trigger period (times in MCU microseconds)."""

    def __init__(self, start_us: float, period_us: float, rs_latency_us: float) -> None:
        self.start_us = start_us
        self.period_us = period_us
        self.rs_latency_us = rs_latency_us
        self._recent: deque[float] = deque(maxlen=RECENT_FRAMES)
        self._last_phase: float | None = None
        self._unwrap_us = 0.0
        self._first_s: float | None = None
        self._last_s = 0.0
        self._sums = [0, 0.0, 0.0, 0.0, 0.0]  # n, Sx, Sy, Sxx, Sxy

    def add_frame(self, exposure_start_us: float) -> None:
        """An RS frame's exposure start in MCU time (frames of earlier runs are ignored)."""
        since_edge_us = exposure_start_us - self.rs_latency_us - self.start_us
        if since_edge_us < -self.period_us / 2:
            return  # exposed before this run's first edge: not this run's frame
        phase = (since_edge_us + self.period_us / 2) % self.period_us - self.period_us / 2
        if self._last_phase is not None:
            step = phase - self._last_phase
            if step > self.period_us / 2:
                self._unwrap_us -= self.period_us
            elif step < -self.period_us / 2:
                self._unwrap_us += self.period_us
        self._last_phase = phase
        y = phase + self._unwrap_us
        x = exposure_start_us / 1e6
        if self._first_s is None:
            self._first_s = x
        x -= self._first_s
        self._last_s = x
        self._recent.append(y)
        s = self._sums
        s[0] += 1
        s[1] += x
        s[2] += y
        s[3] += x * x
        s[4] += x * y

    @property
    def frames(self) -> int:
        """RS frames of this run seen so far."""
        return int(self._sums[0])

    def spread_us(self) -> float:
        """Phase spread of the recent frames."""
        return max(self._recent) - min(self._recent) if self._recent else 0.0

    def drift_us(self) -> float:
        """Phase drift over the run so far, from a straight-line fit."""
        n, sx, sy, sxx, sxy = self._sums
        denominator = n * sxx - sx * sx
        if n < 2 or denominator <= 0:
            return 0.0
        return (n * sxy - sx * sy) / denominator * self._last_s

    def verdict(self) -> str | None:
        """None while locked or undecided; else the fault, what was measured and the fix."""
        if self.frames < MIN_FRAMES:
            return None
        spread, drift = self.spread_us(), self.drift_us()
        if spread <= SPREAD_LIMIT_US and abs(drift) <= DRIFT_LIMIT_US:
            return None
        return (
            f"{FSIN_LOCK_FAULT}: over {self.frames} RS frames their phase against the "
            f"{self.period_us:.0f} us trigger period spread {spread:.0f} us and drifted "
            f"{drift:+.0f} us (a locked RS stays within {SPREAD_LIMIT_US:.0f} us): the RS "
            "free-runs or follows another line. Check the RS FSIN wire (1.8 V logic, common "
            "ground), that the trigger lines are not swapped, and run rig doctor"
        )
