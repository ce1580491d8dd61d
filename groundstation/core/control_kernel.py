"""The controller's common path as one compiled kernel (numba), for one team or many. Pure, no I/O.

:func:`groundstation.core.encircle.team_commands` (one team, when its parameters are in the subset
:func:`supports` accepts) and :func:`groundstation.core.batch_control.batch_team_commands` (K teams)
both call :func:`control_teams`, a compiled loop over the teams that runs the same per-team kernel
(``_control_team``) on each row: the two agree to the last bit by construction, whatever the number of
teams. What is outside the subset (the predictive DASC, ``max_accel_mps2 > 0``, a polygon geofence,
per-agent limits, ``step_s <= 0``) stays on ``team_commands``' numpy path.

Per team, in this order (the numpy path's steps and tie rules, ``encircle.team_commands``):

1. eq. (10) with N evenly spaced offsets: ``u_i = alpha (x_i - s_hat + R(2 pi i / N) zeta(r, k))``,
   ``zeta = r [sin(omega k + phase), cos(omega k + phase)]`` (the team's phase: the excitation boost's,
   worked out by the caller, which owns the ``BoostState``); ``R`` from :func:`controller.rotation`
   (exact at multiples of pi/2), passed in as a table;
2. the per-axis saturation ``|u| <= max_step_m`` (NaN passes, as ``np.clip``), eq. (11)'s yaw to face
   ``s_hat`` (``atan2``), the velocity ``u / step_s``, the altitude hold ``vz = gain (altitude_m - z)``;
3. :func:`groundstation.core.safety.filter_velocity`: a non-finite component holds (0, 0, 0), the axis
   clamp, the horizontal-speed clamp (``hypot``), the vertical clamp, the box geofence (agents at a finite
   position); Python's ``min``/``max`` tie rules (``min(a, b)`` is ``b`` only when ``b < a``);
4. :func:`groundstation.core.swarm_safety.keep_separation` within the team (``min_separation_m > 0`` and
   N > 1): agent a against each neighbour b (finite positions, index order), a's velocity as it goes.

Each agent's ``limited`` flags (the ``L_*`` bits; :data:`LIMITED` turns a mask into
``FilteredCommand.limited``, in the numpy path's order) come out beside the velocities.

Not bit for bit with the numpy arithmetic it replaces: ``math.hypot`` here is the C library's (CPython's
``math.hypot`` is its own algorithm), ``atan2`` the C library's against numpy's ``arctan2``, and the
formation offsets two products and a sum against numpy's ``matmul``; ``tests/unit/test_control_kernel.py``
bounds the differences against the former code (``tests/unit/control_oracle.py``).

Compilation: numba is imported, and the kernel compiled (or loaded from numba's cache), at the first
:func:`kernel` call (a :class:`~groundstation.core.encircle.BoostState`'s construction warms it, so a
service or offline loop pays it when it builds its teams, not in a tick), never at import; caching as
:mod:`groundstation.core.window_kernel` (``cache=True``, next to this file or in ``NUMBA_CACHE_DIR``).

Frames and units: world xy(z) [m], velocities [m/s], yaw [rad, counter-clockwise from +x]; ``step_s`` is
one controller tick [s].
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from groundstation.core.controller import DascParams, rotation
from groundstation.core.jit import compile_in_place
from groundstation.core.safety import SafetyLimits

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# the parameter vector (float64)
(P_ALPHA, P_RADIUS, P_OMEGA, P_SATURATE, P_MAX_STEP, P_STEP_S, P_ALT_GAIN, P_ALTITUDE, P_AXIS, P_HORIZ, P_VERT,
 P_GMIN, P_GMAX, P_SEP) = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 14, 17)
N_PARAMS = 18

# the limited flags, in FilteredCommand.limited's order
L_NON_FINITE, L_AXIS, L_HORIZONTAL, L_VERTICAL, L_GEOFENCE, L_SEPARATION = 1, 2, 4, 8, 16, 32
_NAMES = ("non_finite", "axis_speed", "horizontal_speed", "vertical_speed", "geofence", "separation")
LIMITED: tuple[tuple[str, ...], ...] = tuple(
    tuple(name for bit, name in enumerate(_NAMES) if mask >> bit & 1) for mask in range(1 << len(_NAMES)))
"""``LIMITED[mask]``: the ``FilteredCommand.limited`` of an agent whose flags are ``mask``."""


def supports(controller: DascParams, limits: SafetyLimits, step_s: float) -> bool:
    """Whether the kernel computes what ``team_commands`` does with these parameters (one set of limits for
    the team's agents; not the predictive DASC, no acceleration limit, no polygon geofence, a positive tick)."""
    return (not controller.predictive and limits.max_accel_mps2 <= 0 and not limits.geofence_polygon_m
            and step_s > 0)


def params_vector(controller: DascParams, limits: SafetyLimits, step_s: float, altitude_gain_per_s: float
                  ) -> FloatArray:
    """The kernel's parameter vector (``P_*``) from the controller, the (team's) limits, the tick [s] and the
    altitude hold's gain [1/s]."""
    out = np.zeros(N_PARAMS)
    out[P_ALPHA], out[P_RADIUS], out[P_OMEGA] = controller.alpha, controller.radius_m, controller.omega_rad_per_tick
    out[P_SATURATE] = 1.0 if math.isfinite(controller.max_step_m) else 0.0
    out[P_MAX_STEP], out[P_STEP_S], out[P_ALT_GAIN] = controller.max_step_m, step_s, altitude_gain_per_s
    out[P_ALTITUDE], out[P_AXIS] = limits.altitude_m, limits.max_axis_speed_mps
    out[P_HORIZ], out[P_VERT] = limits.max_horizontal_speed_mps, limits.max_vertical_speed_mps
    out[P_GMIN:P_GMIN + 3], out[P_GMAX:P_GMAX + 3] = limits.geofence_min_m, limits.geofence_max_m
    out[P_SEP] = limits.min_separation_m
    return out


_last_params: tuple[DascParams, SafetyLimits, float, float, FloatArray] | None = None


def cached_params(controller: DascParams, limits: SafetyLimits, step_s: float, altitude_gain_per_s: float
                  ) -> FloatArray:
    """:func:`params_vector`, kept for the last (controller, limits) objects, tick and gain (a service or loop
    calls with the same ones every tick; one entry, read and replaced whole, so threads with different
    parameters each get their own). Do not write to the vector returned."""
    global _last_params
    last = _last_params
    if (last is not None and last[0] is controller and last[1] is limits and last[2] == step_s
            and last[3] == altitude_gain_per_s):
        return last[4]
    prm = params_vector(controller, limits, step_s, altitude_gain_per_s)
    prm.setflags(write=False)
    _last_params = (controller, limits, step_s, altitude_gain_per_s, prm)
    return prm


@lru_cache(maxsize=64)
def rotation_table(n_agents: int) -> FloatArray:
    """(N, 2, 2) ``controller.rotation(2 pi i / N)`` for agent i (read only)."""
    out = np.zeros((n_agents, 2, 2))
    for i in range(n_agents):
        out[i] = rotation(2.0 * math.pi * i / n_agents)
    out.setflags(write=False)
    return out


def control_teams(prm: FloatArray, k: int, phase_rad: FloatArray, rot: FloatArray, positions_m: FloatArray,
                  altitudes_m: FloatArray, s_hat_m: FloatArray) -> tuple[FloatArray, FloatArray, IntArray]:
    """The commands of tick ``k`` for K teams of N agents: positions (K, N, 2) [m], altitudes (K, N) [m, world z],
    estimates (K, 2) [m], each team's formation phase (K,) [rad] (the boost's included), ``rot`` the
    :func:`rotation_table` of N; all C-contiguous float64. Returns velocities (K, N, 3) [m/s, world], yaws
    (K, N) [rad] and the ``L_*`` flags (K, N)."""
    positions_m, altitudes_m, s_hat_m, phase_rad = (_plain(positions_m), _plain(altitudes_m), _plain(s_hat_m),
                                                    _plain(phase_rad))
    k_n, n = positions_m.shape[0], positions_m.shape[1]
    vel = np.empty((k_n, n, 3))
    yaw = np.empty((k_n, n))
    flags = np.empty((k_n, n), dtype=np.int64)
    kernel()(prm, float(k), phase_rad, rot, positions_m, altitudes_m, s_hat_m, vel, yaw, flags)
    return vel, yaw, flags


def _plain(a: FloatArray) -> FloatArray:
    """``a`` as the kernel was compiled for (C-contiguous, writable float64: a read-only or strided array would
    make numba compile another version in the middle of a tick), copied only when it is not."""
    if a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=np.float64, order="C")


# ---------------------------------------------------------------------------------------------------- the kernel
# Plain Python functions, compiled by kernel() (numba resolves the calls between them through this module's
# globals, which kernel() replaces by their compiled dispatchers).

def _clamp(v: float, lim: float) -> float:
    """Python's ``max(-lim, min(lim, v))``."""
    r = v if v < lim else lim
    return r if r > -lim else -lim


def _control_team(prm: FloatArray, k: float, phase: float, rot: FloatArray, x: FloatArray, z: FloatArray,
                  s0: float, s1: float, vel: FloatArray, yaw: FloatArray, flags: IntArray) -> None:
    """One team's commands (the module docstring's steps 1-4) into ``vel`` (N, 3), ``yaw`` (N,), ``flags`` (N,)."""
    n = x.shape[0]
    a = prm[P_OMEGA] * k + phase
    z0, z1 = prm[P_RADIUS] * math.sin(a), prm[P_RADIUS] * math.cos(a)
    alpha, step_s, saturate, m = prm[P_ALPHA], prm[P_STEP_S], prm[P_SATURATE] != 0.0, prm[P_MAX_STEP]
    lim_a, lim_h, lim_v = prm[P_AXIS], prm[P_HORIZ], prm[P_VERT]
    for i in range(n):
        px, py, pz = x[i, 0], x[i, 1], z[i]
        # eq. (10), saturated; eq. (11)
        ux = alpha * ((px - s0) + (rot[i, 0, 0] * z0 + rot[i, 0, 1] * z1))
        uy = alpha * ((py - s1) + (rot[i, 1, 0] * z0 + rot[i, 1, 1] * z1))
        if saturate:
            ux = m if ux > m else (-m if ux < -m else ux)
            uy = m if uy > m else (-m if uy < -m else uy)
        yaw[i] = math.atan2(s1 - py, s0 - px)
        vx, vy = ux / step_s, uy / step_s
        vz = prm[P_ALT_GAIN] * (prm[P_ALTITUDE] - pz)
        # filter_velocity
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)):
            vel[i, 0], vel[i, 1], vel[i, 2] = 0.0, 0.0, 0.0
            flags[i] = L_NON_FINITE
            continue
        f = 0
        cx, cy = _clamp(vx, lim_a), _clamp(vy, lim_a)
        if cx != vx or cy != vy:
            f |= L_AXIS
        vx, vy = cx, cy
        h = math.hypot(vx, vy)
        if h > lim_h:
            kk = lim_h / h
            vx, vy = vx * kk, vy * kk
            f |= L_HORIZONTAL
        cz = _clamp(vz, lim_v)
        if cz != vz:
            f |= L_VERTICAL
        vz = cz
        if math.isfinite(px) and math.isfinite(py) and math.isfinite(pz):
            for ax in range(3):
                lo, hi = prm[P_GMIN + ax], prm[P_GMAX + ax]
                p = px if ax == 0 else (py if ax == 1 else pz)
                w = vx if ax == 0 else (vy if ax == 1 else vz)
                if w > 0 and p + w * step_s > hi:
                    q = (hi - p) / step_s
                    w = q if q > 0.0 else 0.0
                    f |= L_GEOFENCE
                elif w < 0 and p + w * step_s < lo:
                    q = (lo - p) / step_s
                    w = q if q < 0.0 else 0.0
                    f |= L_GEOFENCE
                if ax == 0:
                    vx = w
                elif ax == 1:
                    vy = w
                else:
                    vz = w
        vel[i, 0], vel[i, 1], vel[i, 2] = vx, vy, vz
        flags[i] = f
    # keep_separation: each agent against its neighbours' current positions, its own velocity as it goes
    sep = prm[P_SEP]
    if sep > 0.0 and n > 1:
        for i in range(n):
            pax, pay = x[i, 0], x[i, 1]
            if not (math.isfinite(pax) and math.isfinite(pay)):
                continue
            wx, wy = vel[i, 0], vel[i, 1]
            moved = False
            for b in range(n):
                pbx, pby = x[b, 0], x[b, 1]
                if b == i or not (math.isfinite(pbx) and math.isfinite(pby)):
                    continue
                dx, dy = pbx - pax, pby - pay
                d = math.hypot(dx, dy)
                if d > sep + math.hypot(wx, wy) * step_s + 1e-9:
                    continue  # cannot come within the limit this tick
                if math.hypot((pax + wx * step_s) - pbx, (pay + wy * step_s) - pby) >= sep:
                    continue
                if d == 0:
                    wx, wy = 0.0, 0.0  # on top of each other: nothing is safe but stopping
                    moved = True
                    continue
                ex, ey = dx / d, dy / d
                toward = wx * ex + wy * ey
                if toward > 0:
                    wx, wy = wx - toward * ex, wy - toward * ey
                    moved = True
            vel[i, 0], vel[i, 1] = wx, wy
            if moved:
                flags[i] |= L_SEPARATION


def _control_teams(prm: FloatArray, k: float, phase: FloatArray, rot: FloatArray, x: FloatArray, z: FloatArray,
                   s: FloatArray, vel: FloatArray, yaw: FloatArray, flags: IntArray) -> None:
    """``_control_team`` for every team (row), in order."""
    for j in range(x.shape[0]):
        _control_team(prm, k, phase[j], rot, x[j], z[j], s[j, 0], s[j, 1], vel[j], yaw[j], flags[j])


_JIT = ("_clamp", "_control_team", "_control_teams")
_compiled: Any = None


def kernel() -> Any:
    """The compiled ``_control_teams`` (numba imported and the module's kernel functions compiled, or loaded
    from numba's cache, on the first call; ~0.1 s from the cache, a few seconds cold)."""
    global _compiled
    if _compiled is None:
        jitted = compile_in_place(globals(), _JIT, "control kernel")
        _warm(jitted["_control_teams"])
        _compiled = jitted["_control_teams"]
    return _compiled


def _warm(fn: Any) -> None:
    """Compile (or load) the kernel for the argument types every caller passes: one two-agent team."""
    prm = params_vector(DascParams(), SafetyLimits(), 0.1, 1.0)
    prm.setflags(write=False)  # as cached_params hands it out
    fn(prm, 0.0, np.zeros(1), rotation_table(2), np.zeros((1, 2, 2)), np.zeros((1, 2)), np.zeros((1, 2)),
       np.empty((1, 2, 3)), np.empty((1, 2)), np.empty((1, 2), dtype=np.int64))
