"""Inputs that are valid but wrong: timestamps, positions and ranges that cannot be true.

Pure, time as argument: no I/O, no clock of its own. The service keeps one :class:`AgentGate`
per agent and asks it about every ``odom`` and ``range`` that passed the wire schema; a sample
the gate rejects does not enter the agent's pose history or the estimator (see
docs/safety.md, "Inputs that are valid but wrong").

Clocks. ``t`` of a sample is on the *sender's* clock, ``ref_s`` is the receiver's clock at
receipt (the service's clock in real time, the latest lockstep ``clock``'s ``t`` in lockstep).
The gate learns the sender's offset as the smallest ``ref_s - t`` of the samples it accepted
(the clocks' offset plus the least latency seen), so that ``ref_s - offset`` is the latest ``t``
the sender can honestly have sent at receipt. A sample more than ``max_lead_s`` ahead of that is
``time_ahead``, one more than ``max_lag_s`` behind it ``time_behind``. A rejected sample never
moves the offset, so one future stamp cannot make the later honest samples look old; after the
first ``reanchor_after_s`` of learning, the offset follows lower latencies (or a faster sender
clock) by at most :data:`MAX_DRIFT` seconds per second, so accepted samples just inside the bound
cannot drag the sender's clock forward either. When only
rejected samples come for ``reanchor_after_s`` (receiver seconds; the sender's clock really
jumped, or it was restarted), the offset is learnt again from the newest sample.

Ticks (lockstep). A sample's SITL ``tick`` more than ``1 + ceil(max_lead_s / dt_s)`` ahead of
the latest clock tick is ``tick_ahead``, more than ``ceil(max_lag_s / dt_s)`` behind it
``tick_behind``.

Positions. World xy [m]. A sample further from the last accepted one than
``max_speed_mps * |dt| + jump_margin_m`` (``dt`` on the sender's clock) is a ``teleport``. The
allowance grows with the time since the last accepted sample, so an agent whose odometry was
briefly wrong is accepted again as soon as it is back where it could be; an agent that really
moved (its odometry was reset, a GNSS fix jumped) is re-anchored once its rejected samples have
agreed with each other (each within the allowance of the previous one) for ``reanchor_after_s``
of its own clock and at least three samples.

Ranges [m]. Below ``min_range_m``: ``range_too_small``; above ``max_range_m``:
``range_too_large``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

REASONS: dict[str, str] = {
    "time_ahead": "the sample's t is further ahead of the receiver's clock than the sender's clock can be",
    "time_behind": "the sample's t is absurdly far behind the receiver's clock",
    "tick_ahead": "the sample's SITL tick is far ahead of the lockstep clock's",
    "tick_behind": "the sample's SITL tick is far behind the lockstep clock's",
    "teleport": "the odometry position jumped further than the agent can fly in the time between samples",
    "range_too_small": "the range is below service.min_range_m",
    "range_too_large": "the range is above service.max_range_m",
}
"""Rejection reasons of the gate (counted as the bus's ``rejected_by_reason``), with their meaning."""

MAX_DRIFT = 0.01
"""After its first ``reanchor_after_s``, the learnt offset may fall by at most this [s per s of
receiver time]: 1 %, far beyond any clock's drift, far below what would let a forger walk it."""

CLOCK_RESYNCED = "clock_resynced"
POSITION_REANCHORED = "position_reanchored"


@dataclass(frozen=True)
class PlausibilityLimits:
    """Bounds of what an honest agent can send.

    max_lead_s: how far [s] a sample's ``t`` may be ahead of the sender's learnt clock.
    max_lag_s: how far [s] it may be behind before it is absurd.
    reanchor_after_s: how long [s] only rejected samples must come before the gate learns the
        sender's clock (receiver seconds) or position (sender seconds) again.
    max_speed_mps: the fastest an agent can move horizontally [m/s] (the central speed limit).
    jump_margin_m: added to ``max_speed_mps * dt`` [m]: position noise, a take-off drift.
    min_range_m, max_range_m: the plausible ranges [m].
    """

    max_lead_s: float = 1.0
    max_lag_s: float = 30.0
    reanchor_after_s: float = 1.0
    max_speed_mps: float = 7.5
    jump_margin_m: float = 1.0
    min_range_m: float = 0.05
    max_range_m: float = 10_000.0

    def lead_ticks(self, dt_s: float) -> int:
        """Ticks a sample may be ahead of the latest clock tick (one more than the time bound:
        a tick's odometry can reach the service before that tick's clock)."""
        return 1 + math.ceil(self.max_lead_s / dt_s)

    def lag_ticks(self, dt_s: float) -> int:
        """Ticks a sample may be behind the latest clock tick."""
        return math.ceil(self.max_lag_s / dt_s)


@dataclass(frozen=True)
class Verdict:
    """What the gate makes of one sample: ``reason`` None means accepted.

    note: something worth an event even though the sample was accepted
    (:data:`CLOCK_RESYNCED`, :data:`POSITION_REANCHORED`).
    """

    reason: str | None = None
    detail: str = ""
    note: str | None = None

    @property
    def ok(self) -> bool:
        return self.reason is None


ACCEPT = Verdict()


def check_tick(tick: int, clock_tick: int, lead_ticks: int, lag_ticks: int) -> Verdict:
    """A sample's SITL ``tick`` against the latest lockstep ``clock_tick``."""
    if tick > clock_tick + lead_ticks:
        return Verdict("tick_ahead", f"tick {tick} is {tick - clock_tick} ahead of the clock's tick {clock_tick} "
                                     f"(at most {lead_ticks})")
    if tick < clock_tick - lag_ticks:
        return Verdict("tick_behind", f"tick {tick} is {clock_tick - tick} behind the clock's tick {clock_tick} "
                                      f"(at most {lag_ticks})")
    return ACCEPT


def check_range(range_m: float, limits: PlausibilityLimits) -> Verdict:
    """A range [m] against ``[min_range_m, max_range_m]``."""
    if range_m < limits.min_range_m:
        return Verdict("range_too_small", f"range {range_m:g} m is below {limits.min_range_m:g} m")
    if range_m > limits.max_range_m:
        return Verdict("range_too_large", f"range {range_m:g} m is above {limits.max_range_m:g} m")
    return ACCEPT


class ClockGate:
    """One sender's clock as the receiver sees it (see the module's docstring). Times [s]."""

    def __init__(self, max_lead_s: float, max_lag_s: float, resync_after_s: float) -> None:
        self.max_lead_s = max_lead_s
        self.max_lag_s = max_lag_s
        self.resync_after_s = resync_after_s
        self.offset_s: float | None = None
        """Smallest (receipt ``ref_s`` - ``t``) of the accepted samples [s] (rate-limited after
        the learning period); None before the first."""
        self._rejecting_since_s: float | None = None
        self._learning_until_s = -math.inf
        self._last_ref_s = -math.inf

    def reset(self) -> None:
        self.offset_s = None
        self._rejecting_since_s = None

    def _learn(self, t_s: float, ref_s: float, fresh: bool = False) -> None:
        lag_s = ref_s - t_s
        if fresh or self.offset_s is None:
            self.offset_s = lag_s
            self._learning_until_s = ref_s + self.resync_after_s
        elif ref_s <= self._learning_until_s:
            self.offset_s = min(self.offset_s, lag_s)
        else:
            floor_s = self.offset_s - MAX_DRIFT * max(0.0, ref_s - self._last_ref_s)
            self.offset_s = min(self.offset_s, max(lag_s, floor_s))
        self._last_ref_s = max(self._last_ref_s, ref_s) if not fresh else ref_s

    def check(self, t_s: float, ref_s: float, learn: bool = True, extra_lead_s: float = 0.0) -> Verdict:
        """Accept or reject a sample stamped ``t_s`` (sender) received at ``ref_s`` (receiver).

        learn: the sample may teach the offset (odometry) or only be checked (ranges: they share
        the odometry's clock, and a sender's ranges alone never re-learn it).
        extra_lead_s: added to ``max_lead_s`` (lockstep: one tick, as a tick's odometry can
        reach the service before that tick's clock).
        """
        if self.offset_s is None:
            if learn:
                self._learn(t_s, ref_s, fresh=True)
            return ACCEPT
        expected_s = ref_s - self.offset_s  # the newest t the sender can honestly have sent by now
        ahead_s = t_s - expected_s
        lead_s = self.max_lead_s + extra_lead_s
        if ahead_s > lead_s:
            v = Verdict("time_ahead", f"t = {t_s:.6g} s is {ahead_s:.3g} s ahead of the sender's clock "
                                      f"(at most {lead_s:g} s)")
        elif -ahead_s > self.max_lag_s:
            v = Verdict("time_behind", f"t = {t_s:.6g} s is {-ahead_s:.3g} s behind the sender's clock "
                                       f"(at most {self.max_lag_s:g} s)")
        else:
            if learn:
                self._learn(t_s, ref_s)
                self._rejecting_since_s = None
            return ACCEPT
        if not learn:
            return v
        if self._rejecting_since_s is None:
            self._rejecting_since_s = ref_s
        elif ref_s - self._rejecting_since_s >= self.resync_after_s:
            self._learn(t_s, ref_s, fresh=True)
            self._rejecting_since_s = None
            return Verdict(None, f"only implausible timestamps for {self.resync_after_s:g} s "
                                 f"({v.detail}): the sender's clock is learnt again", CLOCK_RESYNCED)
        return v


class MotionGate:
    """One agent's horizontal motion (see the module's docstring). World xy [m], sender's t [s]."""

    def __init__(self, max_speed_mps: float, margin_m: float, reanchor_after_s: float, min_samples: int = 3) -> None:
        self.max_speed_mps = max_speed_mps
        self.margin_m = margin_m
        self.reanchor_after_s = reanchor_after_s
        self.min_samples = min_samples
        self._anchor: tuple[float, float, float] | None = None
        """(t, x, y) of the newest accepted sample."""
        self._chain_t0_s = 0.0
        self._chain_last: tuple[float, float, float] | None = None
        self._chain_n = 0

    def reset(self) -> None:
        self._anchor = None
        self._chain_last = None
        self._chain_n = 0

    def allowed_m(self, dt_s: float) -> float:
        """The furthest [m] an agent can move in ``dt_s`` seconds."""
        return self.max_speed_mps * abs(dt_s) + self.margin_m

    def check(self, t_s: float, x_m: float, y_m: float) -> Verdict:
        if self._anchor is None:
            self._anchor = (t_s, x_m, y_m)
            return ACCEPT
        ta, xa, ya = self._anchor
        d_m = math.hypot(x_m - xa, y_m - ya)
        allowed = self.allowed_m(t_s - ta)
        if d_m <= allowed:
            if t_s >= ta:
                self._anchor = (t_s, x_m, y_m)
            self._chain_last, self._chain_n = None, 0
            return ACCEPT
        last = self._chain_last
        if last is not None and t_s > last[0] and math.hypot(x_m - last[1], y_m - last[2]) <= self.allowed_m(
                t_s - last[0]):
            self._chain_n += 1
        else:
            self._chain_t0_s, self._chain_n = t_s, 1
        self._chain_last = (t_s, x_m, y_m)
        if self._chain_n >= self.min_samples and t_s - self._chain_t0_s >= self.reanchor_after_s:
            self._anchor = (t_s, x_m, y_m)
            self._chain_last, self._chain_n = None, 0
            return Verdict(None, f"odometry consistent at a new place for {self.reanchor_after_s:g} s, "
                                 f"{d_m:.1f} m from the last accepted position: accepted there", POSITION_REANCHORED)
        return Verdict("teleport", f"position moved {d_m:.3g} m in {t_s - ta:.3g} s "
                                   f"(at most {allowed:.3g} m at {self.max_speed_mps:g} m/s)")


class AgentGate:
    """Everything the service checks about one agent's valid samples."""

    def __init__(self, limits: PlausibilityLimits) -> None:
        self.limits = limits
        self.clock = ClockGate(limits.max_lead_s, limits.max_lag_s, limits.reanchor_after_s)
        self.motion = MotionGate(limits.max_speed_mps, limits.jump_margin_m, limits.reanchor_after_s)

    @property
    def offset_s(self) -> float | None:
        """The learnt (receiver - sender) clock offset plus least latency [s], or None."""
        return self.clock.offset_s

    def reset(self) -> None:
        """Forget the agent's clock and position (it left its team)."""
        self.clock.reset()
        self.motion.reset()

    def _tick(self, tick: int | None, clock_tick: int | None, tick_s: float | None) -> Verdict:
        if tick is None or clock_tick is None or not tick_s:
            return ACCEPT
        return check_tick(tick, clock_tick, self.limits.lead_ticks(tick_s), self.limits.lag_ticks(tick_s))

    def odom(self, t_s: float, x_m: float, y_m: float, ref_s: float | None, tick: int | None = None,
             clock_tick: int | None = None, tick_s: float | None = None) -> Verdict:
        """An odometry sample: tick (lockstep), then time, then position.

        ref_s: the receiver's clock at receipt, None when there is none yet (lockstep before the
        first clock: time is not checked). tick_s: the lockstep tick [s], None in real time.
        """
        v = self._tick(tick, clock_tick, tick_s)
        if not v.ok:
            return v
        note = None
        if ref_s is not None:
            v = self.clock.check(t_s, ref_s, learn=True, extra_lead_s=tick_s or 0.0)
            if not v.ok:
                return v
            if v.note is not None:
                self.motion.reset()  # a new clock: the last position's time means nothing now
                note = v
        m = self.motion.check(t_s, x_m, y_m)
        return m if (not m.ok or m.note is not None or note is None) else note

    def range(self, t_s: float, range_m: float, ref_s: float | None, tick: int | None = None,
              clock_tick: int | None = None, tick_s: float | None = None) -> Verdict:
        """A range sample: tick (lockstep), time (against the odometry's clock), value."""
        v = self._tick(tick, clock_tick, tick_s)
        if v.ok and ref_s is not None:
            v = self.clock.check(t_s, ref_s, learn=False, extra_lead_s=tick_s or 0.0)
        return v if not v.ok else check_range(range_m, self.limits)
