"""The rig's device-fault state: one fault at a time, reported by devices, cleared by recovery.

Camera readers and the MCU driver report faults; runs pause on one (a session waits for
:meth:`FaultMonitor.recover`), and the daemon refuses to start runs while one is set.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class FaultMonitor:
    """Owns the current fault, the MCU time it happened at, and their lock."""

    def __init__(
        self,
        recover_devices: Callable[[], bool],
        device_us_at: Callable[[int], float | None] = lambda _: None,
    ) -> None:
        self._recover_devices = recover_devices
        self._device_us_at = device_us_at
        self._lock = threading.Lock()
        self._fault = ""
        self._fault_device_us: float | None = None

    def attach_clock(self, device_us_at: Callable[[int], float | None]) -> None:
        """Stamp later faults with MCU time (once the MCU driver exists)."""
        self._device_us_at = device_us_at

    @property
    def current(self) -> str:
        """The fault in force, "" when the devices are fine."""
        return self._fault

    @property
    def device_us(self) -> float | None:
        """MCU time when the current fault was reported (None: unknown or no fault)."""
        return self._fault_device_us

    def report(self, fault: str) -> None:
        """Record a device fault (the first one wins until it is cleared)."""
        with self._lock:
            if not self._fault:
                self._fault = fault
                self._fault_device_us = self._device_us_at(time.monotonic_ns())

    def clear(self) -> None:
        """Forget the current fault (a run starting a fresh segment)."""
        with self._lock:
            self._fault = ""
            self._fault_device_us = None

    def recover(self) -> bool:
        """Try to bring the devices back; True (and the fault cleared) once they work."""
        if not self._recover_devices():
            return False
        self.clear()
        return True

    def check_clear(self) -> None:
        """RuntimeError if a fault is in force (runs are not started on a faulty rig)."""
        fault = self._fault
        if fault:
            raise RuntimeError(f"the rig has a device fault: {fault}")
