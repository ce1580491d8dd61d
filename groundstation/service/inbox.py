"""The real-time service's inbox: received telemetry waits here, undecoded, for the service's loop thread.

Zenoh calls a subscriber on its own threads. If those threads decode and apply the telemetry themselves,
they hold Python's GIL against the service's step (a 1000-agent tick is 2000 items, several milliseconds of
decoding): the step, 30 ms of CPU, then took 100 ms of wall time, and the telemetry handlers waited for the
service's lock anyway. With the inbox, a Zenoh thread only copies a sample's bytes, notes when it arrived,
and queues the rest of the work (:meth:`groundstation.bus.Bus.subscribe`'s ``executor``); the loop thread runs
the queued work between its steps, each item with its arrival time, so one thread does all of the service's
Python work in turn: decode, apply, step, publish.

The inbox is bounded, in samples and in bytes: when it is full a Zenoh thread waits for room (as it waited
for the service's lock before), so a flood (a stranger's 1 MiB batches, say) slows its sender down instead of
growing the queue without limit; after ``full_wait_s`` it drops the sample, counts and logs it. Once closed
it drops what comes (the service is stopping).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable

log = logging.getLogger("groundstation.service.inbox")

INBOX_MAX_ITEMS = 4096
"""Samples queued at most (a sample is a telemetry batch or one message)."""
INBOX_MAX_BYTES = 32 * 1024 * 1024
"""Payload bytes queued at most (a 1000-agent telemetry batch is ~0.3 MiB; a batch is at most 1 MiB)."""


class Inbox:
    """A bounded queue of (arrival time [s, the service's clock], work) between Zenoh's threads and one
    consumer thread."""

    def __init__(self, clock: Callable[[], float], max_items: int = INBOX_MAX_ITEMS,
                 full_wait_s: float = 1.0, max_bytes: int = INBOX_MAX_BYTES) -> None:
        self._clock = clock
        self._items: deque[tuple[float, Callable[[], None]]] = deque()
        self._cond = threading.Condition(threading.Lock())
        self._max = max_items
        self._max_bytes = max_bytes
        self._bytes = 0
        self._full_wait_s = full_wait_s
        self._closed = False
        self.dropped = 0
        """Work dropped: put while closed, or while full for longer than ``full_wait_s``."""

    def _full(self, nbytes: int) -> bool:
        return len(self._items) >= self._max or (bool(self._items) and self._bytes + nbytes > self._max_bytes)

    def put(self, work: Callable[[], None], nbytes: int = 0) -> None:
        """Queue ``work`` (called from Zenoh's threads) for a sample of ``nbytes``, stamped with its arrival
        time."""
        t_rx = self._clock()
        with self._cond:
            if self._full(nbytes) and not self._closed:
                deadline = time.monotonic() + self._full_wait_s
                while self._full(nbytes) and not self._closed:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
            if self._closed or self._full(nbytes):
                self.dropped += 1
                if not self._closed and self.dropped % 1000 == 1:  # the first, then one line a thousand
                    log.warning("telemetry inbox full for %.1f s (%d samples, %d bytes waiting for the service's "
                                "loop): dropped a sample of %d bytes (%d dropped so far)", self._full_wait_s,
                                len(self._items), self._bytes, nbytes, self.dropped)
                return
            self._items.append((t_rx, work))
            self._bytes += nbytes
            self._cond.notify_all()

    def wait(self, timeout_s: float) -> bool:
        """Block until something is queued or ``timeout_s`` passes; True when something is queued."""
        with self._cond:
            if not self._items and not self._closed and timeout_s > 0:
                self._cond.wait(timeout_s)
            return bool(self._items)

    def take(self) -> list[tuple[float, Callable[[], None]]]:
        """Everything queued, oldest first (the consumer then runs each, at its arrival time)."""
        with self._cond:
            items = list(self._items)
            self._items.clear()
            self._bytes = 0
            self._cond.notify_all()  # room again for a waiting producer
            return items

    def close(self) -> None:
        """Drop what is queued and whatever comes from now on; wake every waiter."""
        with self._cond:
            self._closed = True
            self.dropped += len(self._items)
            self._items.clear()
            self._bytes = 0
            self._cond.notify_all()
