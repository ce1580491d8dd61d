"""Where a tick's time goes: cheap per-stage counters, off unless profiling (issue 10, part 5).

The hot paths (:class:`groundstation.bus.Bus`, the service's step, the driver host) time their stages with
``time.perf_counter_ns()`` only while :data:`PROFILE` is on (``groundstation.app.bench speed --profile``);
off, a stage costs one attribute test. Stages (one tick, lockstep, in order):

- ``publish``: telemetry on the way out: building (with a bus key: signing) and encoding ``odom``,
  ``range``, ``status``, ``truth``, ``clock`` (the driver host and the SITL world);
- ``transport``: Zenoh's ``put`` of every publication, until it returns (with a bus key: signing), which
  includes getting the interpreter lock back, and the delivery to this session's own subscribers (their
  ``decode`` and handlers are counted in their stages too);
- ``decode``: on arrival, any kind: key classification, signature check, parse and validation;
- ``ingest``: the service's handlers of telemetry (time and position gates, history), and the world's
  of ``tick_done``;
- ``estimate``: the estimators' updates (``estimator.update``), all teams;
- ``control``: the rest of the service's step: the DASC (``team_commands``), safety filter, messages;
- ``command``: the service's outputs on the way out: encoding ``cmd``, ``estimate``, ``tick_done``,
  ``vrange``, ``target_truth``, ``event``;
- ``apply``: the driver host's handling of commands (signature and replay checks, the command gate, the
  link call) and its per-tick decisions (``DriverHost.tick``).

Stages on different threads (Zenoh's callbacks, the service loop, the world loop) may overlap; what the
stages do not cover of a tick's wall time is the world's physics, Zenoh's transport and the waits
between the threads (the table's ``rest``).
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field

perf_ns = time.perf_counter_ns

STAGES = ("publish", "transport", "decode", "ingest", "estimate", "control", "command", "apply")

TELEMETRY_KINDS = frozenset({"odom", "range", "status", "truth", "clock"})
"""Kinds whose publication counts as ``publish``; the others (the service's outputs, events, acks) as ``command``."""


@dataclass
class Profile:
    """Accumulated nanoseconds and calls per stage while :attr:`on`."""

    on: bool = False
    ns: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    calls: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def add(self, stage: str, ns: int, calls: int = 1) -> None:
        """Count ``ns`` nanoseconds (and ``calls`` calls) to ``stage``. Call only when :attr:`on`."""
        self.ns[stage] += ns
        self.calls[stage] += calls

    def start(self) -> None:
        """Clear the counters and turn profiling on."""
        self.ns.clear()
        self.calls.clear()
        self.on = True

    def stop(self) -> dict[str, tuple[int, int]]:
        """Turn profiling off; returns stage -> (nanoseconds, calls)."""
        self.on = False
        return {s: (self.ns[s], self.calls[s]) for s in list(self.ns)}


PROFILE = Profile()
"""The process's profile (one: the stages of every bus, service and host of the process add up here)."""
