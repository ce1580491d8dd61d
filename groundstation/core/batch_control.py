"""Many teams' :func:`groundstation.core.encircle.team_commands` in one call. Pure, no I/O.

:func:`batch_team_commands` computes, for K teams of N agents each, what ``team_commands`` computes
team by team: excitation boost, the DASC of eq. (10) (N evenly spaced offsets), displacement per tick
to velocity, altitude hold, the central safety filter (:func:`groundstation.core.safety.filter_velocity`:
non-finite hold, axis and horizontal speed clamps, vertical clamp, the box geofence) and the minimum
separation within each team (:func:`groundstation.core.swarm_safety.keep_separation`). Both run the
same compiled kernel (:mod:`groundstation.core.control_kernel`: a compiled loop over the teams of the
per-team kernel ``team_commands`` calls for one team), so the results are the per-team ones **to the
last bit** by construction (``tests/unit/test_batch_control.py``); the boost is stepped by the same
:func:`groundstation.core.encircle.boost_phase`.

What it does not do (:func:`supports` says False; the caller steps those teams with ``team_commands``):
the predictive DASC, the acceleration limit (``max_accel_mps2 > 0``) and the polygon geofence. All
agents share one :class:`~groundstation.core.safety.SafetyLimits` (per-agent limits: per team). It
returns the velocities and yaws, not ``FilteredCommand.limited`` (which the service does not publish).

Frames and units: world xy(z) [m], velocities [m/s], yaw [rad, counter-clockwise from +x]; ``step_s``
is one controller tick [s].
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from groundstation.core import control_kernel
from groundstation.core.controller import DascParams
from groundstation.core.encircle import ALTITUDE_GAIN_PER_S, BoostState, boost_phase
from groundstation.core.estimator import EstimateHealth
from groundstation.core.safety import SafetyLimits

FloatArray = NDArray[np.float64]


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
    return control_kernel.supports(controller, limits, step_s)


def batch_team_commands(k: int, positions_m: FloatArray, altitudes_m: FloatArray, s_hat_m: FloatArray,
                        health: Sequence[EstimateHealth], boosts: Sequence[BoostState], controller: DascParams,
                        limits: SafetyLimits, step_s: float) -> BatchCommands:
    """``team_commands(k, positions_m[j], altitudes_m[j], s_hat_m[j], health[j], boosts[j], controller, limits,
    step_s)`` for every team j: positions (K, N, 2) [m], altitudes (K, N) [m, world z], estimates (K, 2) [m].
    Updates ``boosts`` in place. Raises ValueError for what it does not do (:func:`supports`)."""
    if not supports(controller, limits, step_s):
        raise ValueError("batch_team_commands: the predictive DASC, max_accel_mps2 > 0, a polygon geofence or "
                         "step_s <= 0 need team_commands (team by team)")
    x = np.ascontiguousarray(positions_m, dtype=np.float64)
    z_alt = np.ascontiguousarray(altitudes_m, dtype=np.float64)
    s_hat = np.ascontiguousarray(s_hat_m, dtype=np.float64)
    k_n = len(boosts)
    if x.ndim != 3 or x.shape[0] != k_n or x.shape[2] != 2:
        raise ValueError(f"positions_m has shape {x.shape}, expected ({k_n}, N, 2) (teams, agents, xy)")
    n = x.shape[1]
    if z_alt.shape != (k_n, n) or s_hat.shape != (k_n, 2) or len(health) != k_n:
        raise ValueError(f"altitudes_m {z_alt.shape}, s_hat_m {s_hat.shape}, health ({len(health)}) do not match "
                         f"{k_n} teams of {n} agents")
    phase = np.empty(k_n)
    changed: list[bool | None] = []
    for j, (h, b) in enumerate(zip(health, boosts, strict=True)):
        phase[j], ch = boost_phase(h, b, controller)
        changed.append(ch)
    prm = control_kernel.cached_params(controller, limits, step_s, ALTITUDE_GAIN_PER_S)
    vel, yaw, _ = control_kernel.control_teams(prm, k, phase, control_kernel.rotation_table(n), x, z_alt, s_hat)
    return BatchCommands(vel, yaw, changed)
