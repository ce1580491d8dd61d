"""The ranging pipeline off the control thread: newest frame only, results with the frame's capture time.

:class:`RangingWorker` owns one thread that runs ``process(frame, t_capture_s)`` on the newest frame
submitted and hands each :class:`~groundstation.vision.ranging.FrameResult` to ``on_result`` (on the
worker's thread: keep it short, e.g. push the ranges to a driver's sink). :meth:`RangingWorker.submit`
never blocks: a frame that has not been started when a newer one arrives is dropped (counted in
``stats.dropped``), so a slow pipeline falls behind by at most one frame instead of queueing a backlog of
ever older frames. :meth:`RangingWorker.feed_from` starts a second thread that reads a
:mod:`groundstation.vision.sources` source and submits every frame it gives.

Every result carries the frame's capture time, never the time it was processed: the service pairs the
range with the agent's position at that time (docs/protocol.md, :mod:`groundstation.core.timealign`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from groundstation.vision.ranging import FrameResult, MarkerRanger, RangeGate, TargetRange
from groundstation.vision.sources import FrameSource

log = logging.getLogger("groundstation.vision.worker")
Image = NDArray[np.uint8]


@dataclass
class WorkerStats:
    """Counters (frames) and the last latencies [s] of one worker."""

    submitted: int = 0
    processed: int = 0
    dropped: int = 0
    errors: int = 0
    ranges: int = 0
    last_process_s: float = 0.0
    """How long the last frame took to process [s]."""
    last_latency_s: float = 0.0
    """Capture time to result of the last frame [s] (the worker's clock)."""
    max_latency_s: float = 0.0


def pipeline(ranger: MarkerRanger, gate: RangeGate | None = None) -> Callable[[Image, float], FrameResult]:
    """``ranger.process`` followed by the jump gate (if any): the worker's ``process``."""
    if gate is None:
        return ranger.process

    def run(frame: Image, t_capture_s: float) -> FrameResult:
        return gate.filter(ranger.process(frame, t_capture_s))

    return run


class RangingWorker:
    """Runs ``process`` on the newest submitted frame in its own thread; see the module docstring.

    ``clock``: the clock of the capture times [s] (for the latency figures only).
    """

    def __init__(self, process: Callable[[Image, float], FrameResult],
                 on_result: Callable[[FrameResult], None], clock: Callable[[], float] = time.monotonic,
                 name: str = "ranging") -> None:
        self.process = process
        self.on_result = on_result
        self.clock = clock
        self.name = name
        self.stats = WorkerStats()
        self._cond = threading.Condition()
        self._slot: tuple[Image, float] | None = None
        self._stop = False
        self._busy = False
        self._thread: threading.Thread | None = None
        self._feeders: list[threading.Thread] = []
        self._logged: set[str] = set()

    def start(self) -> RangingWorker:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()
        return self

    def __enter__(self) -> RangingWorker:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def submit(self, frame: Image, t_capture_s: float) -> None:
        """Offer a frame taken at ``t_capture_s``; replaces (drops) a frame still waiting. Never blocks."""
        with self._cond:
            self.stats.submitted += 1
            if self._slot is not None:
                self.stats.dropped += 1
            self._slot = (frame, t_capture_s)
            self._cond.notify()

    def idle(self) -> bool:
        """True when no frame is waiting or being processed."""
        with self._cond:
            return self._slot is None and not self._busy

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until :meth:`idle` (True) or ``timeout_s`` passes (False)."""
        end = time.monotonic() + timeout_s
        with self._cond:
            while self._slot is not None or self._busy:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def feed_from(self, source: FrameSource, stop_at_end: bool = False) -> threading.Thread:
        """Start a thread that reads ``source`` and submits its frames until the source ends or :meth:`stop`."""

        def run() -> None:
            while not self._stop:
                try:
                    item = source.read(timeout_s=0.5)
                except Exception as exc:  # noqa: BLE001 - a broken source: say so once and stop feeding
                    log.error("%s: %s: %s", self.name, source.name, exc)
                    return
                if item is None:
                    if source.ended:
                        if stop_at_end:
                            self.wait_idle(10.0)
                            self._signal_stop()
                        return
                    continue
                self.submit(*item)

        th = threading.Thread(target=run, name=f"{self.name}-feed", daemon=True)
        th.start()
        self._feeders.append(th)
        return th

    def _signal_stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the threads (a frame being processed is finished; one waiting is dropped). Idempotent."""
        self._signal_stop()
        for th in [self._thread, *self._feeders]:
            if th is not None and th is not threading.current_thread():
                th.join(timeout_s)

    def join(self, timeout_s: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    self._slot = None
                    self._cond.notify_all()
                    return
                assert self._slot is not None
                frame, t_cap = self._slot
                self._slot = None
                self._busy = True
            t0 = time.perf_counter()
            try:
                result = self.process(frame, t_cap)
                self.on_result(result)
            except Exception as exc:  # noqa: BLE001 - one bad frame must not stop the ranging; said once per kind
                self.stats.errors += 1
                msg = f"{type(exc).__name__}: {exc}"
                if msg not in self._logged:
                    self._logged.add(msg)
                    log.error("%s: a frame failed: %s", self.name, msg)
            else:
                self.stats.processed += 1
                self.stats.ranges += len(result.ranges)
                lat = self.clock() - t_cap
                self.stats.last_latency_s = lat
                self.stats.max_latency_s = max(self.stats.max_latency_s, lat)
            finally:
                self.stats.last_process_s = time.perf_counter() - t0
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()


def start_ranging(source: FrameSource, ranger: MarkerRanger, on_range: Callable[[float, TargetRange], None],
                  gate: RangeGate | None = None, name: str = "ranging") -> RangingWorker:
    """A worker reading ``source``, ranging every newest frame with ``ranger`` (then ``gate``), and calling
    ``on_range(t_capture_s, range)`` for each target's range (on the worker's thread): what a driver needs to
    push camera ranges stamped with their capture time. Stop it with :meth:`RangingWorker.stop`."""

    def deliver(result: FrameResult) -> None:
        for r in result.ranges:
            on_range(result.t_capture_s, r)

    w = RangingWorker(pipeline(ranger, gate), deliver, name=name).start()
    w.feed_from(source)
    return w
