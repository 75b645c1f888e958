"""The MCU lease: one run at a time drives the sync MCU.

Sessions, calibration captures and the LED sweep take the lease and are refused while it is
held, with one message. The preview's alignment run takes it *yielding*: any other holder
asks it to hand the MCU over and waits until it has.
"""

from __future__ import annotations

import threading

YIELD_TIMEOUT_S = 5.0


class McuBusyError(RuntimeError):
    """Another run holds the MCU."""


class Lease:
    """A held lease; :meth:`release` hands the MCU back."""

    def __init__(self, owner: McuLease, holder: str, hint: str, yielding: bool) -> None:
        self._owner = owner
        self.holder = holder  # what holds the MCU, e.g. "timing calibration is running"
        self.hint = hint  # what the refused caller can do
        self.yielding = yielding
        self.yield_requested = threading.Event()
        self._released = threading.Event()

    @property
    def released(self) -> bool:
        """True once the lease was released."""
        return self._released.is_set()

    def release(self) -> None:
        """Give the MCU back (idempotent)."""
        self._owner._release(self)

    def __enter__(self) -> Lease:
        return self

    def __exit__(self, *_) -> None:
        self.release()


class McuLease:
    """Who drives the MCU now."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lease: Lease | None = None

    @property
    def holder(self) -> str:
        """What holds the MCU ("" when free)."""
        lease = self._lease
        return lease.holder if lease is not None else ""

    @property
    def firm_holder(self) -> str:
        """What holds the MCU and would not hand it over ("" when free or yielding)."""
        lease = self._lease
        return lease.holder if lease is not None and not lease.yielding else ""

    def acquire(self, holder: str, hint: str = "wait for it to finish") -> Lease:
        """Take the MCU, asking a yielding holder to hand it over; McuBusyError if held."""
        while True:
            with self._lock:
                current = self._lease
                if current is None:
                    self._lease = Lease(self, holder, hint, yielding=False)
                    return self._lease
                if not current.yielding:
                    raise McuBusyError(f"the MCU is busy: {current.holder}; {current.hint}")
                current.yield_requested.set()
            if not current._released.wait(YIELD_TIMEOUT_S):
                raise McuBusyError(f"the MCU is busy: {current.holder} did not hand it over")

    def try_acquire_yielding(self, holder: str) -> Lease | None:
        """Take the MCU if it is free, as a holder that yields to any other; else None."""
        with self._lock:
            if self._lease is not None:
                return None
            self._lease = Lease(self, holder, "it hands the MCU over", yielding=True)
            return self._lease

    def _release(self, lease: Lease) -> None:
        with self._lock:
            if self._lease is lease:
                self._lease = None
            lease._released.set()
