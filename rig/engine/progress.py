"""Progress of a long run outside a session (the LED sweep, a view capture, rig doctor).

The run reports its steps to a :class:`Progress`; the daemon keeps the one of the run in
force, ``rig status`` shows its snapshot, and the CLI polls that snapshot to draw a progress
bar while it waits for the run's reply (``rig.cli.progress``). Steps are counted as they
start: the bar stands at the number of steps finished.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class ProgressSnapshot:
    """Where a run is: its current step and how many of its steps are done."""

    what: str  # the run ("timing calibration")
    step: str  # what it does now ("sweep step 3/12")
    done: int  # steps finished
    total: int  # steps planned (a run may plan more as it learns)
    unit: str  # what a step is ("run", "view")
    elapsed_s: float

    def as_dict(self) -> dict:
        """JSON-ready dict (the ``activity`` of ``rig status``)."""
        return asdict(self)


class Progress:
    """Thread-safe progress of one run, written by the run, read by ``status``."""

    def __init__(self, what: str, total: int = 0, unit: str = "run") -> None:
        self.what, self.unit = what, unit
        self._lock = threading.Lock()
        self._started_s = time.monotonic()
        self._step, self._done, self._total, self._steps_started = "starting", 0, total, 0

    def plan(self, total: int) -> None:
        """Set the number of steps the run expects (at least those already started)."""
        with self._lock:
            self._total = max(total, self._steps_started)

    def step(self, text: str) -> None:
        """A new step starts: the one before it is done."""
        with self._lock:
            self._done = self._steps_started
            self._steps_started += 1
            self._total = max(self._total, self._steps_started)
            self._step = text

    def count(self, text: str, done: int) -> None:
        """``done`` of the planned steps are finished (a run counting items, not steps)."""
        with self._lock:
            self._done = min(done, self._total) if self._total else done
            self._step = text

    def snapshot(self) -> ProgressSnapshot:
        """The run's progress now."""
        with self._lock:
            elapsed_s = round(time.monotonic() - self._started_s, 1)
            return ProgressSnapshot(
                self.what, self._step, self._done, self._total, self.unit, elapsed_s
            )
