"""Helpers shared by the link tests: polling and raw pseudo-terminals."""

from __future__ import annotations

import os
import time


def wait_for(predicate, timeout_s: float, interval_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passed; return its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())


def pty_pair() -> tuple[int, str]:
    """A raw pseudo-terminal: (master fd, slave path); the caller closes the master."""
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    return master, path
