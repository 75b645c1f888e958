"""The schedule-run loop every run uses: arm, pair, poll, stop, finish.

A run (a session segment, the preview's alignment run, the board-view capture, an LED
sweep step) supplies the schedule and a :class:`ScheduleClient`: what it does with the
frames and the pairing results, and when it is done. The loop starts the schedule, feeds
the run's frames and edges from a critical bus subscription to a :class:`Pairer`, polls it,
pauses on a device fault, and at the end stops the MCU, waits for the last frames and
accounts for every trigger the MCU produced (:meth:`Pairer.finish`).

Two run checks (``run_checks``) turn what the loop sees into a fault that pauses the run
with its reason: an RS that is not locked to FSIN (:mod:`rig.engine.fsin_lock`, from the
start of the run and continuously), and frames that keep missing the pairing window by
the same offset (:meth:`Pairer.late_offset`: the calibrated latency is off). Waiting does
not clear them (:func:`is_run_check_fault`): a session ends with the reason.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

from firmware_protocol.messages import SetSchedule, TriggerEdge
from rig.backends.base import Frame
from rig.engine.bus import CameraFrame, FrameBus, Subscription, Topic
from rig.engine.context import RigContext
from rig.engine.faults import FaultMonitor
from rig.engine.fsin_lock import FSIN_LOCK_FAULT, FsinLock
from rig.engine.pairing import Drop, Pair, Pairer
from rig.engine.ports import SyncPort

POLL_INTERVAL_S = 0.02
SETTLE_TIMEOUT_S = 10.0  # longest wait for a client's late frames after the stop
TIMING_OFFSET_FAULT = "frames miss the pairing window"


def is_run_check_fault(fault: str) -> bool:
    """True for a fault of the run checks (wiring or calibration: waiting does not fix it)."""
    return fault.startswith((FSIN_LOCK_FAULT, TIMING_OFFSET_FAULT))


class SegmentOutcome(Enum):
    """How one schedule run ended."""

    DONE = "done"  # the run's target, or a stop
    PAUSED = "paused"  # a device fault
    FAILED = "failed"  # the run cannot go on


@dataclass(frozen=True)
class RunPorts:
    """What a run is given instead of the daemon."""

    context: RigContext
    sync: SyncPort
    bus: FrameBus
    faults: FaultMonitor


class ScheduleClient(Protocol):
    """What a run does inside the loop (all called in the loop's thread)."""

    def started(self, start_ticks: int, pairer: Pairer) -> None:
        """The schedule runs from ``start_ticks``; ``pairer`` pairs its frames."""
        ...

    def on_frame(self, camera: str, frame: Frame) -> None:
        """A camera frame of this run (also given to the pairer); ``frame.lost``: no pixels."""
        ...

    def on_results(self, results: list[Pair | Drop]) -> None:
        """Pairs and drops of finalised triggers."""
        ...

    def check(self, pairer: Pairer) -> SegmentOutcome | None:
        """After each poll: None to go on, else how the run ends."""
        ...

    def on_pause(self, fault: str) -> None:
        """A device fault ends the run as PAUSED (called before the MCU is stopped)."""
        ...


@dataclass(frozen=True)
class SegmentResult:
    """How a schedule run ended and what its pairer saw."""

    outcome: SegmentOutcome
    start_ticks: int
    pairer: Pairer
    stop_error: str  # "" unless stopping the MCU failed


def run_schedule(
    ports: RunPorts,
    schedule: SetSchedule,
    client: ScheduleClient,
    *,
    deadline_us: float,
    settle_s: float | None = None,
    settled: Callable[[], bool] | None = None,
    run_checks: bool = True,
) -> SegmentResult:
    """Run ``schedule`` until ``client.check`` ends it or a fault pauses it; account for it.

    After the stop the loop waits ``settle_s`` (default: the pairing deadline plus 0.1 s)
    for the frames of the last triggers, or, with ``settled``, until it returns True (the
    client has its frames; at most ``SETTLE_TIMEOUT_S``). Then it finalises every trigger
    fired before the stop (before the fault, for a pause) and hands the results to the client.
    ``run_checks=False`` leaves out the FSIN-lock and late-frame checks (for a run that
    measures the timing itself).
    """
    sync, faults = ports.sync, ports.faults
    cal = ports.context.calibration.timing
    start_ticks = sync.run_schedule(schedule)
    subscription = ports.bus.subscribe({Topic.FRAME, Topic.EDGE, Topic.LOST})
    pairer = Pairer(
        schedule,
        start_ticks,
        sync.info.capabilities.tick_hz,
        cal.rs_latency_us,
        cal.gs_latency_us,
        sync.device_us_at,
        deadline_us=deadline_us,
    )
    lock = FsinLock(start_ticks * pairer.tick_us, pairer.period_us, cal.rs_latency_us)
    outcome = SegmentOutcome.DONE
    stop_error = ""
    try:
        client.started(start_ticks, pairer)
        while True:
            _feed(subscription, pairer, client, lambda frame: _add_rs(sync, lock, frame))
            now_us = sync.device_us_at(time.monotonic_ns())
            if now_us is not None:
                client.on_results(pairer.poll(now_us))
            if run_checks:
                _check_run(faults, lock, pairer)
            fault = faults.current
            if fault:
                client.on_pause(fault)
                outcome = SegmentOutcome.PAUSED
                break
            ended = client.check(pairer)
            if ended is not None:
                outcome = ended
                break
            time.sleep(POLL_INTERVAL_S)
    finally:
        stop_us = faults.device_us if outcome is SegmentOutcome.PAUSED else None
        if stop_us is None:
            stop_us = sync.device_us_at(time.monotonic_ns())
        try:
            sync.stop()
        except Exception as error:  # the MCU may be the device that failed
            stop_error = str(error) or type(error).__name__
        if settled is None:
            time.sleep(deadline_us / 1e6 + 0.1 if settle_s is None else settle_s)
        else:
            _settle(subscription, pairer, client, settled)
        if stop_us is None:
            stop_us = pairer.last_poll_us
        _feed(subscription, pairer, client)
        subscription.close()
        client.on_results(pairer.finish(stop_us))
    return SegmentResult(outcome, start_ticks, pairer, stop_error)


def _add_rs(sync: SyncPort, lock: FsinLock, frame: Frame) -> None:
    device_us = sync.device_us_at(frame.host_time_ns)
    if device_us is not None:
        lock.add_frame(device_us)


def _check_run(faults: FaultMonitor, lock: FsinLock, pairer: Pairer) -> None:
    """Report a lost FSIN lock or a constant late offset as the run's fault."""
    unlocked = lock.verdict()
    if unlocked:
        faults.report(unlocked)
        return
    late = pairer.late_offset()
    if late is not None:
        faults.report(f"{TIMING_OFFSET_FAULT}: {late.describe()}")


def _settle(
    subscription: Subscription,
    pairer: Pairer,
    client: ScheduleClient,
    settled: Callable[[], bool],
) -> None:
    deadline_s = time.monotonic() + SETTLE_TIMEOUT_S
    while time.monotonic() < deadline_s:
        _feed(subscription, pairer, client)
        if settled():
            return
        time.sleep(POLL_INTERVAL_S)


def _feed(
    subscription: Subscription,
    pairer: Pairer,
    client: ScheduleClient,
    on_rs_frame: Callable[[Frame], None] = lambda _: None,
) -> None:
    for topic, item in subscription.drain():
        # A LOST item is a frame exposed whose pixels were lost: the pairer names its drop.
        if topic in (Topic.FRAME, Topic.LOST):
            assert isinstance(item, CameraFrame)
            pairer.add_frame(item.camera, item.frame)
            client.on_frame(item.camera, item.frame)
            if item.camera == "rs":
                on_rs_frame(item.frame)
        elif isinstance(item, TriggerEdge):
            pairer.add_edge(item.channel, item.frame_index, item.slot, item.device_time_ticks)


class ClientBase:
    """Defaults of a :class:`ScheduleClient` that ignores what it does not need."""

    def started(self, start_ticks: int, pairer: Pairer) -> None:
        """Nothing to do at the start."""

    def on_frame(self, camera: str, frame: Frame) -> None:
        """Frames only matter through the pairer."""

    def on_results(self, results: list[Pair | Drop]) -> None:
        """Results are not used."""

    def check(self, pairer: Pairer) -> SegmentOutcome | None:
        """Never ends by itself."""
        return None

    def on_pause(self, fault: str) -> None:
        """A pause needs no bookkeeping."""
