"""Safety rules that need more than one command: a polygon geofence, minimum separation between
agents, and an acceleration limit. Pure, no I/O; time and state are arguments.

Frames and units: world xy [m] (x east, y north), velocities [m/s], ``dt_s`` [s].

They run after :func:`groundstation.core.safety.filter_velocity`'s speed clamps and box geofence,
in this order (``docs/safety.md``), each only ever *reducing* what the vehicle is asked to do:

1. :func:`limit_acceleration`: the change from the agent's previous command is at most
   ``max_accel_mps2 * dt_s`` (the norm of the horizontal change; vz alike on its own);
   a reduction of speed is never slowed down;
2. :func:`keep_separation`: a velocity component towards a neighbour that would bring the two
   closer than ``min_separation_m`` within the tick is removed (neighbours at their current
   positions: conservative, and the same rule on both sides);
3. :func:`polygon_fence`: a vehicle inside the polygon may not cross its boundary within the
   tick (the velocity is scaled to reach it); one outside may only move towards the polygon.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Point = tuple[float, float]


# --------------------------------------------------------------------------- polygon geofence


def polygon_ok(polygon: Sequence[Point]) -> str | None:
    """None for a usable polygon (at least 3 finite vertices, non-zero area, no self-crossing
    edges), else why not."""
    n = len(polygon)
    if n < 3:
        return f"needs at least 3 vertices, got {n}"
    if not all(len(p) == 2 and all(math.isfinite(c) for c in p) for p in polygon):
        return "every vertex is a finite [x, y] pair"
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue  # neighbours share a vertex
            if _segments_cross(polygon[i], polygon[(i + 1) % n], polygon[j], polygon[(j + 1) % n]):
                return f"edges {i} and {j} cross"
    area2 = sum(polygon[i][0] * polygon[(i + 1) % n][1] - polygon[(i + 1) % n][0] * polygon[i][1] for i in range(n))
    if abs(area2) < 1e-9:
        return "has no area"
    return None


def _cross(o: Point, a: Point, b: Point) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _segments_cross(a: Point, b: Point, c: Point, d: Point) -> bool:
    d1, d2, d3, d4 = _cross(c, d, a), _cross(c, d, b), _cross(a, b, c), _cross(a, b, d)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


def inside(polygon: Sequence[Point], p: Point) -> bool:
    """Point in polygon (even-odd rule; a point on the boundary counts as inside)."""
    x, y = p
    n = len(polygon)
    hit = False
    for i in range(n):
        (x1, y1), (x2, y2) = polygon[i], polygon[(i + 1) % n]
        if _on_segment((x1, y1), (x2, y2), p):
            return True
        if (y1 > y) != (y2 > y):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if xc > x:
                hit = not hit
    return hit


def _on_segment(a: Point, b: Point, p: Point, eps: float = 1e-9) -> bool:
    if abs(_cross(a, b, p)) > eps * max(1.0, math.dist(a, b)):
        return False
    return min(a[0], b[0]) - eps <= p[0] <= max(a[0], b[0]) + eps and min(a[1], b[1]) - eps <= p[1] <= max(
        a[1], b[1]) + eps


def nearest_on_boundary(polygon: Sequence[Point], p: Point) -> Point:
    """The point of the polygon's boundary nearest to ``p``."""
    best, best_d = polygon[0], math.inf
    n = len(polygon)
    for i in range(n):
        a, b = polygon[i], polygon[(i + 1) % n]
        ab = (b[0] - a[0], b[1] - a[1])
        L2 = ab[0] ** 2 + ab[1] ** 2
        t = 0.0 if L2 == 0 else max(0.0, min(1.0, ((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / L2))
        q = (a[0] + t * ab[0], a[1] + t * ab[1])
        d = math.dist(p, q)
        if d < best_d:
            best, best_d = q, d
    return best


def polygon_fence(polygon: Sequence[Point], p: Point, v: Point, dt_s: float) -> tuple[Point, bool]:
    """The horizontal velocity after the polygon fence, and whether it changed.

    Inside: if ``p + v dt`` leaves the polygon, ``v`` is scaled down so the vehicle reaches the
    first boundary crossing exactly (never reversed). Outside: only the component towards the
    nearest boundary point is kept (a vehicle outside may come back, not go further)."""
    if not polygon or dt_s <= 0 or not all(math.isfinite(c) for c in (*p, *v)):
        return v, False
    if v == (0.0, 0.0):
        return v, False
    if not inside(polygon, p):
        q = nearest_on_boundary(polygon, p)
        d = math.dist(p, q)
        if d == 0:
            return v, False
        n = ((q[0] - p[0]) / d, (q[1] - p[1]) / d)
        along = v[0] * n[0] + v[1] * n[1]
        out = (max(0.0, along) * n[0], max(0.0, along) * n[1])
        return out, out != v
    end = (p[0] + v[0] * dt_s, p[1] + v[1] * dt_s)
    t_hit = 1.0
    n = len(polygon)
    for i in range(n):
        t = _hit_param(p, end, polygon[i], polygon[(i + 1) % n])
        if t is not None and t < t_hit:
            t_hit = t
    if t_hit >= 1.0 and inside(polygon, end):
        return v, False
    if t_hit >= 1.0:  # it leaves from the boundary itself (a crossing at t = 0): slide along its edge
        for i in range(n):
            a, b = polygon[i], polygon[(i + 1) % n]
            if not _on_segment(a, b, p):
                continue
            e = (b[0] - a[0], b[1] - a[1])
            e2 = e[0] ** 2 + e[1] ** 2
            if e2 == 0:
                continue
            along = (v[0] * e[0] + v[1] * e[1]) / e2
            slide = (along * e[0], along * e[1])
            slid, _ = polygon_fence(polygon, p, slide, dt_s) if slide != v else (slide, False)
            tip = (p[0] + slid[0] * dt_s, p[1] + slid[1] * dt_s)
            if inside(polygon, tip):
                return slid, True
        return (0.0, 0.0), True
    k = max(0.0, min(1.0, t_hit))
    return (v[0] * k, v[1] * k), True


def _hit_param(p: Point, q: Point, a: Point, b: Point) -> float | None:
    """Where along p→q (0..1) the segment crosses a→b, if it does (leaving or touching)."""
    r = (q[0] - p[0], q[1] - p[1])
    s = (b[0] - a[0], b[1] - a[1])
    den = r[0] * s[1] - r[1] * s[0]
    if abs(den) < 1e-15:
        return None
    ap = (a[0] - p[0], a[1] - p[1])
    t = (ap[0] * s[1] - ap[1] * s[0]) / den
    u = (ap[0] * r[1] - ap[1] * r[0]) / den
    if 1e-12 < t <= 1.0 and 0.0 <= u <= 1.0:
        return t
    return None


# --------------------------------------------------------------------------- separation


def keep_separation(positions_m: dict[str, Point], velocities_mps: dict[str, Point], dt_s: float,
                    min_separation_m: float) -> tuple[dict[str, Point], set[str]]:
    """Velocities with every component removed that would bring an agent within
    ``min_separation_m`` of a neighbour (at the neighbour's current position) in this tick; and
    the agents whose velocity changed. Agents already too close may move apart, not closer."""
    out = dict(velocities_mps)
    changed: set[str] = set()
    if min_separation_m <= 0 or dt_s <= 0:
        return out, changed
    ids = [a for a in velocities_mps if a in positions_m and all(math.isfinite(c) for c in positions_m[a])]
    for a in ids:
        vx, vy = out[a]
        pa = positions_m[a]
        for b, pb in positions_m.items():
            if b == a or not all(math.isfinite(c) for c in pb):
                continue
            dx, dy = pb[0] - pa[0], pb[1] - pa[1]
            d = math.hypot(dx, dy)
            if d > min_separation_m + math.hypot(vx, vy) * dt_s + 1e-9:
                continue  # cannot come within the limit this tick
            end = (pa[0] + vx * dt_s, pa[1] + vy * dt_s)
            if math.dist(end, pb) >= min_separation_m:
                continue
            if d == 0:
                vx, vy = 0.0, 0.0  # on top of each other: nothing is safe but stopping
                changed.add(a)
                continue
            u = (dx / d, dy / d)
            toward = vx * u[0] + vy * u[1]
            if toward > 0:
                vx, vy = vx - toward * u[0], vy - toward * u[1]
                changed.add(a)
        out[a] = (vx, vy)
    return out, changed


# --------------------------------------------------------------------------- acceleration


def limit_acceleration(v_mps: tuple[float, float, float], previous_mps: tuple[float, float, float] | None,
                       dt_s: float, max_accel_mps2: float) -> tuple[tuple[float, float, float], bool]:
    """``v_mps`` with its change from ``previous_mps`` bounded by ``max_accel_mps2 * dt_s``
    (horizontal norm, and vz on its own). Slowing down is never limited: a change that reduces
    the speed on an axis group passes as asked. No previous command (or a limit <= 0): unchanged."""
    if previous_mps is None or max_accel_mps2 <= 0 or dt_s <= 0:
        return v_mps, False
    step = max_accel_mps2 * dt_s
    vx, vy, vz = v_mps
    px, py, pz = previous_mps
    changed = False
    dx, dy = vx - px, vy - py
    dh = math.hypot(dx, dy)
    if dh > step and (math.hypot(vx, vy) > math.hypot(px, py) + 1e-12 or (vx * px + vy * py) < 0):
        k = step / dh
        vx, vy = px + dx * k, py + dy * k
        changed = True
    if abs(vz - pz) > step and abs(vz) > abs(pz):
        vz = pz + math.copysign(step, vz - pz)
        changed = True
    return (vx, vy, vz), changed
