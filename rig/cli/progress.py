"""A progress bar for a daemon run the CLI waits for (the LED sweep, a view capture, rig doctor).

The request runs in a thread; meanwhile the CLI asks the daemon for ``status`` on a second
connection and draws the run's ``activity`` (rig.engine.progress) on stderr: its steps,
the step it is on, the time so far and tqdm's estimate of the time left, measured from the
steps done. Without a terminal there is no bar and no polling.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from typing import Any

import click

from rig.cli.options import call_daemon

POLL_S = 0.5
STATUS_TIMEOUT_S = 2.0


class Background:
    """``work()`` running in a daemon thread; its reply or error for the caller's thread."""

    def __init__(self, work: Callable[[], dict], name: str) -> None:
        self._outcome: dict[str, Any] = {}
        self._thread = threading.Thread(target=self._run, args=(work,), name=name, daemon=True)
        self._thread.start()

    def _run(self, work: Callable[[], dict]) -> None:
        try:
            self._outcome["reply"] = work()
        except BaseException as error:  # re-raised in the caller's thread
            self._outcome["error"] = error

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s``; True while the work is still running."""
        self._thread.join(timeout_s)
        return self._thread.is_alive()

    def result(self) -> dict:
        """The work's reply (after ``wait`` returned False), or raise its error."""
        if "error" in self._outcome:
            raise self._outcome["error"]
        return self._outcome["reply"]


def call_daemon_with_bar(
    socket_path: str | None, command: str, *, description: str, timeout_s: float, **args: Any
) -> dict:
    """``call_daemon(socket_path, command, ...)`` with a bar of the run's progress."""

    def activity() -> dict | None:
        return call_daemon(socket_path, "status", timeout_s=STATUS_TIMEOUT_S).get("activity")

    return with_activity_bar(
        lambda: call_daemon(socket_path, command, timeout_s=timeout_s, **args),
        activity,
        description=description,
    )


def with_activity_bar(
    work: Callable[[], dict],
    poll_activity: Callable[[], dict | None],
    *,
    description: str,
    file: Any = None,
    disable: bool | None = None,
) -> dict:
    """Run ``work`` in a thread while a bar follows ``poll_activity()`` (``rig status``'s
    ``activity``); return ``work``'s reply or raise its error. ``disable`` None: a bar only
    on a terminal (tqdm's rule)."""
    from tqdm import tqdm

    background = Background(work, f"rig {description}")
    stream = file if file is not None else sys.stderr
    with tqdm(
        desc=description, unit="run", disable=disable, file=stream, leave=False,
        bar_format="{desc}: {bar} {n}/{total} {unit}s [{elapsed}<{remaining}] {postfix}",
    ) as bar:  # fmt: skip
        while background.wait(POLL_S):
            if bar.disable:
                continue
            activity = _poll(poll_activity)
            if activity:
                bar.unit = activity["unit"]
                bar.total = activity["total"] or None
                bar.n = activity["done"]
                bar.set_postfix_str(activity["step"], refresh=False)
                bar.refresh()
    return background.result()


def _poll(poll_activity: Callable[[], dict | None]) -> dict | None:
    """The activity now; None when the daemon does not answer in time (the bar waits)."""
    try:
        return poll_activity()
    except click.ClickException:  # a status that times out under load only delays the bar
        return None
