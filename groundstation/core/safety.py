"""Central safety filter: every velocity command passes through here. Pure, no I/O.

Units: velocities in m/s in the ``world`` frame (x east, y north, z up);
positions in metres.

Order of operations (each documented in ``docs/safety.md``):

1. a non-finite component makes the whole command a hold (zero velocity);
2. per-axis clamp of vx, vy to ``max_axis_speed_mps``;
3. horizontal norm clamp to ``max_horizontal_speed_mps`` (direction kept);
4. vz clamp to ``max_vertical_speed_mps``;
5. geofence: on each axis, if the vehicle is at or beyond a wall, the velocity
   component pointing further out is cut to zero; if it would cross the wall
   within this tick, the component is reduced to reach the wall exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SafetyLimits:
    """Safety limits enforced centrally on every command (and again, speed only, in drivers).

    max_axis_speed_mps: per-axis clamp of the horizontal velocity [m/s].
    max_horizontal_speed_mps: clamp of the horizontal speed (norm) [m/s].
    max_vertical_speed_mps: clamp of |vz| [m/s].
    geofence_min_m / geofence_max_m: the box [m, world xyz] a vehicle may not leave:
        a command that would take it further out is cut to zero on that axis.
    altitude_m: flying altitude the service holds [m, world z].
    geofence_polygon_m: a polygon [m, world xy, vertices in order] the vehicles may not leave,
        within the box (empty: the box alone); the box's z range is the altitude band.
    min_separation_m: the closest two agents of a team may be commanded to come [m] (0: off).
    max_accel_mps2: the largest change of an agent's commanded velocity per second [m/s^2]
        (0: off); slowing down is never limited. See groundstation/core/swarm_safety.py.
    """

    max_axis_speed_mps: float = 5.0
    max_horizontal_speed_mps: float = 7.5
    max_vertical_speed_mps: float = 1.0
    geofence_min_m: tuple[float, float, float] = (-1000.0, -1000.0, 0.0)
    geofence_max_m: tuple[float, float, float] = (1000.0, 1000.0, 20.0)
    altitude_m: float = 1.0
    geofence_polygon_m: tuple[tuple[float, float], ...] = ()
    min_separation_m: float = 0.5
    max_accel_mps2: float = 0.0



@dataclass(frozen=True)
class FilteredCommand:
    """The filtered velocity [m/s] and what the filter changed (empty when nothing)."""

    vx_mps: float
    vy_mps: float
    vz_mps: float
    limited: tuple[str, ...] = ()


def _clamp(v: float, lim: float) -> float:
    return max(-lim, min(lim, v))


def filter_velocity(
    v_mps: tuple[float, float, float],
    position_m: tuple[float, float, float],
    dt_s: float,
    limits: SafetyLimits,
) -> FilteredCommand:
    """Apply the limits to one command for a vehicle at ``position_m`` over one tick ``dt_s``."""
    vx, vy, vz = (float(c) for c in v_mps)
    limited: list[str] = []
    if not all(math.isfinite(c) for c in (vx, vy, vz)):
        return FilteredCommand(0.0, 0.0, 0.0, ("non_finite",))
    a = limits.max_axis_speed_mps
    cx, cy = _clamp(vx, a), _clamp(vy, a)
    if (cx, cy) != (vx, vy):
        limited.append("axis_speed")
    vx, vy = cx, cy
    h = math.hypot(vx, vy)
    if h > limits.max_horizontal_speed_mps:
        k = limits.max_horizontal_speed_mps / h
        vx, vy = vx * k, vy * k
        limited.append("horizontal_speed")
    cz = _clamp(vz, limits.max_vertical_speed_mps)
    if cz != vz:
        limited.append("vertical_speed")
    vz = cz
    out = [vx, vy, vz]
    if all(math.isfinite(p) for p in position_m):
        for i in range(3):
            lo, hi, p = limits.geofence_min_m[i], limits.geofence_max_m[i], float(position_m[i])
            v = out[i]
            if v > 0 and p + v * dt_s > hi:
                out[i] = max(0.0, (hi - p) / dt_s)
                limited.append("geofence")
            elif v < 0 and p + v * dt_s < lo:
                out[i] = min(0.0, (lo - p) / dt_s)
                limited.append("geofence")
    return FilteredCommand(out[0], out[1], out[2], tuple(dict.fromkeys(limited)))
