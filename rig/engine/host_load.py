"""How busy the host is: the CPU share of all cores and the load average per core.

A frame that comes late, a ping answered slowly or an RS camera silent for seconds can be
the host's doing (its CPU saturated by other programs) rather than the rig's; the checks
that judge such things ask :class:`CpuMeter` before they blame the wiring or the link.
"""

from __future__ import annotations

import os
import time

PROC_STAT = "/proc/stat"
BUSY_FRACTION = 0.9  # of all cores busy over a measurement: the host is saturated
BUSY_LOAD_PER_CORE = 1.5  # runnable tasks per core over the last minute: oversubscribed


def cpu_jiffies(path: str = PROC_STAT) -> tuple[int, int] | None:
    """All cores' (busy, total) CPU time from ``/proc/stat``; None where there is none.

    Busy is everything but idle and I/O wait (steal counts: the host could not run us).
    """
    try:
        with open(path, encoding="ascii") as file:
            fields = file.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    values = [int(v) for v in fields[1:9]]  # user nice system idle iowait irq softirq steal
    total = sum(values)
    return total - values[3] - values[4], total


def busy_fraction(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The fraction of all cores busy between two :func:`cpu_jiffies` readings."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return max(0.0, min(1.0, (after[0] - before[0]) / (after[1] - before[1])))


def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def load_per_core() -> float | None:
    """The 1-minute load average per core (None where there is none)."""
    try:
        return round(os.getloadavg()[0] / cores(), 2)
    except OSError:
        return None


def saturated(cpu_busy_fraction: float | None, load_per_core: float | None) -> bool:
    """Whether the host was too busy to keep up: its CPU (nearly) saturated over the
    measurement, or more runnable tasks than cores by half over the last minute (a
    measurement of seconds can fall in a lull of a loaded host)."""
    if cpu_busy_fraction is not None and cpu_busy_fraction >= BUSY_FRACTION:
        return True
    return load_per_core is not None and load_per_core >= BUSY_LOAD_PER_CORE


class CpuMeter:
    """The host's CPU from when it was made (or last restarted) until asked."""

    def __init__(self) -> None:
        self.restart()

    def restart(self) -> None:
        """Measure from now."""
        self._jiffies = cpu_jiffies()
        self.started_s = time.monotonic()

    def busy_fraction(self) -> float | None:
        """The fraction of all cores busy since the start."""
        return busy_fraction(self._jiffies, cpu_jiffies())

    def saturated(self) -> bool:
        """Whether the host was too busy to keep up since the start (see :func:`saturated`)."""
        return saturated(self.busy_fraction(), load_per_core())
