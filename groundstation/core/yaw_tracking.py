"""Tracking a moving yaw set-point with a yaw-rate command (the Tello driver's heading loop): pure math, times as
arguments, no I/O.

A vehicle flown by yaw *rate* (a Tello's ``rc`` yaw) gets a yaw *set-point* with each command (about 10 Hz), which
turns with the formation (about 75 deg/s on the default scenario). A P loop alone trails a set-point turning at w by
w / gain; :class:`YawSetpoint` estimates the set-point's own rate (the feed-forward) and carries it on to the
sending instant, and :func:`yaw_rate_command` adds the P term on the error (:func:`heading_error`: the short way
round, or the long way when that meets a fast set-point sooner). Angles [rad, ccw, one frame]; times [s, one clock].
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass

from groundstation.core.frames import wrap_angle

YAW_FF_WINDOW_S = 0.35
"""The yaw feed-forward is the set-point's rate of change over the commands of this last span [s] (3-4 commands at
the service's 10 Hz: the median of their 2-3 slopes)."""
YAW_FF_MIN_DT_S = 0.02
"""Two yaws closer in time than this [s] (a burst of late commands) make no slope of the feed-forward."""
YAW_FF_GAP_S = 0.5
"""Yaw set-points further apart than this [s] do not make a rate (a hold, a pause in the commands): the history
starts again."""
YAW_EXTRAPOLATE_MAX_S = 0.25
"""The set-point is carried on at its rate for at most this long after its command arrived [s] (a command's
``ttl_s``: after it the vehicle holds anyway)."""


@dataclass
class YawSetpoint:
    """A moving yaw set-point [rad, ccw, the vehicle's native frame] built from the commands' yaws and their
    arrival times [s, any one clock]: where it is at an instant and how fast it turns. Pure (times are
    arguments); the Tello link keeps one per vehicle under its lock.

    history: (arrival [s], unwrapped yaw [rad]) of the commands within ``YAW_FF_WINDOW_S`` of the last one.
    frozen: the set-point no longer moves (a hold, or a command that keeps the heading): rate 0.
    turn: the way the heading last turned to close on it (+1 ccw, -1 cw, 0 not yet): :func:`heading_error`'s
    hysteresis.
    """

    history: deque[tuple[float, float]]
    frozen: bool = False
    turn: float = 0.0

    @classmethod
    def fixed(cls, yaw_rad: float, t_s: float) -> YawSetpoint:
        """A set-point that stays at ``yaw_rad`` (set at ``t_s``)."""
        return cls(deque([(t_s, yaw_rad)]), frozen=True)

    def update(self, t_s: float, yaw_rad: float) -> None:
        """A command's yaw arrived at ``t_s``."""
        h = self.history
        if h and (self.frozen or not (0.0 <= t_s - h[-1][0] <= YAW_FF_GAP_S)):
            h.clear()
        last = h[-1][1] if h else yaw_rad
        h.append((t_s, last + wrap_angle(yaw_rad - last)))  # unwrapped: the rate never sees a 2 pi step
        while len(h) > 2 and t_s - h[0][0] > YAW_FF_WINDOW_S:
            h.popleft()
        self.frozen = False

    def freeze(self, t_s: float) -> None:
        """From ``t_s`` the set-point stays where it is then (at most ``YAW_EXTRAPOLATE_MAX_S`` on from the last
        yaw): a hold, a command without a yaw."""
        if not self.frozen:
            y = self.at(t_s)
            self.history = deque([(t_s, y)])
            self.frozen = True

    def rate_rad_s(self) -> float:
        """The set-point's rate of change [rad/s, ccw]: the median of the slopes between consecutive yaws of the
        history at least ``YAW_FF_MIN_DT_S`` apart (one step of the set-point, an estimate that jumped, moves the
        median little; 0 with none, or frozen)."""
        h = self.history
        if self.frozen or len(h) < 2:
            return 0.0
        slopes = sorted((y1 - y0) / (t1 - t0) for (t0, y0), (t1, y1) in itertools.pairwise(h)
                        if t1 - t0 >= YAW_FF_MIN_DT_S)
        if not slopes:
            return 0.0
        n = len(slopes)
        return slopes[n // 2] if n % 2 else 0.5 * (slopes[n // 2 - 1] + slopes[n // 2])

    def at(self, t_s: float) -> float:
        """The set-point at ``t_s`` [rad, wrapped]: the last yaw carried on at :meth:`rate_rad_s` for the time since
        it arrived (0 .. ``YAW_EXTRAPOLATE_MAX_S``)."""
        t0, y0 = self.history[-1]
        dt = min(max(0.0, t_s - t0), YAW_EXTRAPOLATE_MAX_S)
        return wrap_angle(y0 + self.rate_rad_s() * dt)


TURN_HYSTERESIS = 1.5
"""The heading keeps the way it turns unless the other way would close on the set-point this many times sooner."""
LONG_WAY_MIN_RAD = math.radians(60.0)
"""The long way round is considered only for an error beyond this [rad]: nearer, the target is in or by the
camera's +-35 deg, and chasing it (even if it slowly gains) keeps it in sight longer than a turn the other way."""


def heading_error(setpoint_rad: float, heading_rad: float, feedforward_rad_s: float, max_rate_rad_s: float,
                  turn: float = 0.0) -> float:
    """The heading error to close [rad]: ``setpoint_rad - heading_rad`` the short way round (wrapped into
    (-pi, pi]) or the long way (that less 2 pi towards the other side), whichever closes sooner at
    ``max_rate_rad_s`` while the set-point turns at ``feedforward_rad_s``. A set-point turning nearly as fast as the
    vehicle can is caught up only slowly from behind (a 60 deg gap at 80 deg/s against 90 deg/s: 6 s) and met
    much sooner head on (300 deg at 170 deg/s: 1.8 s). Only for an error beyond ``LONG_WAY_MIN_RAD``; ``turn``: the
    way chosen last (+1 ccw, -1 cw, 0 none), kept unless the other way is ``TURN_HYSTERESIS`` times sooner. Angles
    [rad, ccw, one frame]."""
    short = wrap_angle(setpoint_rad - heading_rad)
    if short == 0.0:
        return 0.0
    long = short - math.copysign(math.tau, short)

    def time_s(e: float) -> float:  # the gap closes at max - w (chasing it) or max + w (meeting it)
        closing = max_rate_rad_s - math.copysign(1.0, e) * feedforward_rad_s
        return abs(e) / closing if closing > 1e-9 else math.inf

    if abs(short) <= LONG_WAY_MIN_RAD:
        return short
    keep, other = (long, short) if turn != 0.0 and math.copysign(1.0, long) == turn else (short, long)
    return other if time_s(other) * TURN_HYSTERESIS < time_s(keep) else keep


def yaw_rate_command(setpoint_rad: float, feedforward_rad_s: float, heading_rad: float, gain_per_s: float,
                     max_rate_rad_s: float, turn: float = 0.0) -> float:
    """The yaw rate to fly [rad/s, ccw]: the set-point's own rate plus ``gain_per_s`` x the heading error
    (:func:`heading_error`: the short way round, or the long way when that meets a fast set-point sooner),
    clamped to +-``max_rate_rad_s``. Angles [rad, ccw, one frame]."""
    e = heading_error(setpoint_rad, heading_rad, feedforward_rad_s, max_rate_rad_s, turn)
    rate = feedforward_rad_s + gain_per_s * e
    return max(-max_rate_rad_s, min(max_rate_rad_s, rate))
