"""Target position estimator (TPE) of the paper, eqs. (5)-(8). Pure numpy, no I/O.

Frames and units: every position is in the swarm's common ``world`` frame,
horizontal plane only (x east, y north), in metres. Ranges are in metres.

The paper's measurement: for two agents at ``x1``, ``x2`` with ranges ``d1``,
``d2`` to the target ``s``,

    varpi = (x1 - x2)^T s = -1/2 (d1^2 - d2^2 - |x1|^2 + |x2|^2)        (5)

is linear in ``s``. A recursive least-squares filter with exponential
forgetting factor ``gamma1`` and new-information factor ``gamma2`` tracks it:

    eta^-1(k) = gamma1 eta^-1(k-1) + (1/gamma2) p(k) p(k)^T              (8)
    K(k)      = eta(k-1) p(k) / (gamma1 gamma2 + p(k)^T eta(k-1) p(k))   (7)
    s_hat(k)  = s_hat(k-1) + K(k) (varpi(k) - p(k)^T s_hat(k-1))         (6)

NOTE on eq. (7): the paper prints ``p^T(k) eta(k) p(k)`` in the denominator;
that is an index typo. The standard RLS gain, which is what eq. (8) and the
matrix inversion lemma give, uses ``eta(k-1)`` as written above. Equivalently
``K(k) = eta(k) p(k) / gamma2``. We implement that standard form.

We keep the information matrix ``Lambda = eta^-1`` rather than ``eta``: in a
direction the baseline does not excite, ``eta`` grows as ``gamma1^-k`` and
overflows within a few hundred ticks, while ``Lambda`` only decays toward 0,
which is harmless. The gain is ``K = Lambda(k)^-1 p / gamma2``, solved only on
the excited subspace, so the estimate never becomes NaN.

N >= 2 agents: every pair (i, j) of agents with a valid range gives one
measurement ``varpi_ij = (x_i - x_j)^T s``. The pairs of one tick are stacked
into one batch update (information ``sum p p^T / gamma2``, one forgetting
step), which for N = 2 is exactly the paper's recursion.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

MAX_REGRESSOR_M2 = 1e100
"""Pairs whose baseline squared exceeds this (1e50 m) are garbage and skipped (overflow guard)."""


class EstimateHealth(enum.StrEnum):
    """How well the target is observed after an update."""

    OK = "ok"
    """The information matrix is well conditioned: both axes are observed."""
    UNEXCITED = "unexcited"
    """The baseline has not rotated: one axis of the target is (nearly) unobserved."""
    NO_BASELINE = "no_baseline"
    """The agents with valid ranges coincide (or fewer than two): no information this tick."""
    NO_DATA = "no_data"
    """No information at all has been gathered yet (or it has all been forgotten)."""
    AMBIGUOUS = "ambiguous"
    """Two mirror-image positions fit the ranges equally (right after a jump): the estimate is
    their midpoint on the baseline until the agents' motion tells them apart."""


@dataclass(frozen=True)
class TpeParams:
    """Parameters of the paper's RLS estimator.

    gamma1: exponential forgetting factor in (0, 1].
    gamma2: new-information factor in (0, 1]; a measurement is weighted ``1/gamma2``.
    initial_information: initial ``eta^-1(0)`` [1/m^2-ish, units of p p^T], a 2x2
        symmetric positive semi-definite matrix (a scalar means that times identity).
    excitation_threshold_m2: the smallest eigenvalue of the information matrix
        below which the estimate is flagged ``UNEXCITED`` [m^2].
    min_baseline_m: pairs of agents closer than this carry no information [m].
    """

    gamma1: float = 0.3
    gamma2: float = 0.9
    initial_information: float | tuple[tuple[float, float], tuple[float, float]] = 1.0
    excitation_threshold_m2: float = 1e-2
    min_baseline_m: float = 1e-3

    def information0(self) -> FloatArray:
        """The initial information matrix as a 2x2 array."""
        if isinstance(self.initial_information, (int, float)):
            return float(self.initial_information) * np.eye(2)
        return np.array(self.initial_information, dtype=float).reshape(2, 2)


@dataclass(frozen=True)
class TpeState:
    """Estimator state: estimate ``s_hat`` [m, world xy] and information ``eta^-1``."""

    s_hat_m: FloatArray
    information: FloatArray
    updates: int = 0

    @staticmethod
    def initial(params: TpeParams, s_hat0_m: tuple[float, float] | FloatArray = (0.0, 0.0)) -> TpeState:
        """The paper's initial state: ``s_hat(0)`` and ``eta^-1(0)``."""
        return TpeState(np.array(s_hat0_m, dtype=float).reshape(2), params.information0())


@dataclass(frozen=True)
class Estimate:
    """One estimator output.

    position_m: estimated target position [m, world xy].
    covariance: ``eta = (eta^-1)^+`` restricted to the excited subspace (2x2), in
        the RLS's own scaling (not a calibrated covariance unless ranges have unit
        variance); ``inf`` entries never appear, an unobserved axis shows as a
        zero eigenvalue of ``information``.
    information: ``eta^-1`` (2x2).
    min_information_eig: smallest eigenvalue of ``information`` (the excitation health figure).
    health: see :class:`EstimateHealth`.
    pairs_used: number of agent pairs that carried information this update.
    agents_used: indices (into the positions passed in) of agents whose range was used.
    velocity_mps: the target's estimated drift velocity [m/s, world xy] at the estimate's time, or
        None when the estimator has no velocity (the paper's TPE); the predictive controller
        (``controller.predictive``) extrapolates with it, eq. (10) ignores it.
    """

    position_m: FloatArray
    covariance: FloatArray
    information: FloatArray
    min_information_eig: float
    health: EstimateHealth
    pairs_used: int
    agents_used: tuple[int, ...] = field(default_factory=tuple)
    velocity_mps: FloatArray | None = None


def pair_measurement(
    x_i_m: FloatArray, x_j_m: FloatArray, d_i_m: float, d_j_m: float
) -> tuple[FloatArray, float]:
    """Eq. (5): the regressor ``p = x_i - x_j`` and ``varpi = p^T s`` from two ranges.

    Computed as ``p^T x_j + (|p|^2 + d_j^2 - d_i^2) / 2``, which is eq. (5) rearranged
    (substitute ``x_i = x_j + p``); it avoids the cancellation of ``|x_i|^2 - |x_j|^2``
    far from the origin (eq. (5) as printed loses ~0.5 m at 1e8 m).
    """
    p = x_i_m - x_j_m
    varpi = p @ x_j_m + 0.5 * (p @ p + (d_j_m - d_i_m) * (d_j_m + d_i_m))
    return p, float(varpi)


def eig_pinv_2x2(information: FloatArray, rel_tol: float = 1e-12) -> tuple[FloatArray, FloatArray]:
    """Eigenvalues (ascending) and the pseudo-inverse of a symmetric PSD 2x2 matrix, restricted to
    the subspace whose eigenvalues exceed ``rel_tol * max``. Closed form in floats: this runs
    every tick for every target, and numpy's per-call overhead dominated it."""
    a, b, c = float(information[0, 0]), float(0.5 * (information[0, 1] + information[1, 0])), float(information[1, 1])
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
        return np.array([math.nan, math.nan]), np.zeros((2, 2))
    half_tr, half_diff = 0.5 * (a + c), 0.5 * (a - c)
    r = math.hypot(half_diff, b)
    lo, hi = half_tr - r, half_tr + r
    eig = np.array([lo, hi])
    if hi <= 0.0:
        return eig, np.zeros((2, 2))
    if lo > rel_tol * hi:  # both directions: the ordinary inverse
        det = a * c - b * b
        if det > 0.0:
            return eig, np.array([[c / det, -b / det], [-b / det, a / det]])
    # rank one: 1/hi along the top eigenvector
    if r == 0.0:
        vx, vy = 1.0, 0.0
    elif half_diff >= 0.0:
        vx, vy = half_diff + r, b
    else:
        vx, vy = b, r - half_diff
    n2 = vx * vx + vy * vy
    k = 1.0 / (hi * n2)
    return eig, np.array([[vx * vx * k, vx * vy * k], [vx * vy * k, vy * vy * k]])


def tpe_update(
    state: TpeState,
    positions_m: FloatArray,
    ranges_m: FloatArray,
    params: TpeParams,
) -> tuple[TpeState, Estimate]:
    """One RLS step with the agents' positions and ranges of one tick.

    positions_m: (N, 2) agent positions [m, world xy].
    ranges_m: (N,) ranges to the target [m]; NaN marks a missing range (dropout),
        and that agent is left out of every pair.
    Returns the new state and the estimate it implies. Never returns NaN: with no
    usable pair the estimate is held (only forgetting acts) and flagged.
    """
    positions_m = np.asarray(positions_m, dtype=float).reshape(-1, 2)
    ranges_m = np.asarray(ranges_m, dtype=float).reshape(-1)
    if positions_m.shape[0] != ranges_m.shape[0]:
        raise ValueError(f"positions_m has {positions_m.shape[0]} rows but ranges_m has {ranges_m.shape[0]}")
    valid = np.isfinite(ranges_m) & np.all(np.isfinite(positions_m), axis=1)
    idx = [int(i) for i in np.flatnonzero(valid)]

    p_rows: list[FloatArray] = []
    varpis: list[float] = []
    used: set[int] = set()
    for i, j in combinations(idx, 2):
        p, varpi = pair_measurement(positions_m[i], positions_m[j], ranges_m[i], ranges_m[j])
        if float(np.hypot(p[0], p[1])) < params.min_baseline_m or not np.isfinite(varpi) or not (
                float(p @ p) < MAX_REGRESSOR_M2):
            continue
        p_rows.append(p)
        varpis.append(varpi)
        used.update((i, j))

    information = params.gamma1 * state.information
    s_hat = state.s_hat_m
    eig, pinv = eig_pinv_2x2(information)
    if p_rows:
        P = np.array(p_rows)  # (M, 2)
        w = np.array(varpis)  # (M,)
        new_information = information + (P.T @ P) / params.gamma2
        new_information = 0.5 * (new_information + new_information.T)
        innovation = w - P @ s_hat  # (M,)
        new_eig, new_pinv = eig_pinv_2x2(new_information)
        new_s_hat = s_hat + new_pinv @ (P.T @ innovation) / params.gamma2
        if np.all(np.isfinite(new_information)) and np.all(np.isfinite(new_s_hat)):
            information, s_hat, eig, pinv = new_information, new_s_hat, new_eig, new_pinv
        else:  # numerically unusable this tick (absurd magnitudes): keep the previous estimate
            p_rows = []

    min_eig = float(max(eig[0], 0.0))
    if float(eig[-1]) <= params.excitation_threshold_m2 * 1e-6:
        health = EstimateHealth.NO_DATA
    elif not p_rows:
        health = EstimateHealth.NO_BASELINE
    elif min_eig < params.excitation_threshold_m2:
        health = EstimateHealth.UNEXCITED
    else:
        health = EstimateHealth.OK
    new_state = TpeState(s_hat_m=s_hat, information=information, updates=state.updates + 1)
    estimate = Estimate(
        position_m=s_hat.copy(),
        covariance=pinv,
        information=information.copy(),
        min_information_eig=min_eig,
        health=health,
        pairs_used=len(p_rows),
        agents_used=tuple(sorted(used)),
    )
    return new_state, estimate


class PaperTpe:
    """The paper's TPE as a stateful object (the service holds one per target).

    ``update(positions_m, ranges_m, t_s, sigma_m)`` returns an :class:`Estimate`; ``t_s``
    and ``sigma_m`` are accepted for the common estimator interface and unused by this RLS.
    """

    name = "paper"

    def __init__(self, params: TpeParams, s_hat0_m: tuple[float, float] = (0.0, 0.0)) -> None:
        self.params = params
        self.state = TpeState.initial(params, s_hat0_m)
        self.last: Estimate | None = None

    @property
    def position_m(self) -> FloatArray:
        return self.state.s_hat_m

    def update(self, positions_m: FloatArray, ranges_m: FloatArray, t_s: float | None = None,
               sigma_m: float | None = None) -> Estimate:
        self.state, self.last = tpe_update(self.state, positions_m, ranges_m, self.params)
        return self.last
