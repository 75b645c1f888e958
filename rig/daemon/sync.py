"""The sync-MCU driver the daemon uses: link, clock model, schedules, events, resets.

It pings the MCU in the background to keep the clock model fresh, pumps the MCU's events
to a callback, and turns an MCU reset into a callback plus a fresh handshake and clock,
so the daemon can pause, reload its schedule and go on.

The RS trigger train runs whenever the cameras are open (:meth:`SyncController.start_rs_train`):
an RS sensor in continuous FSIN sync expects an uninterrupted pulse train at its frame
rate, and re-locks with unsynchronised frames when it stops or jumps phase. Runs stop
with KEEP_RS_TRAIN, so the RS line goes on pulsing between them, and the firmware starts
the next run on an edge of the running train. A run at another RS period restarts the
train (counted in ``rs_train_restarts``); only :meth:`SyncController.stop_rs_train` (the
doctor's probes, closing) stops it.

A USB-CDC MCU that resets disappears and comes back, possibly under another device name:
a lost link is reported like a reset, and :meth:`SyncController.rehandshake` finds the MCU
again through a port finder (:func:`usb_port_finder`: the same USB serial number, else the
same VID:PID, from ``serial.tools.list_ports``; the simulated rig has its own) and opens
the new port.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable

from serial.tools import list_ports

from firmware_protocol.clock import ClockEstimate, ClockModel
from firmware_protocol.errors import DeviceProtocolError, LinkError, McuResetError
from firmware_protocol.link import DeviceInfo, EventRecord, McuLink, ResetNotice, open_link
from firmware_protocol.messages import (
    Arm,
    GsMode,
    ResetCounters,
    SetSchedule,
    Start,
    Stop,
    StopAck,
    StopFlags,
)
from rig.engine.pairing import PAIRING_TOLERANCE_US

PING_INTERVAL_S = 0.1
PING_INTERVAL_CONVERGING_S = 0.03
LOST_AFTER_TIMEOUTS = 10  # consecutive failed pings before the link counts as lost
CLOCK_TARGET_UNCERTAINTY_US = PAIRING_TOLERANCE_US / 2  # a frame this far off still pairs

PortFinder = Callable[[], str | None]  # the MCU's current port, None while it is gone
log = logging.getLogger(__name__)


RELOCK_PERIODS = 10  # a new RS train runs this many periods before a run starts on it


def train_schedule(period_ticks: int, pulse_ticks: int) -> SetSchedule:
    """A schedule of the RS line alone."""
    return SetSchedule(period_ticks, pulse_ticks, 0, 0, GsMode.PER_FRAME, 0, 0, 0, (), ())


@dataclasses.dataclass(frozen=True)
class RsTrain:
    """The RS trigger train the MCU keeps running between runs."""

    period_ticks: int
    pulse_ticks: int


def usb_port_finder(port: str) -> PortFinder:
    """Find the MCU on ``port`` again after it re-enumerates: same USB serial, else VID:PID.

    A port that ``list_ports`` does not know (a pty, a pyserial URL) is found where it was.
    """
    known = next((p for p in list_ports.comports() if p.device == port), None)
    if known is None or known.vid is None:
        return lambda: port
    serial_number, vid_pid = known.serial_number, (known.vid, known.pid)

    def find() -> str | None:
        ports = list(list_ports.comports())
        if serial_number:
            same = [p.device for p in ports if p.serial_number == serial_number]
        else:
            same = [p.device for p in ports if (p.vid, p.pid) == vid_pid]
        return same[0] if len(same) == 1 else None

    return find


class SyncController:
    """Owns the link to the sync MCU; thread-safe.

    ``find_port`` finds the MCU again after it re-enumerated (default:
    :func:`usb_port_finder` of ``port``).
    """

    def __init__(
        self,
        port: str,
        on_event: Callable[[EventRecord], None],
        on_reset: Callable[[str], None],
        find_port: PortFinder | None = None,
    ) -> None:
        self.port = port
        self._on_event = on_event
        self._on_reset = on_reset
        self._find_port = find_port or usb_port_finder(port)
        self._lost = False
        self.link: McuLink = open_link(port)
        # Converged means frames land on the MCU clock well inside the pairing window.
        self.clock = ClockModel(
            self.info.capabilities.tick_hz, target_uncertainty_us=CLOCK_TARGET_UNCERTAINTY_US
        )
        self._clock_lock = threading.Lock()
        self._closing = threading.Event()
        self.keep_rs_train = False  # set by start_rs_train: runs leave the RS train running
        self.rs_train: RsTrain | None = None  # the train running between runs
        self.rs_train_restarts = 0  # runs that had to restart the train (another period)
        self._running = RsTrain(0, 0)  # the RS line of the run in progress
        self._running_from_ticks = 0
        self._threads = [
            threading.Thread(target=self._ping_loop, name="mcu-ping", daemon=True),
            threading.Thread(target=self._event_loop, name="mcu-events", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    @property
    def info(self) -> DeviceInfo:
        """What the last handshake learned."""
        assert self.link.info is not None
        return self.link.info

    # -- clock ---------------------------------------------------------------------------

    def estimate(self) -> ClockEstimate:
        """The clock model's current fit."""
        with self._clock_lock:
            return self.clock.estimate(time.monotonic_ns())

    def wait_converged(self, timeout_s: float) -> ClockEstimate:
        """Block until the clock model converged or ``timeout_s`` passed; return the fit."""
        deadline = time.monotonic() + timeout_s
        while True:
            estimate = self.estimate()
            if estimate.converged or time.monotonic() > deadline:
                return estimate
            time.sleep(0.05)

    def device_us_at(self, host_ns: int) -> float | None:
        """MCU time at host time ``host_ns``, or None while the clock is not converged."""
        with self._clock_lock:
            if not self.clock.estimate(host_ns).converged:
                return None
            return self.clock.device_us_at(host_ns)

    # -- schedules ---------------------------------------------------------------------

    def run_schedule(self, schedule: SetSchedule, lead_us: float = 100_000.0) -> int:
        """Load, arm and start ``schedule`` about ``lead_us`` from now; return its start ticks.

        Edge counters are reset first, so event frame indices count from 0 for this run.
        With the RS train running, the run starts on its next edge after the lead and
        takes the train's RS pulse width (FSIN sees only the rising edge); a run at another
        RS period first restarts the train at that period and waits while the RS re-locks.
        """
        train = self.rs_train
        if train is not None and train.period_ticks != schedule.rs_period_ticks:
            log.warning(
                "RS period %d ticks differs from the running RS train's %d: restarting the "
                "train (the RS sensor re-locks before the run)",
                schedule.rs_period_ticks,
                train.period_ticks,
            )
            self.rs_train_restarts += 1
            self._start_train(train_schedule(schedule.rs_period_ticks, train.pulse_ticks))
            train = self.rs_train
        if train is not None:
            schedule = dataclasses.replace(schedule, rs_pulse_ticks=train.pulse_ticks)
        self.link.request(schedule)
        self.link.request(ResetCounters())
        self.link.request(Arm())
        now_us = self.device_us_at(time.monotonic_ns())
        ticks_per_us = self.info.capabilities.tick_hz / 1e6
        start = 0 if now_us is None else round((now_us + lead_us) * ticks_per_us)
        start_ticks = self.link.request(Start(start)).message.start_time_ticks
        self._running = RsTrain(schedule.rs_period_ticks, schedule.rs_pulse_ticks)
        self._running_from_ticks = start_ticks
        return start_ticks

    def stop(self) -> StopAck:
        """End the run; return the edge counts. The RS train runs on if it is kept."""
        if not self.keep_rs_train:
            return self.stop_rs_train()
        ack = self.link.request(Stop(StopFlags.KEEP_RS_TRAIN)).message
        if ack.stop_time_ticks >= self._running_from_ticks:  # the run's RS line had started
            self.rs_train = self._running
        return ack

    def start_rs_train(self, period_us: float, pulse_us: float, wake_gs_s: float = 0.0) -> None:
        """Start the RS train at ``period_us`` and keep it running between runs from now on.

        ``wake_gs_s`` > 0 pulses the GS line too for that long (sensors that fault without
        a trigger soon after they start), then only the RS train goes on. Returns once the
        RS had ``RELOCK_PERIODS`` periods to lock to it.
        """
        ticks_per_us = self.info.capabilities.tick_hz / 1e6
        schedule = train_schedule(round(period_us * ticks_per_us), round(pulse_us * ticks_per_us))
        if wake_gs_s > 0:
            schedule = dataclasses.replace(
                schedule,
                gs_pulse_ticks=schedule.rs_pulse_ticks,
                gs_count=1,
                gs_offsets_ticks=(schedule.rs_period_ticks // 2,),
            )
        self._start_train(schedule, round(wake_gs_s * 1e6 * ticks_per_us))

    def _start_train(self, schedule: SetSchedule, wake_ticks: int = 0) -> None:
        """Run ``schedule`` from a full stop, then keep only its RS train running."""
        self.keep_rs_train = False
        self.stop_rs_train()
        start_ticks = self.run_schedule(schedule)
        settled_ticks = start_ticks + max(wake_ticks, RELOCK_PERIODS * schedule.rs_period_ticks)
        while self.link.ping().device_ticks <= settled_ticks:
            time.sleep(0.01)
        self.keep_rs_train = True
        self.stop()

    def rs_train_status(self) -> dict:
        """The RS train for ``rig status``: its period (None: not running) and restarts."""
        train, tick_us = self.rs_train, 1e6 / self.info.capabilities.tick_hz
        return {
            "period_us": None if train is None else round(train.period_ticks * tick_us, 3),
            "restarts": self.rs_train_restarts,
        }

    def stop_rs_train(self) -> StopAck:
        """Stop every trigger output, the RS train too (lines low)."""
        self.rs_train = None
        return self.link.request(Stop()).message

    def rehandshake(self) -> DeviceInfo:
        """After a reset: handshake again (on the port the MCU is on now), fresh clock model.

        LinkError while the MCU is not back yet.
        """
        if self._lost:
            self._reopen()
        else:
            try:
                self.link.handshake()
            except LinkError:  # the port went away: the MCU re-enumerated
                self._reopen()
        self._lost = False
        self.rs_train = None  # a reset stopped it: the caller starts it again
        with self._clock_lock:
            self.clock.reset()
        return self.info

    def _reopen(self) -> None:
        port = self._find_port()
        if port is None:
            raise LinkError(f"the MCU (last on {self.port}) is not back yet")
        self.link.close()  # one reader per port: the old link goes first
        self.link, self.port = open_link(port), port

    def close(self) -> None:
        """Stop the background threads and close the link."""
        self._closing.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.link.close()

    # -- background ----------------------------------------------------------------------

    def _ping_loop(self) -> None:
        failures = 0
        while not self._closing.is_set():
            try:
                sample = self.link.ping()
            except McuResetError:
                time.sleep(0.05)  # the event loop handles the reset notice
                continue
            except LinkError as error:
                if isinstance(error, DeviceProtocolError):
                    log.warning("clock sample refused: %s", error)
                failures += 1
                if not self._lost and (
                    "link lost" in str(error) or failures >= LOST_AFTER_TIMEOUTS
                ):
                    self._lost = True  # the port vanished: a reset, as far as runs care
                    self._on_reset(f"link lost: {error}")
                time.sleep(0.1)
                continue
            failures = 0
            with self._clock_lock:
                self.clock.add_sample(sample.host_send_ns, sample.host_recv_ns, sample.device_ticks)
                converged = self.clock.estimate().converged
            self._closing.wait(PING_INTERVAL_S if converged else PING_INTERVAL_CONVERGING_S)

    def _event_loop(self) -> None:
        while not self._closing.is_set():
            item = self.link.get_event(0.1)
            if item is None:
                continue
            if isinstance(item, ResetNotice):
                self._on_reset(item.reason)
            else:
                self._on_event(item)
