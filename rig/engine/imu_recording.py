"""A session's IMU stream: every sample placed on the MCU clock and committed with the session.

The IMU reports reach the session on the frame bus (``Topic.IMU``, a critical subscription:
none is dropped). Its samples are stamped on the camera board's clock; the session's own
pairs give the board-clock fit (``rig.engine.board_clock``): each RS frame's exposure start
on the board clock against its trigger edge plus the RS latency. Every ``FLUSH_S`` the
reports whose samples lie inside the fit's points (placed by interpolation, not
extrapolation: a report waits for the pairs of its time, about half a second) are placed
through the fit as it stands and committed in one transaction (a killed daemon loses at
most what was waiting), with each sample's time uncertainty: the fit's,
plus three sigmas of the IMU's own timestamp scatter, measured from how far its sample
intervals stray from their median (samples are taken at a fixed rate). Until the
fit's points span ``MIN_FIT_SPAN_S`` the samples wait, up to ``WAIT_FOR_FIT_S``; then (no
pairs at all) they are committed with no MCU time. At the end of the session the rest is
placed with the final fit. The session's events say what the stream was: the
IMU's identity when it starts, and at the end the samples, lost reports and the fit.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import deque

import numpy as np

from capture_sessions.format import CLOCK_RESTART_US, IMU_CLOCK_RESTARTED
from capture_sessions.recorder import SessionRecorder
from rig.backends.imu import ImuBatch, ImuInfo
from rig.engine.board_clock import BoardClockEstimate, BoardClockFit
from rig.engine.bus import FrameBus, Topic
from rig.engine.pairing import Pair

FLUSH_S = 0.25
WAIT_FOR_FIT_S = 10.0
MIN_FIT_SPAN_S = 1.0  # the fit places samples once its points span this much board time
SCATTER_INTERVALS = 2000  # newest sample intervals the IMU's timestamp scatter is taken from


class ImuRecording:
    """Places the IMU reports of one session on the MCU clock and commits them."""

    def __init__(
        self,
        recorder: SessionRecorder,
        bus: FrameBus,
        info: ImuInfo,
        rs_latency_us: float,
        rs_latency_uncertainty_us: float,
    ) -> None:
        self._recorder = recorder
        self._rs_latency_us = rs_latency_us
        self.fit = BoardClockFit(latency_uncertainty_us=rs_latency_uncertainty_us)
        self._subscription = bus.subscribe({Topic.IMU})
        self._waiting: list[ImuBatch] = []
        self._waiting_since_s: float | None = None
        self._last_rs_sequence: int | None = None
        self._last_report: int | None = None
        self._last_mcu_us: float | None = None
        self._commit_lock = threading.Lock()  # the flush thread and a clock restart
        self._intervals = {s: deque(maxlen=SCATTER_INTERVALS) for s in ("gyro", "accel")}
        self._last_time_ns: dict[str, int] = {}
        self.samples = 0
        self.reports_lost = 0
        self.error: Exception | None = None
        self._closing = threading.Event()
        recorder.log_event("imu", {"state": "recording", **dataclasses.asdict(info)})
        self._thread = threading.Thread(target=self._run, name="session-imu", daemon=True)
        self._thread.start()

    def on_pair(self, pair: Pair) -> None:
        """A pair of the session: its RS frame is a point of the board-clock fit. A pair
        earlier on the MCU clock than the last one means the MCU restarted its clock (a
        reset): what waits is placed with the fit of the old clock, and a new fit begins."""
        frame = pair.rs_frame
        if frame.sequence == self._last_rs_sequence:  # one RS frame in several pairs
            return
        self._last_rs_sequence = frame.sequence
        mcu_us = pair.rs_trigger_time_us + self._rs_latency_us
        if self._last_mcu_us is not None and mcu_us < self._last_mcu_us - CLOCK_RESTART_US:
            with self._commit_lock:
                self._commit(final=True)
                self.fit = BoardClockFit(latency_uncertainty_us=self.fit.latency_uncertainty_us)
            self._recorder.log_event("imu", {"state": IMU_CLOCK_RESTARTED})
        self._last_mcu_us = mcu_us
        self.fit.add(frame.device_time_ns, mcu_us)

    def close(self) -> None:
        """Commit what is left (placed with the final fit) and say how the stream went."""
        self._closing.set()
        self._subscription.wake()
        self._thread.join()
        self._subscription.close()
        try:
            self._commit(final=True)
        except Exception as error:  # the session's own close reports the recorder's failure
            self.error = self.error or error
        estimate = self.fit.estimate()
        detail = {"state": "ended", "samples": self.samples, "reports_lost": self.reports_lost}
        if estimate is not None:
            reference_ns = estimate.reference_board_us * 1e3
            detail.update(
                mcu_minus_board_us=estimate.offset_us - estimate.reference_board_us,
                mcu_minus_board_drift_ppm=estimate.drift_ppm,
                time_uncertainty_us=float(estimate.uncertainty_us(reference_ns)),
                fit_points=estimate.points,
            )
        if self.error is not None:
            detail["error"] = str(self.error)
        self._recorder.log_event("imu", detail)

    def _run(self) -> None:
        while not self._closing.is_set():
            for _, batch in self._subscription.drain(FLUSH_S):
                with self._commit_lock:
                    self._receive(batch)
            try:
                with self._commit_lock:
                    self._commit(final=False)
            except Exception as error:  # the recorder failed: the session ends on its own
                self.error = error
                return

    def _receive(self, batch: ImuBatch) -> None:
        if self._last_report is not None and batch.sequence > self._last_report + 1:
            self.reports_lost += batch.sequence - self._last_report - 1
        self._last_report = batch.sequence
        if self._waiting_since_s is None:
            self._waiting_since_s = time.monotonic()
        self._waiting.append(batch)
        for sensor, times_ns in (("gyro", batch.gyro_time_ns), ("accel", batch.accel_time_ns)):
            if not len(times_ns):
                continue
            previous = self._last_time_ns.get(sensor)
            stamps = times_ns if previous is None else np.concatenate([[previous], times_ns])
            self._intervals[sensor].extend(np.diff(stamps).tolist())  # a lost report: robust
            self._last_time_ns[sensor] = int(times_ns[-1])

    def timestamp_scatter_us(self, sensor: str) -> float:
        """Three sigmas of the IMU's timestamp scatter (robust, from its sample intervals)."""
        intervals = np.asarray(self._intervals[sensor], dtype=np.float64)
        if len(intervals) < 2:
            return 0.0
        deviation = np.abs(intervals - np.median(intervals))
        return 3.0 * 1.4826 * float(np.median(deviation)) / np.sqrt(2.0) / 1e3

    def _commit(self, final: bool) -> None:
        """Place and commit the waiting reports (only once the fit has points, unless
        they waited ``WAIT_FOR_FIT_S`` or the session ends)."""
        if not self._waiting:
            return
        estimate = self.fit.estimate()
        if estimate is not None and estimate.span_s < MIN_FIT_SPAN_S and not final:
            estimate = None
        waited_s = time.monotonic() - (self._waiting_since_s or time.monotonic())
        if final or (estimate is None and waited_s >= WAIT_FOR_FIT_S):
            ready, self._waiting = self._waiting, []
        elif estimate is None:
            return
        else:
            latest_ns = estimate.latest_board_us * 1e3
            ready = [b for b in self._waiting if _last_time_ns(b) <= latest_ns]
            self._waiting = [b for b in self._waiting if _last_time_ns(b) > latest_ns]
        if not ready:
            return
        scatter = {s: self.timestamp_scatter_us(s) for s in ("gyro", "accel")}
        rows = [row for batch in ready for row in _rows(batch, estimate, scatter)]
        self._recorder.append_imu(rows)
        self.samples += len(rows)
        self._waiting_since_s = time.monotonic() if self._waiting else None


def _last_time_ns(batch: ImuBatch) -> int:
    """The newest sample time of a report (board clock)."""
    times = [int(t[-1]) for t in (batch.gyro_time_ns, batch.accel_time_ns) if len(t)]
    return max(times, default=0)


def _rows(
    batch: ImuBatch, estimate: BoardClockEstimate | None, scatter_us: dict[str, float]
) -> list[tuple]:
    """The manifest rows of one report (``data_columns("imu")``); ``scatter_us`` is added
    to the fit's uncertainty per sensor."""
    rows = []
    for sensor, times_ns, values in (
        ("gyro", batch.gyro_time_ns, batch.gyro_rad_s),
        ("accel", batch.accel_time_ns, batch.accel_m_s2),
    ):
        if estimate is None:
            mcu_us = uncertainty_us = np.full(len(times_ns), np.nan)
        else:
            mcu_us = estimate.mcu_us(times_ns)
            uncertainty_us = estimate.uncertainty_us(times_ns) + scatter_us[sensor]
        for t, m, u, (x, y, z) in zip(times_ns, mcu_us, uncertainty_us, values, strict=True):
            placed = bool(np.isfinite(m))
            rows.append((sensor, batch.sequence, int(t), float(m) if placed else None,
                         float(u) if placed else None, float(x), float(y), float(z)))  # fmt: skip
    return rows
