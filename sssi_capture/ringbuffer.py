"""Bounded ring buffer between a driver's capture thread and the stacker.

Like picamera2's ``CircularOutput``, but with an explicit overflow policy: ``block``
makes the producer wait (nothing is lost, the camera may drop instead), and
``drop_oldest`` keeps the newest frames and counts every frame it discards.
"""
from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from enum import Enum
from typing import Generic, TypeVar

T = TypeVar("T")


class OverflowPolicy(str, Enum):
    BLOCK = "block"
    DROP_OLDEST = "drop_oldest"


class Closed(Exception):
    """The buffer was closed and is empty."""


@dataclass
class RingStats:
    dropped: int = 0
    high_water: int = 0
    dropped_seqs: list[int] = field(default_factory=list)


class RingBuffer(Generic[T]):
    """Thread-safe bounded FIFO.

    Parameters
    ----------
    capacity : int
        Most items held at once.
    policy : OverflowPolicy
        What ``put`` does when full.
    """

    def __init__(self, capacity: int, policy: OverflowPolicy = OverflowPolicy.BLOCK):
        if capacity < 1:
            raise ValueError("ring buffer capacity must be at least 1")
        self.capacity = capacity
        self.policy = OverflowPolicy(policy)
        self.stats = RingStats()
        self._q: collections.deque[T] = collections.deque()
        self._cv = threading.Condition()
        self._closed = False

    def __len__(self) -> int:
        with self._cv:
            return len(self._q)

    def put(self, item: T, timeout_s: float | None = None) -> T | None:
        """Add an item; returns the item discarded to make room, if any.

        With ``block`` policy, raises ``TimeoutError`` if no room came within ``timeout_s``.
        """
        dropped = None
        with self._cv:
            if self._closed:
                raise Closed("put on a closed ring buffer")
            if len(self._q) >= self.capacity:
                if self.policy == OverflowPolicy.DROP_OLDEST:
                    dropped = self._q.popleft()
                    self.stats.dropped += 1
                    seq = getattr(dropped, "seq", None)
                    if seq is not None:
                        self.stats.dropped_seqs.append(seq)
                else:
                    deadline = None if timeout_s is None else time.monotonic() + timeout_s
                    while len(self._q) >= self.capacity and not self._closed:
                        left = None if deadline is None else deadline - time.monotonic()
                        if left is not None and left <= 0:
                            raise TimeoutError("ring buffer full: the stacker is not keeping up")
                        self._cv.wait(left)
                    if self._closed:
                        raise Closed("put on a closed ring buffer")
            self._q.append(item)
            self.stats.high_water = max(self.stats.high_water, len(self._q))
            self._cv.notify_all()
        return dropped

    def get(self, timeout_s: float | None = None) -> T:
        """Oldest item. Raises ``Closed`` once closed and drained, ``TimeoutError`` on timeout."""
        with self._cv:
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while not self._q:
                if self._closed:
                    raise Closed("ring buffer closed")
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise TimeoutError("no frame arrived in time")
                self._cv.wait(left)
            item = self._q.popleft()
            self._cv.notify_all()
            return item

    def close(self) -> None:
        """No more puts; getters drain what is left, then see ``Closed``."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed
