"""Time alignment of odometry and ranges. Pure, time as argument.

Ranges and odometry arrive at different instants. :class:`PoseHistory` keeps an
agent's recent odometry (sender's clock) so that each range can be paired with
the agent's position *at the range's timestamp*: linear interpolation between
the two bracketing samples, or the nearest sample when the range is newer than
the newest odometry by at most ``max_extrapolation_s`` (constant velocity over
that gap). Frames: world xy [m]; times [s] on the sender's clock.

A sample older than the newest is inserted in time order (not dropped), so a sample with a
wrong, far-future stamp that got in cannot hide the honest samples that follow it; the
service's plausibility gate (:mod:`groundstation.core.plausibility`) keeps such samples out in
the first place.
"""

from __future__ import annotations

import bisect


class PoseHistory:
    """Recent (t, x, y, vx, vy) samples of one agent, in time order, at most ``maxlen``."""

    def __init__(self, maxlen: int = 64, max_extrapolation_s: float = 0.2) -> None:
        self.maxlen = maxlen
        self._t: list[float] = []
        self._p: list[tuple[float, float, float, float]] = []
        self.max_extrapolation_s = max_extrapolation_s

    def __len__(self) -> int:
        return len(self._t)

    def clear(self) -> None:
        self._t.clear()
        self._p.clear()

    def add(self, t_s: float, x_m: float, y_m: float, vx_mps: float = 0.0, vy_mps: float = 0.0) -> None:
        """Add a sample in time order; a sample at an existing time replaces it; the oldest go first
        beyond ``maxlen`` (an out-of-order sample older than a full history is dropped)."""
        p = (x_m, y_m, vx_mps, vy_mps)
        ts = self._t
        if not ts or t_s > ts[-1]:
            ts.append(t_s)
            self._p.append(p)
        else:
            i = bisect.bisect_left(ts, t_s)
            if ts[i] == t_s:
                self._p[i] = p
                return
            if i == 0 and len(ts) >= self.maxlen:
                return
            ts.insert(i, t_s)
            self._p.insert(i, p)
        if len(ts) > self.maxlen:
            del ts[0], self._p[0]

    def at(self, t_s: float) -> tuple[float, float] | None:
        """Position at ``t_s`` [m], or None when ``t_s`` is outside what the history can tell."""
        if not self._t:
            return None
        ts = self._t
        if t_s >= ts[-1]:
            gap = t_s - ts[-1]
            if gap > self.max_extrapolation_s:
                return None
            x, y, vx, vy = self._p[-1]
            return x + vx * gap, y + vy * gap
        if t_s < ts[0]:
            return None
        i = bisect.bisect_right(ts, t_s)  # ts[i-1] <= t < ts[i]
        t0, t1 = ts[i - 1], ts[i]
        (x0, y0, _, _), (x1, y1, _, _) = self._p[i - 1], self._p[i]
        a = (t_s - t0) / (t1 - t0)
        return x0 + a * (x1 - x0), y0 + a * (y1 - y0)
