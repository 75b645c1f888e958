"""The alignment run: the rig triggered without recording, so an aligning preview has pairs."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

from calibration.geometry import output_crop, output_geometry
from calibration.timing_model import anchor_from_trigger_times
from capture_sessions.timing import SessionTiming, plan_timing
from firmware_protocol.messages import TriggerEdge
from rig.backends.base import Frame
from rig.engine.pairing import Drop, Pair, Pairer

if TYPE_CHECKING:
    from rig.daemon.daemon import RigDaemon
    from rig.preview.hub import PreviewHub

ALIGNMENT_ANCHOR = 0.5


class AlignmentRun:
    """Triggers the rig without recording so an aligning preview has pairs to show.

    The MCU is armed with one GS offset at the middle anchor (per frame), planned like a
    session's. It yields to a session (stops its schedule and waits until the session has
    ended) and to device faults, and stops when the last aligning client goes.
    """

    def __init__(self, daemon: RigDaemon, hub: PreviewHub) -> None:
        self._daemon = daemon
        self._hub = hub
        config = daemon.config
        calibration = daemon.calibration
        crop = output_crop(calibration, config.capture.output_size, config.capture.crop)
        self._geometry = output_geometry(calibration, crop, daemon.rs_sensor.readout_direction)
        self._timing = SessionTiming(
            anchor_fractions=(ALIGNMENT_ANCHOR,),
            fps=config.capture.fps,
            rs_exposure_us=config.cameras.rs.exposure_us,
            gs_exposure_us=config.cameras.gs.exposure_us,
            gs_min_trigger_interval_us=config.cameras.gs.min_trigger_interval_us,
            mode="per_frame",
        )
        self._plan = plan_timing(
            self._timing,
            calibration.timing,
            self._geometry,
            daemon.sync.info.capabilities,
            calibration.calibration_id,
        )
        self.drops = 0
        self._trigger_base = 0
        self._pairer: Pairer | None = None
        self._lock = threading.Lock()
        self._idle = threading.Event()
        self._idle.set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="preview-align", daemon=True)
        self._thread.start()

    @property
    def armed(self) -> bool:
        """True while the MCU runs the alignment schedule."""
        return not self._idle.is_set()

    def add_frame(self, camera: str, frame: Frame) -> None:
        """Feed the running schedule's pairer (reader threads)."""
        pairer = self._pairer
        if pairer is not None:
            pairer.add_frame(camera, frame)

    def add_edge(self, edge: TriggerEdge) -> None:
        """Feed an achieved edge time to the running schedule's pairer (event thread)."""
        pairer = self._pairer
        if pairer is not None:
            pairer.add_edge(edge.channel, edge.frame_index, edge.slot, edge.device_time_ticks)

    def wait_idle(self, timeout_s: float = 5.0) -> None:
        """Block until the alignment schedule is stopped (the caller already set a session)."""
        self._idle.wait(timeout_s)

    def stop(self) -> None:
        """End the run: stop the schedule and the thread."""
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _may_arm(self) -> bool:
        daemon = self._daemon
        with self._lock:
            if daemon.session is not None or daemon.mcu_busy or self._stop.is_set():
                return False
            if daemon.fault and not daemon.recover_fault():
                return False
            self._idle.clear()
            return True

    def _run(self) -> None:
        sync = self._daemon.sync
        while not self._stop.is_set():
            if not sync.wait_converged(1.0).converged or not self._may_arm():
                self._stop.wait(0.2)
                continue
            try:
                self._segment()
            except Exception as error:  # the MCU failed: report it like a device fault
                self._daemon.report_fault(f"alignment run: {error}")
            finally:
                self._idle.set()

    def _segment(self) -> None:
        daemon = self._daemon
        sync = daemon.sync
        schedule = self._plan.schedule
        start_ticks = sync.run_schedule(schedule)
        cal = daemon.calibration.timing
        pairer = Pairer(
            schedule,
            start_ticks,
            sync.info.capabilities.tick_hz,
            cal.rs_latency_us,
            cal.gs_latency_us,
            sync.device_us_at,
            deadline_us=daemon.config.capture.pair_timeout_ms * 1000,
        )
        self._pairer = pairer
        try:
            while not (
                self._stop.is_set() or daemon.session is not None or daemon.mcu_busy or daemon.fault
            ):
                now_us = sync.device_us_at(time.monotonic_ns())
                if now_us is not None:
                    self._consume(pairer.poll(now_us))
                time.sleep(0.02)
        finally:
            self._pairer = None
            sync.stop()
            self._trigger_base += pairer.triggers_finalised

    def _consume(self, results: list[Pair | Drop]) -> None:
        cal = self._daemon.calibration.timing
        for result in results:
            if isinstance(result, Drop):
                self.drops += 1
                continue
            _, row_out = anchor_from_trigger_times(
                result.rs_trigger_time_us,
                result.gs_trigger_time_us,
                cal,
                result.rs_frame.exposure_us,
                result.gs_frame.exposure_us,
                self._geometry,
            )
            self._hub.offer_pair(result, self._trigger_base + result.frame_index, row_out)
