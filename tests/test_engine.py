"""The run engine without a daemon: the schedule-run loop, the frame bus, faults, the lease.

A fake sync port runs schedules on the host clock (1 tick = 1 us, MCU time = host time) and
the test plays the cameras: it publishes frames on the bus at the times the triggers expose.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from calibration.timing_model import ReadoutDirection
from firmware_protocol.link import DeviceInfo
from firmware_protocol.messages import SetSchedule
from firmware_protocol.schedule import Capabilities, build_schedule
from rig.backends.base import Frame, SensorInfo, ShutterType
from rig.backends.sim.rig import SimRigConfig, truth_calibration
from rig.config import RigConfig
from rig.engine.bus import FrameBus, Topic
from rig.engine.context import RigContext
from rig.engine.faults import FaultMonitor
from rig.engine.lease import McuBusyError, McuLease
from rig.engine.pairing import NO_GS_FRAME, Drop, Pair, Pairer
from rig.engine.schedule_run import ClientBase, RunPorts, SegmentOutcome, run_schedule

TICK_HZ = 1_000_000
PERIOD_US = 20_000.0
GS_OFFSET_US = 5_000.0
DEADLINE_US = 60_000.0
SENSOR = SensorInfo("fake", ShutterType.ROLLING, 4, 4, 4, ReadoutDirection.TOP_DOWN, False)
CAPS = Capabilities(TICK_HZ, 10, 8, 16, True, 2, 3)


class FakeSync:
    """Runs schedules on the host clock; records stops."""

    def __init__(self, *, stop_fails: bool = False) -> None:
        self.info = DeviceInfo("fake", 0x1234, 1, "test", CAPS)
        self.stops = 0
        self.stop_fails = stop_fails

    def run_schedule(self, schedule: SetSchedule) -> int:
        return round(time.monotonic_ns() / 1000 + 30_000)

    def stop(self) -> None:
        self.stops += 1
        if self.stop_fails:
            raise OSError("link down")

    def device_us_at(self, host_ns: int) -> float | None:
        return host_ns / 1000

    def wait_converged(self, timeout_s: float):
        raise AssertionError("the loop does not wait for the clock")

    def estimate(self):
        raise AssertionError("the loop does not read the clock fit")


def _ports(sync: FakeSync, faults: FaultMonitor | None = None) -> RunPorts:
    calibration = truth_calibration(SimRigConfig.from_dict({}))
    context = RigContext(RigConfig(), calibration, SENSOR, SENSOR)
    monitor = faults or FaultMonitor(lambda: True, sync.device_us_at)
    return RunPorts(context, sync, FrameBus(), monitor)


def _frame(seq: int, exposure_start_us: float) -> Frame:
    host_ns = round(exposure_start_us * 1000)
    return Frame(np.zeros((4, 4), np.uint8), seq, host_ns, host_ns, 1000.0, SENSOR)


class Cameras(ClientBase):
    """Plays both cameras for triggers ``0 .. frames-1`` and collects the results."""

    def __init__(self, ports: RunPorts, frames: int, *, skip_gs: frozenset[int] = frozenset()):
        self.ports, self.frames, self.skip_gs = ports, frames, skip_gs
        self.results: list[Pair | Drop] = []
        self.pauses: list[str] = []
        self.stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def started(self, start_ticks: int, pairer: Pairer) -> None:
        cal = self.ports.context.calibration.timing
        thread = threading.Thread(target=self._play, args=(start_ticks, cal), daemon=True)
        thread.start()
        self._threads.append(thread)

    def _play(self, start_us: float, cal) -> None:
        bus = self.ports.bus
        for f in range(self.frames):
            rs_us = start_us + f * PERIOD_US
            while time.monotonic_ns() / 1000 < rs_us + cal.rs_latency_us + 2_000:
                time.sleep(0.001)  # frames arrive after their exposure, like a camera's
            bus.publish_frame("rs", _frame(f, rs_us + cal.rs_latency_us))
            if f not in self.skip_gs:
                bus.publish_frame("gs", _frame(f, rs_us + GS_OFFSET_US + cal.gs_latency_us))

    def on_results(self, results: list[Pair | Drop]) -> None:
        self.results += results

    def on_pause(self, fault: str) -> None:
        self.pauses.append(fault)

    def check(self, pairer: Pairer) -> SegmentOutcome | None:
        return SegmentOutcome.DONE if self.stop.is_set() else None


SCHEDULE = build_schedule(
    tick_hz=TICK_HZ,
    period_us=PERIOD_US,
    rs_pulse_us=100.0,
    gs_pulse_us=100.0,
    gs_offsets_us=(GS_OFFSET_US,),
)


def _indices(results: list[Pair | Drop]) -> list[int]:
    return [r.frame_index for r in results]


def _accounted(results: list[Pair | Drop], pairer: Pairer) -> bool:
    """One result per trigger fired before the stop, in order, none twice.

    The last RS trigger may have fired without its GS edge (the GS offset after the stop):
    it has no GS slot, so no result.
    """
    n = len(results)
    return _indices(results) == list(range(n)) and pairer.triggers_finalised in (n, n + 1)


def test_every_trigger_ends_as_a_pair_or_a_drop() -> None:
    sync = FakeSync()
    ports = _ports(sync)
    cameras = Cameras(ports, 8, skip_gs=frozenset({3}))
    timer = threading.Timer(0.03 + 8 * PERIOD_US / 1e6 + 0.1, cameras.stop.set)
    timer.start()
    result = run_schedule(ports, SCHEDULE, cameras, deadline_us=DEADLINE_US, settle_s=0.1)
    assert result.outcome is SegmentOutcome.DONE and sync.stops == 1 and not result.stop_error
    assert _accounted(cameras.results, result.pairer)
    pairs = {r.frame_index: r for r in cameras.results if isinstance(r, Pair)}
    drops = {r.frame_index: r for r in cameras.results if isinstance(r, Drop)}
    assert set(pairs) == set(range(8)) - {3}
    assert drops[3].reason == NO_GS_FRAME
    assert all(f >= 8 for f in drops if f != 3)  # triggers after the cameras stopped
    for f, pair in pairs.items():
        assert pair.rs_frame.sequence == pair.gs_frame.sequence == f
        assert pair.gs_trigger_time_us - pair.rs_trigger_time_us == pytest.approx(GS_OFFSET_US)


def test_a_fault_pauses_the_run_and_only_triggers_before_it_count() -> None:
    sync = FakeSync()
    faults = FaultMonitor(lambda: False, sync.device_us_at)
    ports = _ports(sync, faults)
    cameras = Cameras(ports, 20)
    timer = threading.Timer(0.03 + 5.5 * PERIOD_US / 1e6, faults.report, ("rs camera lost",))
    timer.start()
    result = run_schedule(ports, SCHEDULE, cameras, deadline_us=DEADLINE_US, settle_s=0.1)
    assert result.outcome is SegmentOutcome.PAUSED
    assert cameras.pauses == ["rs camera lost"] and sync.stops == 1
    assert faults.current == "rs camera lost" and not faults.recover()
    fault_us = faults.device_us
    start_us = result.start_ticks
    # Triggers up to the fault are accounted (0..5, or more when a loaded host fires the
    # timer late), later ones never were.
    before_fault = [f for f in range(20) if start_us + f * PERIOD_US <= fault_us]
    assert len(before_fault) >= 6 and _indices(cameras.results) == before_fault
    assert all(isinstance(r, Pair) for r in cameras.results)


def test_a_failing_stop_is_reported_and_the_run_still_accounted() -> None:
    sync = FakeSync(stop_fails=True)
    ports = _ports(sync)
    cameras = Cameras(ports, 3)
    threading.Timer(0.03 + 3 * PERIOD_US / 1e6 + 0.08, cameras.stop.set).start()
    result = run_schedule(ports, SCHEDULE, cameras, deadline_us=DEADLINE_US, settle_s=0.1)
    assert result.stop_error == "link down"
    assert [r.frame_index for r in cameras.results if isinstance(r, Pair)] == [0, 1, 2]
    assert _accounted(cameras.results, result.pairer)


def test_lossy_subscription_drops_oldest_and_critical_keeps_all() -> None:
    bus = FrameBus()
    critical = bus.subscribe({Topic.EDGE})
    lossy = bus.subscribe({Topic.EDGE, Topic.PAIR}, {Topic.EDGE: 3, Topic.PAIR: 1})
    for i in range(10):
        bus.publish(Topic.EDGE, i)
    bus.publish(Topic.FRAME, "not subscribed")
    assert [item for _, item in critical.drain()] == list(range(10))
    assert [item for _, item in lossy.drain()] == [7, 8, 9]
    assert lossy.offered[Topic.EDGE] == 10 and lossy.dropped[Topic.EDGE] == 7
    lossy.close()
    bus.publish(Topic.EDGE, 10)
    assert lossy.drain() == [] and [i for _, i in critical.drain()] == [10]


def test_lossy_subscription_filter_runs_before_the_queue() -> None:
    bus = FrameBus()
    kept = bus.subscribe({Topic.PAIR}, {Topic.PAIR: 2}, lambda _, item: item % 3 == 0)
    for i in range(10):
        bus.publish(Topic.PAIR, i)
    # 0, 3, 6, 9 pass the filter; the queue of 2 keeps the newest two, oldest first.
    assert kept.take(0.0) == (Topic.PAIR, 6) and kept.take(0.0) == (Topic.PAIR, 9)
    assert kept.take(0.01) is None
    assert kept.offered[Topic.PAIR] == 10 and kept.dropped[Topic.PAIR] == 2
    with pytest.raises(ValueError, match="only a lossy subscription"):
        bus.subscribe({Topic.PAIR}, admit=lambda *_: True)


def test_lease_refuses_a_second_holder_and_takes_over_from_a_yielding_one() -> None:
    lease = McuLease()
    aligning = lease.try_acquire_yielding("alignment")
    assert aligning is not None and lease.try_acquire_yielding("other") is None

    def hand_over() -> None:
        aligning.yield_requested.wait(2.0)
        aligning.release()

    threading.Thread(target=hand_over, daemon=True).start()
    session = lease.acquire("session x is recording", "stop it first (rig session stop)")
    assert lease.holder == "session x is recording" and aligning.released
    with pytest.raises(McuBusyError, match="is recording; stop it first"):
        lease.acquire("timing calibration is running")
    session.release()
    with lease.acquire("timing calibration is running"):
        assert lease.holder == "timing calibration is running"
    assert lease.holder == ""
