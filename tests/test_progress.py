"""Progress of the daemon's runs outside a session, and the CLI's bar that follows it."""

from __future__ import annotations

import io
import threading

import pytest

from rig.cli.progress import with_activity_bar
from rig.engine.progress import Progress


def test_steps_count_as_done_when_the_next_one_starts() -> None:
    progress = Progress("timing calibration", total=3)
    assert progress.snapshot().done == 0 and progress.snapshot().step == "starting"
    progress.step("dark frames")
    progress.step("step 1/2")
    snapshot = progress.snapshot()
    assert (snapshot.done, snapshot.total, snapshot.step) == (1, 3, "step 1/2")
    progress.step("step 2/2")
    progress.step("verifying again")  # a step the plan did not have: the total follows
    assert (progress.snapshot().done, progress.snapshot().total) == (3, 4)
    progress.plan(2)  # a plan never falls below the steps already started
    assert progress.snapshot().total == 4
    assert progress.snapshot().as_dict()["what"] == "timing calibration"


def test_a_count_of_items_is_capped_at_the_total() -> None:
    progress = Progress("view capture", total=4, unit="view")
    progress.count("view 2/4 kept", 2)
    assert (progress.snapshot().done, progress.snapshot().unit) == (2, "view")
    progress.count("view 9 kept", 9)
    assert progress.snapshot().done == 4


def test_the_bar_follows_the_daemons_activity_and_returns_the_reply() -> None:
    progress = Progress("timing calibration", total=5)
    release = threading.Event()

    def work() -> dict:
        progress.step("sweep: step 1/4")
        progress.step("sweep: step 2/4")
        release.wait(5.0)
        return {"ok": True, "line_time_us": 37.3}

    def poll() -> dict:
        snapshot = progress.snapshot().as_dict()
        if snapshot["done"] >= 1:
            release.set()  # the bar has seen a step done: let the run finish
        return snapshot

    out = io.StringIO()
    reply = with_activity_bar(work, poll, description="LED sweep", file=out, disable=False)
    assert reply["line_time_us"] == 37.3
    assert "sweep: step 2/4" in out.getvalue() and "1/5 runs" in out.getvalue()


def test_the_runs_error_is_raised_in_the_caller() -> None:
    def work() -> dict:
        raise RuntimeError("the MCU is busy")

    with pytest.raises(RuntimeError, match="the MCU is busy"):
        with_activity_bar(work, lambda: None, description="LED sweep", disable=False)
