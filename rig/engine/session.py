"""One capture session inside the daemon: plan, trigger, pair, register, record, end.

The plan is solved and checked before anything is armed, so an infeasible request is
refused with the solver's message and nothing changes. While recording, every RS
trigger ends as pairs or counted drops (see :mod:`rig.engine.pairing`). Faults pause the
session: an MCU reset (re-handshake, reload the schedule, go on) or a lost camera (stop
triggering until it is back, or end after ``device_timeout_s``). A full disk ends it at
once with every committed pair kept.
"""

from __future__ import annotations

import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from calibration.geometry import output_crop, output_geometry
from calibration.model import RigCalibration
from calibration.registration import RegistrationMaps, build_maps
from calibration.timing_model import anchor_from_trigger_times
from capture_sessions.recorder import PairTiming, RecorderError, SessionRecorder
from capture_sessions.timing import SessionTiming, TimingPlan, plan_timing
from rig.engine.pairing import Drop, Pair, Pairer
from strictdata import to_dict

if TYPE_CHECKING:
    from rig.daemon.daemon import RigDaemon

POLL_INTERVAL_S = 0.02
CLOCK_WAIT_S = 5.0
FIRST_FRAMES_TIMEOUT_S = 3.0


@dataclass(frozen=True)
class SessionRequest:
    """What `rig session start` asks for."""

    scene: str
    anchors: tuple[float, ...]
    tags: dict = field(default_factory=dict)
    duration_s: float | None = None
    pairs: int | None = None
    raw: bool = False
    mode: str = ""  # "" = the config's capture.mode


class SessionRun:
    """A session being recorded; :meth:`start` returns once recording has begun."""

    def __init__(self, daemon: RigDaemon, request: SessionRequest) -> None:
        self.daemon = daemon
        self.request = request
        config = daemon.config
        calibration: RigCalibration = daemon.calibration
        caps = daemon.sync.info.capabilities
        self.crop = output_crop(calibration, config.capture.output_size, config.capture.crop)
        self.geometry = output_geometry(calibration, self.crop, daemon.rs_sensor.readout_direction)
        self.timing = SessionTiming(
            anchor_fractions=tuple(request.anchors),
            fps=config.capture.fps,
            rs_exposure_us=config.cameras.rs.exposure_us,
            gs_exposure_us=config.cameras.gs.exposure_us,
            gs_min_trigger_interval_us=config.cameras.gs.min_trigger_interval_us,
            mode=request.mode or config.capture.mode,
        )
        # Refusals (infeasible plan, bad names) happen here, before anything is armed.
        self.plan: TimingPlan = plan_timing(
            self.timing, calibration.timing, self.geometry, caps, calibration.calibration_id
        )
        self.maps: RegistrationMaps = build_maps(calibration, self.crop)
        from rig import __version__

        self.recorder = SessionRecorder.create(
            config.data_root,
            scene=request.scene,
            tags=request.tags,
            calibration_id=calibration.calibration_id,
            software_version=__version__,
            rig_config=to_dict(config),
            calibration=calibration.as_dict(),
            plan={
                "request": to_dict(request),
                "timing": to_dict(self.timing),
                "schedule": self.plan.schedule.fields_dict(),
                "mode": self.plan.mode,
                "anchors": [to_dict(a) for a in self.plan.anchors],
            },
            raw=request.raw,
            compress_pairs=config.capture.compress_pairs,
        )
        self.session_id = self.recorder.session_id
        self.session_dir = self.recorder.session_dir
        self.pairs_recorded = 0
        self.pairs_submitted = 0
        self.drops = 0
        self.triggers = 0
        self.started_s = time.monotonic()
        self.end_reason = ""
        self.ended = threading.Event()
        self._stop_requested = threading.Event()
        self._trigger_base = 0
        self._segment_results = 0
        self._pairer: Pairer | None = None
        self._thread = threading.Thread(target=self._run, name="session", daemon=True)

    # -- control ---------------------------------------------------------------------------

    def start(self) -> None:
        """Begin: trigger, then record in the background."""
        self._thread.start()

    def stop(self, reason: str = "stopped by user") -> None:
        """Ask the session to end; returns at once."""
        self.end_reason = self.end_reason or reason
        self._stop_requested.set()

    def summary(self) -> dict[str, Any]:
        """Status of the session for `rig status`."""
        return {
            "session_id": self.session_id,
            "session_dir": str(self.session_dir),
            "scene": self.request.scene,
            "pairs": self.pairs_recorded,
            "drops": self.drops,
            "triggers": self.triggers,
            "elapsed_s": round(time.monotonic() - self.started_s, 2),
            "mode": self.plan.mode,
            "running": not self.ended.is_set(),
            "end_reason": self.end_reason,
        }

    @property
    def pairer(self) -> Pairer | None:
        """The pairer of the schedule run in progress (the daemon feeds it frames)."""
        return self._pairer

    # -- the session thread ----------------------------------------------------------------

    def _run(self) -> None:
        normal = False
        try:
            normal = self._record()
        except RecorderError as error:
            self.end_reason = str(error)
        except Exception as error:  # a bug must still close the session cleanly
            self.end_reason = f"internal error: {error}"
            traceback.print_exc()
        finally:
            self._finish(normal)

    def _record(self) -> bool:
        """Run schedule segments until the session ends; True if it ended normally."""
        while True:
            outcome = self._segment()
            if outcome == "done":
                return True
            if outcome == "failed":
                return False
            # "paused": a device fault; wait for it to clear, then run another segment.
            if not self._wait_devices():
                return False

    def _segment(self) -> str:
        daemon = self.daemon
        sync = daemon.sync
        estimate = sync.wait_converged(CLOCK_WAIT_S)
        if not estimate.converged:
            self.end_reason = f"clock not converged: {estimate.reason}"
            return "failed"
        daemon.fault = ""
        start_ticks = sync.run_schedule(self.plan.schedule)
        cal = daemon.calibration.timing
        pairer = Pairer(
            self.plan.schedule,
            start_ticks,
            sync.info.capabilities.tick_hz,
            cal.rs_latency_us,
            cal.gs_latency_us,
            sync.device_us_at,
            deadline_us=daemon.config.capture.pair_timeout_ms * 1000,
        )
        self.recorder.log_event(
            "schedule_started",
            {"start_time_ticks": str(start_ticks), "boot_id": f"{sync.info.boot_id:08x}"},
        )
        self._pairer = pairer
        self._segment_results = 0
        segment_started = time.monotonic()
        outcome = "done"
        try:
            while True:
                now_us = sync.device_us_at(time.monotonic_ns())
                if now_us is not None:
                    self._consume(pairer.poll(now_us))
                if self.recorder.failure is not None:
                    self.end_reason = str(self.recorder.failure)
                    outcome = "failed"
                    break
                if daemon.fault:
                    self.recorder.log_event("pause", {"reason": daemon.fault})
                    outcome = "paused"
                    break
                if self._target_reached() or self._stop_requested.is_set():
                    break
                if (
                    pairer.stats.rs_frames == 0
                    and time.monotonic() - segment_started > FIRST_FRAMES_TIMEOUT_S
                ):
                    self.end_reason = (
                        f"armed but no RS frames for {FIRST_FRAMES_TIMEOUT_S:.0f} s: check the "
                        "RS trigger wiring (FSIN, 1.8 V logic), the sensor mode, and that the "
                        "camera is in external-sync mode"
                    )
                    outcome = "failed"
                    break
                time.sleep(POLL_INTERVAL_S)
        finally:
            self._end_segment(pairer, outcome)
        return outcome

    def _end_segment(self, pairer: Pairer, outcome: str) -> None:
        daemon = self.daemon
        stop_us = daemon.fault_device_us if outcome == "paused" else None
        if stop_us is None:
            stop_us = daemon.sync.device_us_at(time.monotonic_ns())
        try:
            daemon.sync.stop()
        except Exception as error:  # the MCU may be the device that failed
            self.recorder.log_event("stop_failed", {"error": str(error)})
        # Let the frames of the last triggers arrive, then account for every trigger.
        time.sleep(pairer.deadline_us / 1e6 + 0.1)
        if stop_us is None:
            stop_us = pairer.last_poll_us
        self._consume(pairer.finish(stop_us))
        self.recorder.log_event(
            "segment_end",
            {
                "outcome": outcome,
                "rs_triggers": pairer.triggers_finalised,
                "slot_results": self._segment_results,
                "frames": {
                    "rs": pairer.stats.rs_frames,
                    "gs": pairer.stats.gs_frames,
                    "unmatched": pairer.stats.unmatched_frames,
                    "duplicates": pairer.stats.duplicate_frames,
                },
                "edge_events": pairer.stats.edge_events,
            },
        )
        self._trigger_base += pairer.triggers_finalised
        self._pairer = None

    def _consume(self, results: list[Pair | Drop]) -> None:
        self._segment_results += len(results)
        for result in results:
            if isinstance(result, Drop):
                self.drops += 1
                self.recorder.note_drop(
                    self._trigger_base + result.frame_index, result.slot, result.reason
                )
            else:
                self._record_pair(result)
        pairer = self._pairer
        self.triggers = self._trigger_base + (pairer.triggers_finalised if pairer else 0)

    def _record_pair(self, pair: Pair) -> None:
        anchor = next(a for a in self.plan.anchors if a.slot == pair.slot)
        cal = self.daemon.calibration.timing
        e_rs, e_gs = pair.rs_frame.exposure_us, pair.gs_frame.exposure_us
        k, row_out = anchor_from_trigger_times(
            pair.rs_trigger_time_us, pair.gs_trigger_time_us, cal, e_rs, e_gs, self.geometry
        )
        rs_out, gs_out = self.maps.register(pair.rs_frame.image, pair.gs_frame.image)
        wall_offset_ns = time.time_ns() - time.monotonic_ns()
        timing = PairTiming(
            anchor_fraction=anchor.anchor_fraction,
            anchor_row_output=row_out,
            anchor_row_sensor=k,
            gs_delay_us_commanded=anchor.gs_delay_us_commanded,
            gs_delay_us_achieved=pair.gs_trigger_time_us - pair.rs_trigger_time_us,
            rs_trigger_time_us=pair.rs_trigger_time_us,
            gs_trigger_time_us=pair.gs_trigger_time_us,
            rs_exposure_us=e_rs,
            gs_exposure_us=e_gs,
            line_time_us=cal.line_time_us,
            rs_frame_seq=pair.rs_frame.sequence,
            gs_frame_seq=pair.gs_frame.sequence,
            host_time_ns=pair.rs_frame.host_time_ns + wall_offset_ns,
            rs_trigger_index=self._trigger_base + pair.frame_index,
            anchor_slot=pair.slot,
        )
        raw = (pair.rs_frame.image, pair.gs_frame.image) if self.request.raw else (None, None)
        future = self.recorder.submit(timing, rs_out, gs_out, *raw)
        self.daemon.preview.offer_pair(pair, timing.rs_trigger_index, row_out, (rs_out, gs_out))
        self.pairs_submitted += 1
        future.add_done_callback(self._on_committed)

    def _on_committed(self, future) -> None:
        if future.exception() is None:
            self.pairs_recorded += 1

    def _target_reached(self) -> bool:
        request = self.request
        if request.pairs is not None and self.pairs_submitted >= request.pairs:
            self.end_reason = self.end_reason or "pairs reached"
            return True
        if request.duration_s is not None and (
            time.monotonic() - self.started_s >= request.duration_s
        ):
            self.end_reason = self.end_reason or "duration reached"
            return True
        return False

    def _wait_devices(self) -> bool:
        """After a pause: wait until the fault clears; False if it outlasts the timeout."""
        daemon = self.daemon
        fault = daemon.fault
        limit = daemon.config.capture.device_timeout_s
        deadline = time.monotonic() + limit
        while time.monotonic() < deadline and not self._stop_requested.is_set():
            if daemon.recover_fault():
                self.recorder.log_event("resume", {"after": fault})
                return True
            time.sleep(0.1)
        if self._stop_requested.is_set():
            return False
        self.end_reason = f"device lost: {fault} (not back after {limit:.0f} s)"
        return False

    def _finish(self, normal: bool) -> None:
        if not self.end_reason:
            self.end_reason = "ended"
        try:
            self.recorder.close(self.end_reason, normal)
        except Exception as error:  # report, but never leave the session marked running
            self.end_reason = f"{self.end_reason}; closing failed: {error}"
        self.ended.set()
        self.daemon.session_ended(self)
