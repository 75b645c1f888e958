"""What runs need from the sync MCU driver (:class:`rig.daemon.sync.SyncController`)."""

from __future__ import annotations

from typing import Protocol

from firmware_protocol.clock import ClockEstimate
from firmware_protocol.link import DeviceInfo
from firmware_protocol.messages import SetSchedule


class SyncPort(Protocol):
    """Runs schedules on the MCU and converts host time to MCU time."""

    @property
    def info(self) -> DeviceInfo:
        """What the last handshake learned (capabilities, boot id)."""
        ...

    def run_schedule(self, schedule: SetSchedule) -> int:
        """Load, arm and start ``schedule``; return its start ticks (edge counters reset)."""
        ...

    def stop(self) -> object:
        """End the run (the RS trigger train may run on for the next run)."""
        ...

    def stop_rs_train(self) -> object:
        """Stop every trigger output, the RS train too."""
        ...

    def device_us_at(self, host_ns: int) -> float | None:
        """MCU time at host time ``host_ns``, or None while the clock is not converged."""
        ...

    def wait_converged(self, timeout_s: float) -> ClockEstimate:
        """Block until the clock model converged or ``timeout_s`` passed; return the fit."""
        ...

    def estimate(self) -> ClockEstimate:
        """The clock model's current fit."""
        ...
