"""A bounded queue in front of a slow consumer that drops its oldest work instead of lagging.

A session's run loop must keep pairing at the cameras' rate whatever the disk does: the
pairs it makes wait here for the writer thread (registration and the recorder). When the
queue is full, :meth:`WriterQueue.put` drops the oldest waiting item and returns it, so the
caller can account for it (a counted drop), and memory stays bounded by ``capacity`` items.
A caller with nothing else to do (a run whose triggers have stopped) may wait for room.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

Item = TypeVar("Item")


class WriterQueue(Generic[Item]):
    """At most ``capacity`` items waiting for ``handle``, which runs in its own thread.

    ``handle`` is called once per item, oldest first; an exception from it stops the
    thread (:attr:`error`), and later items are discarded.
    """

    def __init__(self, capacity: int, handle: Callable[[Item], None], name: str) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self.peak_depth = 0
        self.error: BaseException | None = None
        self._handle = handle
        self._items: deque[Item] = deque()
        self._busy = False
        self._closed = False
        self._ready = threading.Condition()
        self._room = threading.Condition(self._ready)  # notified when the writer takes one
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def depth(self) -> int:
        """Items waiting plus the one being handled."""
        with self._ready:
            return len(self._items) + self._busy

    def put(self, item: Item, wait_s: float = 0.0) -> Item | None:
        """Queue ``item``; if the queue is full (after waiting up to ``wait_s`` for room),
        drop and return its oldest waiting item."""
        with self._ready:
            if self._closed:
                raise RuntimeError("the writer queue is closed")
            if wait_s > 0:
                self._room.wait_for(
                    lambda: len(self._items) < self.capacity or self.error is not None, wait_s
                )
            dropped = self._items.popleft() if len(self._items) >= self.capacity else None
            self._items.append(item)
            self.peak_depth = max(self.peak_depth, len(self._items) + self._busy)
            self._ready.notify()
            return dropped

    def close(self) -> None:
        """Handle everything still queued, then stop the thread (idempotent)."""
        with self._ready:
            self._closed = True
            self._ready.notify()
        self._thread.join()

    def _run(self) -> None:
        while True:
            with self._ready:
                while not self._items and not self._closed:
                    self._ready.wait()
                if not self._items:
                    return
                item = self._items.popleft()
                self._busy = True
                self._room.notify_all()
            try:
                if self.error is None:
                    self._handle(item)
            except BaseException as error:  # noqa: BLE001 - reported through .error
                self.error = error
            finally:
                with self._ready:
                    self._busy = False
                    self._room.notify_all()
