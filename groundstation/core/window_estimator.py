"""Sliding-window range-only estimator with jump detection. Pure (numpy, a numba kernel), no I/O.

Unlike the paper's TPE, which folds the two ranges of a tick into one linear
measurement along the baseline, this estimator uses every range on its own and
over time:

    minimise over (s, v):  sum_{ticks j in window} sum_i ( d_i(j) - | x_i(j) - s - v (t_j - t) | )^2 / sigma^2
                           + |v - v_prior|^2 / sigma_v^2

with the target's position ``s`` at the newest tick ``t`` and its drift velocity
``v`` [m/s] (a constant-velocity model over the window: the paper's target drifts
slowly between jumps). Gauss-Newton from several starts (the prediction, both
intersections of the two newest range circles, and the paper's linear solution
along the baseline) picks the lowest cost, so the estimate does not stay on the
mirror image of the target across the baseline once the baseline has moved.

Jumps: the newest ranges are tested against the prediction (normalised
innovation squared against a chi-square gate). A failed test starts a new
segment: older ticks are dropped from the window (the jump is an unknown
displacement, so they say nothing about where the target is now), the velocity
is kept, and the solution restarts from the circle intersections.

Health: the Fisher information of ``s`` from the window (``J^T J / sigma^2``)
gives the covariance and its smallest eigenvalue, the excitation figure. Right
after a jump, with both intersections fitting the data equally, the estimate is
flagged ``ambiguous`` and reported at the midpoint of the two candidates (the
point on the baseline both agree on) so that the controller does not commit to
either mirror image.

Implementation: the update is the compiled kernel of :mod:`groundstation.core.window_kernel` (numba),
the same one :class:`groundstation.core.batch_window.BatchWindowEstimator` runs for many teams; the
numpy version it replaced is kept as a test oracle (``tests/unit/window_oracle.py``).

Frames and units: world xy [m], time [s], ranges [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from groundstation.core.estimator import Estimate, TpeParams
from groundstation.core.window_kernel import (
    F_M,
    F_S,
    F_T,
    F_V,
    HEALTHS,
    I_HAS_M,
    I_JUMPS,
    I_LAST_JUMP,
    JUMP_NO,
    JUMP_TEST,
    JUMP_YES,
    WindowState,
    kernel,
    params_vector,
    update_teams,
)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class WindowParams:
    """Parameters of the window estimator.

    window_ticks: observation ticks kept in the window.
    sigma_m: range noise assumed by the estimator [m] (a floor: the readings' own
        ``sigma_m`` is used when larger).
    sigma_v_mps: prior spread of the drift velocity's change over the window [m/s].
    jump_gate: chi-square threshold of the innovation test (per tick, summed over ranges).
    jump_min_m: a range residual below this never counts as a jump [m] (robustness to
        model error when the noise is tiny).
    ambiguity_chi2: two distinct solutions are "ambiguous" while their costs (chi-square)
        differ by less than this (9: three sigma).
    iterations: Gauss-Newton iterations per start.
    velocity: estimate a drift velocity (else a static target per window).
    excitation_threshold_m2: smallest information eigenvalue [1/m^2] below which the
        estimate is flagged ``unexcited``.
    """

    window_ticks: int = 16
    sigma_m: float = 0.01
    sigma_v_mps: float = 0.05
    jump_gate: float = 30.0
    jump_min_m: float = 0.05
    ambiguity_chi2: float = 9.0
    iterations: int = 8
    velocity: bool = True
    excitation_threshold_m2: float = 1.0


def circle_intersections(c1: FloatArray, r1: float, c2: FloatArray, r2: float) -> list[FloatArray]:
    """The (up to two) points at range r1 from c1 and r2 from c2 [m]; the closest approach when
    the circles do not meet (so noisy ranges still give candidates)."""
    d_vec = c2 - c1
    d = float(math.hypot(d_vec[0], d_vec[1]))
    if d < 1e-9:
        return []
    a = (r1 * r1 - r2 * r2 + d * d) / (2 * d)
    h2 = r1 * r1 - a * a
    e = d_vec / d
    base = c1 + a * e
    if h2 <= 0:
        return [base]
    h = math.sqrt(h2)
    perp = np.array([-e[1], e[0]])
    return [base + h * perp, base - h * perp]


class WindowEstimator:
    """Stateful sliding-window estimator; same interface as :class:`groundstation.core.estimator.PaperTpe`.

    The update runs as the compiled kernel of :mod:`groundstation.core.window_kernel` on a one-team state, the
    kernel :class:`groundstation.core.batch_window.BatchWindowEstimator` runs on N teams: the two give the same
    figures to the last bit. The first construction in a process compiles the kernel (or loads it from
    numba's cache: ~0.2-0.5 s; a few seconds the first time on a machine)."""

    name = "window"

    def __init__(self, params: WindowParams, s_hat0_m: tuple[float, float] = (0.0, 0.0),
                 tpe: TpeParams | None = None) -> None:
        self.params = params
        self._tpe_params = tpe or TpeParams()
        self._prm = kernel_params(params, self._tpe_params)
        self._state = WindowState(np.array(s_hat0_m, dtype=float).reshape(1, 2), 2, max(2, params.window_ticks),
                                  self._tpe_params)
        self._idx = np.zeros(1, dtype=np.int64)
        self.last: Estimate | None = None
        kernel()  # compiled (or loaded from the cache) now, not in the first tick

    @property
    def s_m(self) -> FloatArray:
        """The target's position at ``t_s`` (the best solution) [m, world xy]."""
        return self._state.fs[0, F_S:F_S + 2].copy()

    @property
    def position_m(self) -> FloatArray:
        return self.s_m

    @property
    def v_mps(self) -> FloatArray:
        """The target's drift velocity [m/s, world xy] (zero without ``params.velocity``)."""
        return self._state.fs[0, F_V:F_V + 2].copy()

    @property
    def t_s(self) -> float | None:
        """The time of the last update [s]; None before the first."""
        t = float(self._state.fs[0, F_T])
        return None if math.isnan(t) else t

    @property
    def jumps_detected(self) -> int:
        """Segments started so far (jumps found by the innovation test or passed in as ``jump=True``)."""
        return int(self._state.ist[0, I_JUMPS])

    @property
    def last_jump(self) -> bool:
        """The last update started a new segment (a jump)."""
        return bool(self._state.ist[0, I_LAST_JUMP])

    @property
    def mirror_m(self) -> FloatArray | None:
        """While ambiguous, the other (mirror-image) solution [m, world xy]; else None."""
        return self._state.fs[0, F_M:F_M + 2].copy() if self._state.ist[0, I_HAS_M] else None

    def update(self, positions_m: FloatArray, ranges_m: FloatArray, t_s: float | None = None,
               sigma_m: float | None = None, range_t_s: FloatArray | None = None,
               jump: bool | None = None) -> Estimate:
        """One tick of observations: positions (N, 2) [m], ranges (N,) [m] (NaN: missing), time [s].

        range_t_s: (N,) each range's measurement time [s] (a late range: older than ``t_s``), with
            ``positions_m`` each agent's position at that time; the estimate is still of the target
            at ``t_s`` (the window model carries it there with the drift velocity). None: every
            range taken at ``t_s``. Times after ``t_s`` count as ``t_s``.
        jump: None (the estimator's own innovation test decides), True (a caller's test found a
            jump: start a new segment) or False (no jump: skip the test).
        """
        positions = np.asarray(positions_m, dtype=float).reshape(-1, 2)
        ranges = np.asarray(ranges_m, dtype=float).reshape(-1)
        n = ranges.shape[0]
        if positions.shape[0] != n:
            raise ValueError(f"positions_m has {positions.shape[0]} rows but ranges_m has {n}")
        prev = self.t_s
        t = float(t_s) if t_s is not None else (prev + 1.0 if prev is not None else 0.0)
        st = self._state
        st.widen(n)
        a_n = st.n_agents
        pos = np.full((1, a_n, 2), np.nan)
        rng = np.full((1, a_n), np.nan)
        rt = np.full((1, a_n), np.nan)
        pos[0, :n], rng[0, :n] = positions, ranges
        if range_t_s is not None:
            times = np.asarray(range_t_s, dtype=float).reshape(-1)
            if times.shape != ranges.shape:
                raise ValueError(f"range_t_s has {times.shape[0]} entries but ranges_m has {n}")
            rt[0, :n] = times
        code = JUMP_TEST if jump is None else (JUMP_YES if jump else JUMP_NO)
        out = update_teams(st, self._prm, self._idx, pos, rng, np.array([t]), np.array([float(sigma_m or 0.0)]),
                           rt, np.array([code], dtype=np.int64))
        used = out.agents_used[0]
        self.last = Estimate(position_m=out.position_m[0], covariance=out.covariance[0],
                             information=out.information[0], min_information_eig=float(out.min_information_eig[0]),
                             health=HEALTHS[int(out.health[0])], pairs_used=int(out.pairs_used[0]),
                             agents_used=tuple(j for j in range(n) if used[j]),
                             velocity_mps=out.velocity_mps[0] if self.params.velocity else None)
        return self.last


def kernel_params(params: WindowParams, tpe: TpeParams) -> FloatArray:
    """The window kernel's parameter vector of ``params`` with the TPE start's ``tpe``."""
    return params_vector(params.window_ticks, params.sigma_m, params.sigma_v_mps, params.jump_gate,
                         params.jump_min_m, params.ambiguity_chi2, params.iterations, params.velocity,
                         params.excitation_threshold_m2, tpe)
