"""The frame bus: camera frames, MCU trigger edges and matched pairs, to every subscriber.

Publishers (the camera readers, the MCU event thread, runs with pairs) never block: each
subscription is a queue the subscriber drains in its own thread. A *critical* subscription
(a run's pairer) never drops anything; a *lossy* one (the preview) holds at most
``capacity[topic]`` items of each topic and drops the oldest when full, counting what it
was offered and what it dropped; it may filter what it queues (decimation) with a quick,
non-blocking ``admit`` check run in the publisher's thread.
"""

from __future__ import annotations

import threading
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from firmware_protocol.messages import TriggerEdge
from rig.backends.base import Frame
from rig.engine.pairing import Pair


class Topic(Enum):
    """What a bus item is."""

    FRAME = "frame"  # CameraFrame
    EDGE = "edge"  # TriggerEdge
    PAIR = "pair"  # PairEvent
    LOST = "lost"  # CameraFrame of a frame exposed but lost before the host (Frame.lost)
    IMU = "imu"  # ImuBatch: a report of the camera board's IMU


@dataclass(frozen=True)
class CameraFrame:
    """A frame of camera ``camera`` ("rs" or "gs")."""

    camera: str
    frame: Frame


@dataclass(frozen=True)
class PairEvent:
    """A matched pair of a run, with its trigger index and anchor row on the output image.

    ``registered`` is (RS output, GS registered) when the run registered it already.
    """

    pair: Pair
    trigger_index: int
    anchor_row_output: float
    registered: tuple[np.ndarray, np.ndarray] | None = None


class Subscription:
    """One subscriber's queue; drained by the subscriber, fed by the bus."""

    def __init__(
        self,
        bus: FrameBus,
        topics: frozenset[Topic],
        capacity: Mapping[Topic, int] | None,
        admit: Callable[[Topic, Any], bool] | None,
    ) -> None:
        self._bus = bus
        self._admit = admit
        self.topics = topics
        self.capacity = dict(capacity) if capacity is not None else None
        self._items: deque[tuple[Topic, Any]] = deque()
        self._counts: Counter[Topic] = Counter()
        self.offered: Counter[Topic] = Counter()  # everything published to it, per topic
        self.dropped: Counter[Topic] = Counter()  # what it dropped (lossy only), per topic
        self._ready = threading.Condition()

    def put(self, topic: Topic, item: Any) -> None:
        """Queue ``item`` (publisher thread); a full lossy queue drops its oldest of ``topic``."""
        with self._ready:
            self.offered[topic] += 1
            if self._admit is not None and not self._admit(topic, item):
                return
            if self.capacity is not None and self._counts[topic] >= self.capacity[topic]:
                for index, (queued, _) in enumerate(self._items):
                    if queued is topic:
                        del self._items[index]
                        break
                self._counts[topic] -= 1
                self.dropped[topic] += 1
            self._items.append((topic, item))
            self._counts[topic] += 1
            self._ready.notify()

    def drain(self, timeout_s: float = 0.0) -> list[tuple[Topic, Any]]:
        """Everything queued, oldest first; waits up to ``timeout_s`` for a first item."""
        with self._ready:
            if not self._items and timeout_s > 0:
                self._ready.wait(timeout_s)
            items = list(self._items)
            self._items.clear()
            self._counts.clear()
            return items

    def take(self, timeout_s: float) -> tuple[Topic, Any] | None:
        """The oldest queued item, waiting up to ``timeout_s`` for one; None if there is none."""
        with self._ready:
            if not self._items and timeout_s > 0:
                self._ready.wait(timeout_s)
            if not self._items:
                return None
            topic, item = self._items.popleft()
            self._counts[topic] -= 1
            return topic, item

    def wake(self) -> None:
        """Wake a subscriber waiting in :meth:`drain` (e.g. to shut down)."""
        with self._ready:
            self._ready.notify_all()

    def close(self) -> None:
        """Stop receiving."""
        self._bus._unsubscribe(self)


class FrameBus:
    """Fans published frames, edges and pairs out to the subscriptions of their topic."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscriptions: tuple[Subscription, ...] = ()

    def subscribe(
        self,
        topics: set[Topic],
        capacity: Mapping[Topic, int] | None = None,
        admit: Callable[[Topic, Any], bool] | None = None,
    ) -> Subscription:
        """A new subscription: critical (never drops) without ``capacity``, else lossy.

        A lossy subscription gives each of its topics a capacity. ``admit`` (lossy only) is
        called in the publisher's thread for every item and queues it only if it returns
        True (e.g. decimation); it must be quick and never block.
        """
        if capacity is not None and set(capacity) != set(topics):
            raise ValueError("a lossy subscription needs a capacity for each of its topics")
        if admit is not None and capacity is None:
            raise ValueError("only a lossy subscription may filter what it queues")
        subscription = Subscription(self, frozenset(topics), capacity, admit)
        with self._lock:
            self._subscriptions = (*self._subscriptions, subscription)
        return subscription

    def _unsubscribe(self, subscription: Subscription) -> None:
        with self._lock:
            self._subscriptions = tuple(s for s in self._subscriptions if s is not subscription)

    def publish(self, topic: Topic, item: Any) -> None:
        """Hand ``item`` to every subscription of ``topic``; never blocks on a subscriber."""
        for subscription in self._subscriptions:
            if topic in subscription.topics:
                subscription.put(topic, item)

    def publish_frame(self, camera: str, frame: Frame) -> None:
        """A camera reader's frame."""
        self.publish(Topic.FRAME, CameraFrame(camera, frame))

    def publish_edge(self, edge: TriggerEdge) -> None:
        """An MCU trigger-edge event."""
        self.publish(Topic.EDGE, edge)

    def publish_pair(self, event: PairEvent) -> None:
        """A run's matched pair."""
        self.publish(Topic.PAIR, event)
