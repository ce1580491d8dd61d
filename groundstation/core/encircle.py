"""One team's step from an estimate to velocity commands. Pure: time, state and parameters are arguments.

The service (over the bus) and the offline loop (benchmarks, no bus) both call
:func:`team_commands`, so the two cannot drift apart: estimate health -> excitation
boost -> DASC (eq. 10, N evenly spaced offsets) -> displacement per tick to velocity
-> altitude hold -> the central safety filter.

Two paths, chosen per call: parameters in the subset :func:`groundstation.core.control_kernel.supports`
accepts (eq. 10, no acceleration limit, no polygon geofence, one set of limits for the team's agents)
run the compiled kernel that :func:`groundstation.core.batch_control.batch_team_commands` runs too (so
per team and batched agree to the last bit by construction); the rest (the predictive DASC, the
acceleration limit, the polygon geofence, per-agent limits) the numpy path below.

Frames and units: positions [m] and velocities [m/s] in the ``world`` frame (x east,
y north, z up); yaw [rad, counter-clockwise from +x]; ``step_s`` is one controller tick [s].
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from groundstation.core import control_kernel
from groundstation.core.controller import DascParams, dasc_step, displacement_to_velocity
from groundstation.core.estimator import EstimateHealth, PaperTpe, TpeParams
from groundstation.core.safety import FilteredCommand, SafetyLimits, filter_velocity
from groundstation.core.swarm_safety import keep_separation, limit_acceleration, polygon_fence
from groundstation.core.window_estimator import WindowEstimator, WindowParams

ALTITUDE_GAIN_PER_S = 1.0
"""Proportional gain of the altitude hold [1/s]: vz = gain * (altitude_m - z)."""

POORLY_OBSERVED = frozenset({EstimateHealth.UNEXCITED, EstimateHealth.AMBIGUOUS, EstimateHealth.NO_BASELINE})
"""Estimate health values for which the formation turns faster (the excitation boost)."""

ESTIMATORS = ("paper", "window")


def make_estimator(kind: str, tpe: TpeParams, window: WindowParams,
                   initial_estimate_m: tuple[float, float]) -> PaperTpe | WindowEstimator:
    """The estimator ``kind`` names (``window`` or ``paper``) for one target, starting at ``initial_estimate_m``."""
    if kind == "window":
        return WindowEstimator(window, initial_estimate_m, tpe=tpe)
    if kind == "paper":
        return PaperTpe(tpe, initial_estimate_m)
    raise ValueError(f"unknown estimator kind {kind!r} (one of {list(ESTIMATORS)})")


@dataclass
class BoostState:
    """A team's excitation boost: extra formation phase accumulated while poorly observed [rad]."""

    extra_phase_rad: float = 0.0
    boosting: bool = False

    def __post_init__(self) -> None:
        # a team's controller state is built with the team: load the controller's compiled kernel now (once per
        # process; numba compiles it on a machine's first run), not in the first tick that needs it
        control_kernel.kernel()


@dataclass(frozen=True)
class TeamCommands:
    """Filtered velocity commands of a team (one per agent, in order) and their facing yaw [rad].

    ``boost_changed``: None, or the new boosting state when it changed at this step (for an event).
    """

    commands: list[FilteredCommand]
    yaw_rad: NDArray[np.float64]
    boost_changed: bool | None


def team_commands(k: int, positions_m: NDArray[np.float64], altitudes_m: list[float], s_hat_m: NDArray[np.float64],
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
    lim = _team_limits(limits)
    x = np.asarray(positions_m, dtype=np.float64)
    n = len(altitudes_m)
    if lim is not None and n > 0 and x.shape == (n, 2) and control_kernel.supports(controller, lim, step_s):
        return _kernel_commands(k, x, altitudes_m, s_hat_m, health, boost, controller, lim, step_s)
    return _numpy_commands(k, positions_m, altitudes_m, s_hat_m, health, boost, controller, limits, step_s,
                           previous_mps, velocity_mps, measured_mps)


def _team_limits(limits: SafetyLimits | list[SafetyLimits]) -> SafetyLimits | None:
    """The one set of limits every agent of the team has (a list of equal ones included), or None."""
    if not isinstance(limits, list):
        return limits
    if not limits:
        return None
    first = limits[0]
    for lim in limits:
        if lim is not first and lim != first:
            return None
    return first


def boost_phase(health: EstimateHealth, boost: BoostState, controller: DascParams) -> tuple[float, bool | None]:
    """The excitation boost's step (``boost`` updated in place): the formation's phase [rad] for this tick and the
    boost change (None, or the new boosting state). Every path steps it here: the kernel's, the numpy one and
    ``batch_team_commands``."""
    poor = health in POORLY_OBSERVED
    rate = controller.excitation_boost_rad_per_tick
    if poor:
        boost.extra_phase_rad += rate
    changed: bool | None = None
    if poor != boost.boosting and rate > 0:
        boost.boosting = poor
        changed = poor
    extra = boost.extra_phase_rad
    return (controller.phase_rad if extra == 0.0 else controller.phase_rad + extra), changed


def _kernel_commands(k: int, x: NDArray[np.float64], altitudes_m: list[float], s_hat_m: NDArray[np.float64],
                     health: EstimateHealth, boost: BoostState, controller: DascParams, limits: SafetyLimits,
                     step_s: float) -> TeamCommands:
    """:func:`team_commands` through the compiled kernel (its parameters are in the kernel's subset)."""
    phase, changed = boost_phase(health, boost, controller)
    n = x.shape[0]
    prm = control_kernel.cached_params(controller, limits, step_s, ALTITUDE_GAIN_PER_S)
    vel, yaw, flags = control_kernel.control_teams(
        prm, k, np.array([phase]), control_kernel.rotation_table(n), np.ascontiguousarray(x).reshape(1, n, 2),
        np.array(altitudes_m, dtype=np.float64).reshape(1, n),
        np.array(s_hat_m, dtype=np.float64).reshape(1, 2))
    names = control_kernel.LIMITED
    cmds = [FilteredCommand(v[0], v[1], v[2], names[f])
            for v, f in zip(vel[0].tolist(), flags[0].tolist(), strict=True)]
    return TeamCommands(cmds, yaw[0], changed)


def _numpy_commands(k: int, positions_m: NDArray[np.float64], altitudes_m: list[float], s_hat_m: NDArray[np.float64],
                    health: EstimateHealth, boost: BoostState, controller: DascParams,
                    limits: SafetyLimits | list[SafetyLimits], step_s: float,
                    previous_mps: list[tuple[float, float, float] | None] | None = None,
                    velocity_mps: NDArray[np.float64] | None = None,
                    measured_mps: list[tuple[float, float] | None] | None = None) -> TeamCommands:
    """:func:`team_commands` in numpy, every feature (the path for what the compiled kernel does not do)."""
    phase, changed = boost_phase(health, boost, controller)
    params = controller if boost.extra_phase_rad == 0.0 else dataclasses.replace(controller, phase_rad=phase)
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
    return TeamCommands(_swarm_rules(out, positions_m, per_agent, step_s), yaw, changed)


def _swarm_rules(cmds: list[FilteredCommand], positions_m: NDArray[np.float64], limits: list[SafetyLimits],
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
