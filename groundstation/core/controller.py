"""Distributed anti-synchronization controller (DASC), eqs. (10)-(12). Pure numpy, no I/O.

Frames and units: positions and displacements are in the ``world`` frame
(x east, y north) in metres; yaw is counter-clockwise from +x in radians.
Time is the integer control tick ``k``; one tick lasts ``dt_s`` seconds.

Eq. (10) for two agents::

    u1(k) = alpha (x1(k) - s_hat(k) + zeta(r, k))
    u2(k) = alpha (x2(k) - s_hat(k) - zeta(r, k))

with ``-1 < alpha < 0`` this drives agent 1 to ``s_hat - zeta`` and agent 2 to
``s_hat + zeta``: the two sit on opposite ends of a rotating diameter. For N
agents, agent i gets the offset ``R(2 pi i / N) zeta(r, k)``, N evenly spaced
points on the circle; N = 2 gives the paper's +zeta / -zeta exactly.

``zeta(r, k) = r [sin(omega k + phase), cos(omega k + phase)]``; the paper's
example has r = 2 m and omega = pi/24 rad per tick.

Eq. (11)'s yaw makes each agent face the estimate:
``phi_i = atan2(s_hat_y - y_i, s_hat_x - x_i)``.

Predictive DASC (ours, ``controller.predictive = true``; off by default): eq. (10) chases where
the target *is*, so under a drift of ``h`` metres per tick the formation's centre settles
``h / |alpha|`` behind it (``|e_s| = 2 |h| / |alpha|``, 0.047 m in the paper's example). With the
estimate's drift velocity ``v_hat`` [m/s] and a prediction horizon ``lambda_s`` (the command
latency plus the agents' response lag, from the instant of the estimate to the instant the
command acts)::

    s_aim   = s_hat + v_hat lambda_s                 (the target where the command acts)
    x_i^p   = x_i + c_i lambda_s                     (agent i there, flying its last command c_i)
    u_i(k)  = alpha (x_i^p - s_aim + R(2 pi i / N) zeta(r, k)) + v_hat dt_s

The last term moves the formation with the target, so a constant drift is tracked with zero
settled error; with no velocity (``v_hat`` None) this is exactly eq. (10). See
docs/architecture.md for both error recursions.

NOTE on eq. (11)'s body-frame displacement: as printed it is not the inverse of
eq. (1) (its two rows are swapped). :func:`world_to_body` implements the true
inverse of eq. (1) (forward, left), tested by round trip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class DascParams:
    """DASC parameters.

    alpha: controller gain per tick (the paper's example: -0.85).
    radius_m: ``r``, the radius of the preset circle [m].
    omega_rad_per_tick: rotation of ``zeta`` per tick [rad/tick] (paper: pi/24).
    phase_rad: phase of ``zeta`` at k = 0 [rad].
    max_step_m: per-axis saturation of the displacement per tick [m/tick]
        (paper: 0.5); ``inf`` disables it.
    excitation_boost_rad_per_tick: extra rotation of the formation per tick while the
        estimator reports the target poorly observed (unexcited, ambiguous, no baseline):
        a turning baseline observes the axis a frozen one misses. 0 disables it.
    predictive: aim at the target's predicted position with the estimate's velocity
        (:func:`predictive_raw`); False (the default) is the paper's eq. (10) exactly.
    command_latency_s: the predictive controller's command latency [s]: from the instant of
        the estimate's ranges to the instant the command starts acting (0 in lockstep).
    response_lag_s: the agents' first-order velocity response time [s] the predictive
        controller assumes (the mean delay of a first-order response).
    lag_from_velocity: predictive only: predict agent i as ``x_i + command_latency_s c_i +
        response_lag_s v_i`` with ``v_i`` its measured velocity (the exact Smith predictor of a
        first-order lag behind a latency below one tick, see :func:`predictive_raw`) instead of
        ``x_i + (command_latency_s + response_lag_s) c_i``; False (the default) changes nothing.
    """

    alpha: float = -0.85
    radius_m: float = 2.0
    omega_rad_per_tick: float = math.pi / 24.0
    phase_rad: float = 0.0
    max_step_m: float = 0.5
    excitation_boost_rad_per_tick: float = math.pi / 24.0
    predictive: bool = False
    command_latency_s: float = 0.0
    response_lag_s: float = 0.0
    lag_from_velocity: bool = False

    @property
    def horizon_s(self) -> float:
        """The predictive controller's horizon [s]: from the estimate to the instant the command acts."""
        return self.command_latency_s + self.response_lag_s


def zeta(k: int | float, params: DascParams) -> FloatArray:
    """The preset rotating offset ``zeta(r, k)`` [m, world xy]."""
    a = params.omega_rad_per_tick * k + params.phase_rad
    return params.radius_m * np.array([math.sin(a), math.cos(a)])


def rotation(angle_rad: float) -> FloatArray:
    """2x2 counter-clockwise rotation matrix (exact at multiples of pi/2, so N = 2 gives exactly -zeta)."""
    quarter = angle_rad / (math.pi / 2)
    if abs(quarter - round(quarter)) < 1e-12:
        c, s = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[round(quarter) % 4]
    else:
        c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


def formation_offsets(k: int | float, n_agents: int, params: DascParams) -> FloatArray:
    """(N, 2) offsets: agent i gets ``R(2 pi i / N) zeta(k)``; for N = 2, +zeta and -zeta."""
    if n_agents < 1:
        return np.zeros((0, 2))
    z = zeta(k, params)
    return np.array([rotation(2.0 * math.pi * i / n_agents) @ z for i in range(n_agents)])


def facing_yaw(positions_m: FloatArray, s_hat_m: FloatArray) -> FloatArray:
    """Eq. (11): yaw [rad] that makes each agent face the estimate, shape (N,)."""
    d = np.asarray(s_hat_m, dtype=float).reshape(1, 2) - np.asarray(positions_m, dtype=float).reshape(-1, 2)
    return np.arctan2(d[:, 1], d[:, 0])


def dasc_raw(k: int | float, positions_m: FloatArray, s_hat_m: FloatArray, params: DascParams) -> FloatArray:
    """Eq. (10) generalised to N agents, before saturation: (N, 2) displacement [m/tick]."""
    x = np.asarray(positions_m, dtype=float).reshape(-1, 2)
    offsets = formation_offsets(k, x.shape[0], params)
    return params.alpha * (x - np.asarray(s_hat_m, dtype=float).reshape(1, 2) + offsets)


def predictive_raw(k: int | float, positions_m: FloatArray, s_hat_m: FloatArray, velocity_mps: FloatArray,
                   params: DascParams, dt_s: float,
                   agent_velocity_mps: FloatArray | None = None,
                   measured_velocity_mps: FloatArray | None = None) -> tuple[FloatArray, FloatArray]:
    """The predictive DASC before saturation: (N, 2) displacement [m/tick] and the aim point [m].

    velocity_mps: the target's estimated velocity [m/s, world xy]. agent_velocity_mps: (N, 2) each
    agent's last commanded velocity [m/s] (None: the agents are taken to be where they are at the
    instant the command acts). ``dt_s``: one tick [s]. See the module docstring.

    measured_velocity_mps: (N, 2) each agent's measured velocity [m/s, world xy]; used only with
    ``params.lag_from_velocity``: agent i is then predicted as ``x_i + L c_i + tau v_i`` (L =
    ``command_latency_s``, tau = ``response_lag_s``, c_i its last command, v_i its measured velocity).
    For a first-order lag ``tau v' = c - v`` behind a latency ``L < dt_s`` this is exact:
    ``d(x + tau v)/dt = c`` (the command in force), so over one tick ``x + tau v`` moves by
    ``L c(k-1) + (dt - L) c(k)`` and the prediction by ``dt c(k)``: the latency- and lag-free plant
    ``x^p(k+1) = x^p(k) + u(k)`` for any tau (a horizon of a whole tick or more included).
    """
    x = np.asarray(positions_m, dtype=float).reshape(-1, 2)
    v = np.asarray(velocity_mps, dtype=float).reshape(1, 2)
    lam = params.horizon_s
    aim = np.asarray(s_hat_m, dtype=float).reshape(1, 2) + v * lam
    if params.lag_from_velocity and measured_velocity_mps is not None:
        c = np.zeros_like(x) if agent_velocity_mps is None else \
            np.asarray(agent_velocity_mps, dtype=float).reshape(-1, 2)
        meas = np.asarray(measured_velocity_mps, dtype=float).reshape(-1, 2)
        x = x + c * params.command_latency_s + meas * params.response_lag_s
    elif agent_velocity_mps is not None and lam > 0.0:
        x = x + np.asarray(agent_velocity_mps, dtype=float).reshape(-1, 2) * lam
    offsets = formation_offsets(k, x.shape[0], params)
    return params.alpha * (x - aim + offsets) + v * dt_s, aim.reshape(2)


def saturate(displacement_m: FloatArray, max_step_m: float) -> FloatArray:
    """Per-axis clamp to ``[-max_step_m, max_step_m]`` (the paper's example)."""
    if not math.isfinite(max_step_m):
        return np.asarray(displacement_m, dtype=float)
    return np.clip(displacement_m, -max_step_m, max_step_m)


def dasc_step(
    k: int | float, positions_m: FloatArray, s_hat_m: FloatArray, params: DascParams,
    velocity_mps: FloatArray | None = None, dt_s: float | None = None,
    agent_velocity_mps: FloatArray | None = None, measured_velocity_mps: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Saturated displacement (N, 2) [m/tick] and facing yaw (N,) [rad] for tick ``k``.

    Eq. (10) unless ``params.predictive`` and a finite ``velocity_mps`` [m/s] and ``dt_s`` [s] are
    given: then :func:`predictive_raw`, each agent facing the aim point.
    """
    if params.predictive and velocity_mps is not None and dt_s is not None and bool(
            np.all(np.isfinite(velocity_mps))):
        raw, aim = predictive_raw(k, positions_m, s_hat_m, velocity_mps, params, dt_s, agent_velocity_mps,
                                  measured_velocity_mps)
        return saturate(raw, params.max_step_m), facing_yaw(positions_m, aim)
    u = saturate(dasc_raw(k, positions_m, s_hat_m, params), params.max_step_m)
    return u, facing_yaw(positions_m, s_hat_m)


def displacement_to_velocity(displacement_m: FloatArray, dt_s: float) -> FloatArray:
    """Displacement per tick [m] to the velocity command [m/s] that realises it over ``dt_s``."""
    if dt_s <= 0.0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")
    return np.asarray(displacement_m, dtype=float) / dt_s


def velocity_to_displacement(velocity_mps: FloatArray, dt_s: float) -> FloatArray:
    """Inverse of :func:`displacement_to_velocity`."""
    return np.asarray(velocity_mps, dtype=float) * dt_s


def as_error(positions_m: FloatArray, target_m: FloatArray) -> FloatArray:
    """Anti-synchronization error [m, world xy].

    Paper: ``e_s = (x1 - s) + (x2 - s)``. For N agents we use ``(2/N) sum_i (x_i - s)``,
    twice the offset of the formation's centroid from the target, which equals the
    paper's definition for N = 2 and keeps the same scale for any N.
    """
    x = np.asarray(positions_m, dtype=float).reshape(-1, 2)
    if x.shape[0] == 0:
        return np.zeros(2)
    return (2.0 / x.shape[0]) * np.sum(x - np.asarray(target_m, dtype=float).reshape(1, 2), axis=0)


def world_to_body(vx_mps: float, vy_mps: float, yaw_rad: float) -> tuple[float, float]:
    """World-frame horizontal velocity to body (forward, left) [m/s]: the inverse of eq. (1)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return c * vx_mps + s * vy_mps, -s * vx_mps + c * vy_mps


def body_to_world(forward_mps: float, left_mps: float, yaw_rad: float) -> tuple[float, float]:
    """Body (forward, left) to world (x east, y north): eq. (1)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return c * forward_mps - s * left_mps, s * forward_mps + c * left_mps
