"""The controller's numpy arithmetic before the compiled kernel (``groundstation/core/control_kernel.py``),
kept verbatim as the test oracle: ``numpy_team_commands`` is ``encircle.team_commands`` and
``numpy_batch_team_commands`` is ``batch_control.batch_team_commands`` as they were (commit 09c040f), so
``test_control_kernel.py`` can bound how far the kernel's arithmetic is from theirs."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from groundstation.core.batch_window import hypot
from groundstation.core.controller import DascParams, dasc_step, displacement_to_velocity, rotation
from groundstation.core.encircle import ALTITUDE_GAIN_PER_S, POORLY_OBSERVED, BoostState, TeamCommands
from groundstation.core.estimator import EstimateHealth
from groundstation.core.safety import FilteredCommand, SafetyLimits, filter_velocity
from groundstation.core.swarm_safety import keep_separation, limit_acceleration, polygon_fence

FloatArray = NDArray[np.float64]


def numpy_team_commands(k: int, positions_m: NDArray[np.float64], altitudes_m: list[float],
                        s_hat_m: NDArray[np.float64],
                        health: EstimateHealth, boost: BoostState, controller: DascParams,
                        limits: SafetyLimits | list[SafetyLimits], step_s: float,
                        previous_mps: list[tuple[float, float, float] | None] | None = None,
                        velocity_mps: NDArray[np.float64] | None = None,
                        measured_mps: list[tuple[float, float] | None] | None = None) -> TeamCommands:
    """Commands of tick ``k`` for a team at ``positions_m`` (N, 2) [m] and ``altitudes_m`` (N) [m, world z].

    limits: the central limits, or one per agent (per-agent ``limits`` tighten the central ones).
    previous_mps: each agent's last commanded velocity [m/s, world] (for ``max_accel_mps2``, and the
        predictive controller's agent prediction; None: at rest).
    measured_mps: each agent's measured velocity [m/s, world xy] (its odometry's), used only with
        ``controller.predictive`` and ``controller.lag_from_velocity``; an agent without one is taken
        to fly its last command.
    velocity_mps: the estimate's target velocity [m/s, world xy] (``Estimate.velocity_mps``); used only
        with ``controller.predictive`` (None, or eq. (10): ignored).
    Order: acceleration limit, then :func:`filter_velocity` (speeds, box geofence), then minimum
    separation within the team and the polygon geofence (``groundstation/core/swarm_safety.py``).
    Updates ``boost`` in place.
    """
    poor = health in POORLY_OBSERVED
    if poor:
        boost.extra_phase_rad += controller.excitation_boost_rad_per_tick
    changed: bool | None = None
    if poor != boost.boosting and controller.excitation_boost_rad_per_tick > 0:
        boost.boosting = poor
        changed = poor
    params = controller if boost.extra_phase_rad == 0.0 else dataclasses.replace(
        controller, phase_rad=controller.phase_rad + boost.extra_phase_rad)
    if controller.predictive and velocity_mps is not None:
        agent_v = None if previous_mps is None else np.array(
            [(0.0, 0.0) if p is None else (p[0], p[1]) for p in previous_mps], dtype=float).reshape(-1, 2)
        measured = None
        if controller.lag_from_velocity and measured_mps is not None:
            fallback = agent_v if agent_v is not None else np.zeros((len(measured_mps), 2))
            measured = np.array([fallback[i] if m is None else m for i, m in enumerate(measured_mps)],
                                dtype=float).reshape(-1, 2)
        u, yaw = dasc_step(k, positions_m, s_hat_m, params, velocity_mps, step_s, agent_v, measured)
    else:
        u, yaw = dasc_step(k, positions_m, s_hat_m, params)
    v = displacement_to_velocity(u, step_s)
    out = []
    per_agent = limits if isinstance(limits, list) else [limits] * len(altitudes_m)
    for i, (z, lim) in enumerate(zip(altitudes_m, per_agent, strict=True)):
        vz = ALTITUDE_GAIN_PER_S * (lim.altitude_m - z)
        want = (float(v[i, 0]), float(v[i, 1]), vz)
        accel = False
        if lim.max_accel_mps2 > 0 and previous_mps is not None and previous_mps[i] is not None:
            want, accel = limit_acceleration(want, previous_mps[i], step_s, lim.max_accel_mps2)
        fc = filter_velocity(want, (float(positions_m[i, 0]), float(positions_m[i, 1]), z), step_s, lim)
        out.append(dataclasses.replace(fc, limited=("acceleration", *fc.limited)) if accel else fc)
    return TeamCommands(_numpy_swarm_rules(out, positions_m, per_agent, step_s), yaw, changed)


def _numpy_swarm_rules(cmds: list[FilteredCommand], positions_m: NDArray[np.float64], limits: list[SafetyLimits],
                 step_s: float) -> list[FilteredCommand]:
    """Minimum separation within the team, then the polygon geofence (each only reduces a command)."""
    n = len(cmds)
    sep = max((lim.min_separation_m for lim in limits), default=0.0)
    if sep > 0 and n > 1:
        pos = {str(i): (float(positions_m[i, 0]), float(positions_m[i, 1])) for i in range(n)}
        vel = {str(i): (c.vx_mps, c.vy_mps) for i, c in enumerate(cmds)}
        new, moved = keep_separation(pos, vel, step_s, sep)
        for key in moved:
            i = int(key)
            c = cmds[i]
            cmds[i] = dataclasses.replace(c, vx_mps=new[key][0], vy_mps=new[key][1],
                                          limited=(*c.limited, "separation"))
    for i, (c, lim) in enumerate(zip(cmds, limits, strict=True)):
        if lim.geofence_polygon_m:
            (vx, vy), cut = polygon_fence(lim.geofence_polygon_m, (float(positions_m[i, 0]), float(positions_m[i, 1])),
                                          (c.vx_mps, c.vy_mps), step_s)
            if cut:
                cmds[i] = dataclasses.replace(c, vx_mps=vx, vy_mps=vy, limited=(*c.limited, "geofence_polygon"))
    return cmds


@dataclass(frozen=True)
class BatchCommands:
    """K teams' filtered commands: velocity_mps (K, N, 3) [m/s, world], yaw_rad (K, N) [rad], and per team
    the boost change of this step (None, or the new boosting state: as ``TeamCommands.boost_changed``)."""

    velocity_mps: FloatArray
    yaw_rad: FloatArray
    boost_changed: list[bool | None]


def supports(controller: DascParams, limits: SafetyLimits, step_s: float) -> bool:
    """Whether :func:`batch_team_commands` computes what ``team_commands`` does with these parameters
    (not the predictive DASC, no acceleration limit, no polygon geofence, a positive tick)."""
    return (not controller.predictive and limits.max_accel_mps2 <= 0 and not limits.geofence_polygon_m
            and step_s > 0)


def _py_min(a: FloatArray | float, b: FloatArray) -> FloatArray:
    """Python's ``min(a, b)`` elementwise: ``b`` when ``b < a``, else ``a``."""
    return np.where(b < a, b, a)


def _py_max(a: FloatArray | float, b: FloatArray) -> FloatArray:
    """Python's ``max(a, b)`` elementwise: ``b`` when ``b > a``, else ``a``."""
    return np.where(b > a, b, a)


def numpy_batch_team_commands(k: int, positions_m: FloatArray, altitudes_m: FloatArray, s_hat_m: FloatArray,
                        health: Sequence[EstimateHealth], boosts: Sequence[BoostState], controller: DascParams,
                        limits: SafetyLimits, step_s: float) -> BatchCommands:
    """``team_commands(k, positions_m[j], altitudes_m[j], s_hat_m[j], health[j], boosts[j], controller, limits,
    step_s)`` for every team j: positions (K, N, 2) [m], altitudes (K, N) [m, world z], estimates (K, 2) [m].
    Updates ``boosts`` in place. Raises ValueError for what it does not do (:func:`supports`)."""
    if not supports(controller, limits, step_s):
        raise ValueError("batch_team_commands: the predictive DASC, max_accel_mps2 > 0, a polygon geofence or "
                         "step_s <= 0 need team_commands (team by team)")
    x = np.asarray(positions_m, dtype=float)
    z_alt = np.asarray(altitudes_m, dtype=float)
    s_hat = np.asarray(s_hat_m, dtype=float)
    k_n = len(boosts)
    if x.ndim != 3 or x.shape[0] != k_n or x.shape[2] != 2:
        raise ValueError(f"positions_m has shape {x.shape}, expected ({k_n}, N, 2) (teams, agents, xy)")
    n = x.shape[1]
    if z_alt.shape != (k_n, n) or s_hat.shape != (k_n, 2) or len(health) != k_n:
        raise ValueError(f"altitudes_m {z_alt.shape}, s_hat_m {s_hat.shape}, health ({len(health)}) do not match "
                         f"{k_n} teams of {n} agents")
    # --- the excitation boost, and each team's zeta(r, k) with its own phase (math.sin/cos, as zeta())
    z = np.empty((k_n, 2))
    changed: list[bool | None] = []
    boost_rate = controller.excitation_boost_rad_per_tick
    for j, (h, b) in enumerate(zip(health, boosts, strict=True)):
        poor = h in POORLY_OBSERVED
        if poor:
            b.extra_phase_rad += boost_rate
        ch: bool | None = None
        if poor != b.boosting and boost_rate > 0:
            b.boosting = poor
            ch = poor
        changed.append(ch)
        phase = controller.phase_rad if b.extra_phase_rad == 0.0 else controller.phase_rad + b.extra_phase_rad
        a = controller.omega_rad_per_tick * k + phase
        z[j, 0], z[j, 1] = controller.radius_m * math.sin(a), controller.radius_m * math.cos(a)
    # --- eq. (10): alpha (x_i - s_hat + R(2 pi i / N) zeta), saturated; eq. (11) yaw
    offsets = np.empty((k_n, n, 2))
    for i in range(n):  # the stacked matmul of formation_offsets' rotation(...) @ z (the same kernel)
        offsets[:, i] = np.matmul(rotation(2.0 * math.pi * i / n)[None], z[:, :, None])[:, :, 0]
    u = controller.alpha * (x - s_hat[:, None, :] + offsets)
    if math.isfinite(controller.max_step_m):
        u = np.clip(u, -controller.max_step_m, controller.max_step_m)
    d = s_hat[:, None, :] - x
    yaw = np.arctan2(d[:, :, 1], d[:, :, 0])
    v = u / step_s
    vx, vy = v[:, :, 0], v[:, :, 1]
    vz = ALTITUDE_GAIN_PER_S * (limits.altitude_m - z_alt)
    # --- filter_velocity, elementwise
    finite = np.isfinite(vx) & np.isfinite(vy) & np.isfinite(vz)
    a_lim = limits.max_axis_speed_mps
    vx = _py_max(-a_lim, _py_min(a_lim, vx))
    vy = _py_max(-a_lim, _py_min(a_lim, vy))
    with np.errstate(all="ignore"):
        hh = hypot(vx, vy)
        over = hh > limits.max_horizontal_speed_mps
        kk = limits.max_horizontal_speed_mps / hh
        vx = np.where(over, vx * kk, vx)
        vy = np.where(over, vy * kk, vy)
        vz = _py_max(-limits.max_vertical_speed_mps, _py_min(limits.max_vertical_speed_mps, vz))
        p_all = (x[:, :, 0], x[:, :, 1], z_alt)
        inside = np.isfinite(p_all[0]) & np.isfinite(p_all[1]) & np.isfinite(p_all[2])
        out = [vx, vy, vz]
        for ax in range(3):
            lo, hi, p = limits.geofence_min_m[ax], limits.geofence_max_m[ax], p_all[ax]
            w = out[ax]
            up = inside & (w > 0) & (p + w * step_s > hi)
            down = inside & ~up & (w < 0) & (p + w * step_s < lo)
            w = np.where(up, _py_max(0.0, (hi - p) / step_s), w)
            out[ax] = np.where(down, _py_min(0.0, (lo - p) / step_s), w)
    vx, vy, vz = (np.where(finite, c, 0.0) for c in out)
    # --- keep_separation within each team (agent a against its neighbours b, in order, as per team)
    sep = limits.min_separation_m
    if sep > 0 and n > 1:
        px, py = x[:, :, 0], x[:, :, 1]
        pos_ok = np.isfinite(px) & np.isfinite(py)
        new_vx, new_vy = vx.copy(), vy.copy()
        with np.errstate(all="ignore"):
            for a in range(n):
                wx, wy = vx[:, a].copy(), vy[:, a].copy()
                for b in range(n):
                    if b == a:
                        continue
                    act = pos_ok[:, a] & pos_ok[:, b]
                    dx, dy = px[:, b] - px[:, a], py[:, b] - py[:, a]
                    dd = hypot(dx, dy)
                    near = ~(dd > sep + hypot(wx, wy) * step_s + 1e-9)
                    end_x, end_y = px[:, a] + wx * step_s, py[:, a] + wy * step_s
                    closer = ~(hypot(end_x - px[:, b], end_y - py[:, b]) >= sep)
                    hit = act & near & closer
                    on_top = hit & (dd == 0)
                    ux, uy = dx / dd, dy / dd
                    toward = wx * ux + wy * uy
                    push = hit & ~on_top & (toward > 0)
                    wx = np.where(on_top, 0.0, np.where(push, wx - toward * ux, wx))
                    wy = np.where(on_top, 0.0, np.where(push, wy - toward * uy, wy))
                new_vx[:, a], new_vy[:, a] = wx, wy
        vx, vy = new_vx, new_vy
    return BatchCommands(np.stack([vx, vy, vz], axis=2), yaw, changed)
