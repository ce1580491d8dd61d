"""Time alignment of odometry and ranges. Pure, time as argument.

Ranges and odometry arrive at different instants. :class:`PoseHistory` keeps an
agent's recent odometry (sender's clock) so that each range can be paired with
the agent's position *at the range's timestamp*: linear interpolation between
the two bracketing samples, or the nearest sample when the range is newer than
the newest odometry by at most ``max_extrapolation_s`` (constant velocity over
that gap). Frames: world xy [m]; times [s] on the sender's clock.
"""

from __future__ import annotations

import bisect
from collections import deque


class PoseHistory:
    """Recent (t, x, y, vx, vy) samples of one agent, oldest first."""

    def __init__(self, maxlen: int = 64, max_extrapolation_s: float = 0.2) -> None:
        self._t: deque[float] = deque(maxlen=maxlen)
        self._p: deque[tuple[float, float, float, float]] = deque(maxlen=maxlen)
        self.max_extrapolation_s = max_extrapolation_s

    def __len__(self) -> int:
        return len(self._t)

    def add(self, t_s: float, x_m: float, y_m: float, vx_mps: float = 0.0, vy_mps: float = 0.0) -> None:
        """Append a sample; an out-of-order (older) sample is ignored."""
        if self._t and t_s <= self._t[-1]:
            if t_s == self._t[-1]:
                self._p[-1] = (x_m, y_m, vx_mps, vy_mps)
            return
        self._t.append(t_s)
        self._p.append((x_m, y_m, vx_mps, vy_mps))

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
