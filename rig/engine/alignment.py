"""The alignment run: the rig triggered without recording, so an aligning preview has pairs."""

from __future__ import annotations

import threading

from calibration.timing_model import anchor_from_trigger_times
from capture_sessions.timing import plan_timing
from rig.engine.bus import PairEvent
from rig.engine.lease import Lease, McuLease
from rig.engine.pairing import Drop, Pair, Pairer
from rig.engine.schedule_run import ClientBase, RunPorts, SegmentOutcome, run_schedule

ALIGNMENT_ANCHOR = 0.5
HOLDER = "the preview's alignment run"


class AlignmentRun(ClientBase):
    """Triggers the rig without recording so an aligning preview has pairs to show.

    The MCU is armed with one GS offset at the middle anchor (per frame), planned like a
    session's, through the schedule-run loop; its pairs go to the frame bus. It holds the
    MCU lease *yielding*: a session or a calibration capture takes the MCU over (the
    schedule is stopped first), and the run re-arms once the MCU is free. It pauses on
    device faults and stops when :meth:`stop` is called.
    """

    def __init__(self, ports: RunPorts, lease: McuLease) -> None:
        self._ports = ports
        self._mcu = lease
        context = ports.context
        calibration = context.calibration
        self._geometry = context.session_geometry().geometry
        self._plan = plan_timing(
            context.session_timing((ALIGNMENT_ANCHOR,), "per_frame"),
            calibration.timing,
            self._geometry,
            ports.sync.info.capabilities,
            calibration.calibration_id,
        )
        self.drops = 0
        self._trigger_base = 0
        self._lease: Lease | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="preview-align", daemon=True)
        self._thread.start()

    @property
    def armed(self) -> bool:
        """True while the run holds the MCU."""
        lease = self._lease
        return lease is not None and not lease.released

    def stop(self) -> None:
        """End the run: stop the schedule and the thread."""
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _take_mcu(self) -> Lease | None:
        lease = self._mcu.try_acquire_yielding(HOLDER)
        if lease is None:
            return None
        faults = self._ports.faults
        if faults.current and not faults.recover():
            lease.release()
            return None
        return lease

    def _run(self) -> None:
        sync = self._ports.sync
        while not self._stop.is_set():
            if not sync.wait_converged(1.0).converged:
                self._stop.wait(0.2)
                continue
            lease = self._take_mcu()
            if lease is None:
                self._stop.wait(0.2)
                continue
            self._lease = lease
            try:
                result = run_schedule(
                    self._ports,
                    self._plan.schedule,
                    self,
                    deadline_us=self._ports.context.pair_deadline_us,
                )
                self._trigger_base += result.pairer.triggers_finalised
                if result.stop_error:
                    self._ports.faults.report(f"alignment run: {result.stop_error}")
            except Exception as error:  # the MCU failed: report it like a device fault
                self._ports.faults.report(f"alignment run: {error}")
            finally:
                lease.release()

    def check(self, pairer: Pairer) -> SegmentOutcome | None:
        """Done when stopped or when another run wants the MCU."""
        lease = self._lease
        if self._stop.is_set() or (lease is not None and lease.yield_requested.is_set()):
            return SegmentOutcome.DONE
        return None

    def on_results(self, results: list[Pair | Drop]) -> None:
        """Count the drops; put each pair, with its anchor row, on the bus."""
        cal = self._ports.context.calibration.timing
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
            self._ports.bus.publish_pair(
                PairEvent(result, self._trigger_base + result.frame_index, row_out)
            )
