"""A session run on a fake rig at real sensor sizes: a slow writer drops, never lags; the queue."""

from __future__ import annotations

import threading
import time
from collections import Counter
from pathlib import Path

import pytest

from capture_sessions import SessionRecorder, open_session, verify
from rig.engine.session import WRITER_BEHIND, SessionMode, SessionRequest, SessionRun
from rig.engine.writer_queue import WriterQueue
from rig.testing.fake_rig import fake_rig_ports

WRITE_DELAY_S = 0.1  # per pair: ~10 pairs/s against 90 made per second


class SlowRecorder(SessionRecorder):
    """A recorder whose submit takes ``WRITE_DELAY_S`` (a disk far too slow for the rig)."""

    def submit(self, *args, **kwargs):
        time.sleep(WRITE_DELAY_S)
        return super().submit(*args, **kwargs)


def test_a_slow_writer_drops_the_oldest_pairs_and_the_session_ends_normally(
    tmp_path: Path,
) -> None:
    ports, rig = fake_rig_ports(tmp_path)
    request = SessionRequest("slow", (0.0, 0.3, 0.6), duration_s=2.0, mode=SessionMode.PER_FRAME)
    run = SessionRun(ports, request, create_recorder=SlowRecorder.create, writer_queue_pairs=4)
    run.start()
    depths = []
    while not run.ended.wait(0.05):
        depths.append(run.summary().writer_queue_depth)
    summary = run.summary()
    assert summary.end_reason == "duration reached" and summary.writer_queue_capacity == 4
    assert max(depths) <= 4 + 1  # waiting plus the one being written: memory stays bounded
    session = open_session(run.session_dir)
    drops = Counter(d["reason"] for d in session.drops())
    assert drops[WRITER_BEHIND] == summary.writer_behind_drops > 0.5 * summary.pairs
    assert session.pair_count() == summary.pairs > 0
    gs_triggers = rig.frames_published["gs"]  # the last RS trigger may miss its GS edges
    assert session.pair_count() + sum(drops.values()) == gs_triggers  # every one accounted
    events = [e for e in session.events() if e["kind"] == WRITER_BEHIND]
    assert 0 < len(events) <= drops[WRITER_BEHIND]
    stop = session.stop_record()
    assert stop["ended_normally"] and stop["drops_by_reason"][WRITER_BEHIND] == drops[WRITER_BEHIND]
    report = verify(run.session_dir)
    assert report.ok and not report.problems, report.problems
    assert summary.triggers == rig.frames_published["rs"] >= 2.0 * 30 * 0.9  # at full rate


def test_writer_queue_drops_the_oldest_when_full_and_drains_on_close() -> None:
    release = threading.Event()
    handled = []

    def handle(item: int) -> None:
        release.wait()
        handled.append(item)

    queue = WriterQueue(3, handle, "test-writer")
    assert queue.put(0) is None
    while queue.depth != 1 or not queue._busy:  # 0 is being handled
        time.sleep(0.001)
    assert [queue.put(i) for i in range(1, 6)] == [None, None, None, 1, 2]
    assert queue.depth == 4 and queue.peak_depth == 4
    release.set()
    queue.close()
    assert handled == [0, 3, 4, 5] and queue.depth == 0
    with pytest.raises(RuntimeError, match="closed"):
        queue.put(6)


def test_writer_queue_stops_at_the_first_error() -> None:
    def handle(item: int) -> None:
        if item == 1:
            raise OSError("disk gone")

    queue = WriterQueue(8, handle, "test-writer")
    for i in range(4):
        queue.put(i)
    queue.close()
    assert isinstance(queue.error, OSError)


def test_the_last_triggers_wait_for_the_writer_instead_of_dropping(tmp_path: Path) -> None:
    """At the stop a pairing deadline's worth of pairs comes at once; none is writer_behind.

    The writer keeps up on average only just (a 20 ms write, pairs every 11 ms), so drops
    during the run are allowed; the pairs the stop finalises wait for room instead.
    """

    class Recorder(SessionRecorder):
        def submit(self, *args, **kwargs):
            time.sleep(0.02)
            return super().submit(*args, **kwargs)

    ports, rig = fake_rig_ports(tmp_path)
    request = SessionRequest("end", (0.0, 0.3, 0.6), duration_s=1.5, mode=SessionMode.PER_FRAME)
    run = SessionRun(ports, request, create_recorder=Recorder.create, writer_queue_pairs=4)
    run.start()
    assert run.ended.wait(30)
    session = open_session(run.session_dir)
    last_trigger = max(p["rs_trigger_index"] for p in session.pairs())
    period_us = 1e6 / ports.context.config.capture.fps
    in_the_final_batch = int(ports.context.pair_deadline_us // period_us) - 1
    assert in_the_final_batch >= 8  # the burst is larger than the queue (4)
    first_of_the_batch = last_trigger - in_the_final_batch + 1
    late_drops = [
        d for d in session.drops()
        if d["reason"] == WRITER_BEHIND and d["rs_trigger_index"] >= first_of_the_batch
    ]  # fmt: skip
    assert late_drops == []
    drops = sum(1 for _ in session.drops())
    assert session.pair_count() + drops == rig.frames_published["gs"]
    assert run.summary().end_reason == "duration reached"


def test_writer_queue_put_may_wait_for_room() -> None:
    release = threading.Event()
    queue = WriterQueue(1, lambda item: release.wait(), "test-writer")
    queue.put(0)
    while not queue._busy:
        time.sleep(0.001)
    assert queue.put(1) is None  # waiting, not being handled
    started = time.monotonic()
    assert queue.put(2, wait_s=0.2) == 1  # no room came: the oldest waiting one is dropped
    assert time.monotonic() - started >= 0.19
    threading.Timer(0.1, release.set).start()
    assert queue.put(3, wait_s=5.0) is None  # the writer took 2 within the wait
    queue.close()
