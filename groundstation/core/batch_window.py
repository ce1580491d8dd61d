"""All teams' estimator updates in one vectorized numpy pass. Pure numpy, no I/O.

:class:`BatchWindowEstimator` holds the state of ``N`` teams of the window estimator
(:class:`groundstation.core.window_estimator.WindowEstimator`) as stacked arrays and updates any
subset of them at once per tick; :class:`BatchPaperTpe` does the same for the paper's RLS
(:func:`groundstation.core.estimator.tpe_update`). Same model, same branches, same results as the
per-team estimators: each team's result equals its per-team estimator's up to the summation order
of the batched sums (``einsum`` over the padded window against BLAS ``J.T @ J`` / ``r @ r`` over
the team's rows; a difference of a few ulp per sum, far below 1e-9 m in the estimate;
``tests/unit/test_batch_estimators.py`` bounds it).

Layout: every team has the same number of agents ``A`` (a team with fewer passes NaN ranges for the
missing ones). The window of a team is ``W = max(2, window_ticks)`` slots of ``A`` ranges, oldest
first, ``count`` of them live; a missing range (NaN, or a non-finite position) is a slot row with
weight 0, which adds exact zeros to every sum (so a partly missing tick is the per-team estimator's
shorter tick). Per-team branching is vectorized as masks: the multi-start Gauss-Newton (after a
jump, while ambiguous) solves one flat batch of (team, start) problems; only a singular normal
matrix (never seen in practice: the diagonal is loaded) falls back to per-problem solves, counted in
``fallbacks``.

API for a service: ``update(team_indices, positions_m (K, A, 2), ranges_m (K, A), t_s, sigma_m)``
once per step for the K teams with a tick, returning a :class:`BatchEstimate` whose
``estimate(i)`` is the per-team :class:`~groundstation.core.estimator.Estimate` of row ``i``.

Frames and units: world xy [m], time [s], ranges [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations

import numpy as np
from numpy.typing import NDArray

from groundstation.core.estimator import MAX_REGRESSOR_M2, Estimate, EstimateHealth, TpeParams
from groundstation.core.window_estimator import WindowParams

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

HEALTHS: tuple[EstimateHealth, ...] = (EstimateHealth.OK, EstimateHealth.UNEXCITED, EstimateHealth.NO_BASELINE,
                                       EstimateHealth.NO_DATA, EstimateHealth.AMBIGUOUS)
"""``BatchEstimate.health`` codes index this tuple."""
_OK, _UNEXCITED, _NO_BASELINE, _NO_DATA, _AMBIGUOUS = range(5)


@dataclass(frozen=True)
class BatchEstimate:
    """The estimates of K teams (row i: team ``team_indices[i]``), arrays stacked on axis 0.

    position_m (K, 2) [m]; covariance, information (K, 2, 2); min_information_eig (K,);
    health (K,) codes into :data:`HEALTHS`; pairs_used (K,); agents_used (K, A) bool (the agents whose
    range was used); velocity_mps (K, 2) [m/s] or None (the paper's TPE).
    """

    team_indices: IntArray
    position_m: FloatArray
    covariance: FloatArray
    information: FloatArray
    min_information_eig: FloatArray
    health: IntArray
    pairs_used: IntArray
    agents_used: BoolArray
    velocity_mps: FloatArray | None = None

    def estimate(self, i: int) -> Estimate:
        """Row ``i`` as the per-team estimators' :class:`Estimate`."""
        return Estimate(position_m=self.position_m[i].copy(), covariance=self.covariance[i].copy(),
                        information=self.information[i].copy(),
                        min_information_eig=float(self.min_information_eig[i]),
                        health=HEALTHS[int(self.health[i])], pairs_used=int(self.pairs_used[i]),
                        agents_used=tuple(int(a) for a in np.flatnonzero(self.agents_used[i])),
                        velocity_mps=None if self.velocity_mps is None else self.velocity_mps[i].copy())

    def estimates(self) -> list[Estimate]:
        """Every row as :meth:`estimate` gives it (the same values, each array its own copy), built at once: the
        scalars and the agents used converted in one pass each rather than row by row (a service step of
        500 teams: ~1 ms against ~6 ms)."""
        eig, health, pairs = (self.min_information_eig.tolist(), self.health.tolist(), self.pairs_used.tolist())
        used = [tuple(j for j, u in enumerate(row) if u) for row in self.agents_used.tolist()]
        pos, cov, info = self.position_m, self.covariance, self.information
        vel = self.velocity_mps
        return [Estimate(position_m=pos[i].copy(), covariance=cov[i].copy(), information=info[i].copy(),
                         min_information_eig=eig[i], health=HEALTHS[health[i]], pairs_used=pairs[i],
                         agents_used=used[i], velocity_mps=None if vel is None else vel[i].copy())
                for i in range(len(eig))]


def _split(x: FloatArray) -> tuple[FloatArray, FloatArray]:
    t = x * 134217729.0  # Veltkamp: 2**27 + 1
    hi = t - (t - x)
    return hi, x - hi


def _mul(x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The exact product x * y as hi + lo (Dekker)."""
    xh, xl = _split(x)
    yh, yl = _split(y)
    p = xh * yh
    q = xh * yl + xl * yh
    z = p + q
    return z, p - z + q + xl * yl


def hypot(x: FloatArray, y: FloatArray) -> FloatArray:
    """``math.hypot`` elementwise, to the last bit: CPython 3.11's algorithm (``vector_norm``: lossless
    scaling and squaring, compensated sum, one differential correction) in numpy. ``np.hypot`` (the C
    library's) differs from ``math.hypot``, which the per-team estimators use, in about 1 of 1000
    cases by one ulp. Magnitudes below the smallest normal double go to ``math.hypot`` one by one."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    ax, ay = np.abs(x), np.abs(y)
    mx = np.maximum(ax, ay)
    with np.errstate(all="ignore"):
        scale = np.ldexp(1.0, -np.frexp(mx)[1])
        csum, f1, f2 = np.ones_like(mx), np.zeros_like(mx), np.zeros_like(mx)
        for v in (ax, ay):
            hi, lo = _mul(v * scale, v * scale)
            sm = csum + hi
            f2 = f2 + ((csum - sm) + hi)
            csum, f1 = sm, f1 + lo
        h = np.sqrt(csum - 1.0 + (f1 + f2))
        hi, lo = _mul(-h, h)
        sm = csum + hi
        f2 = f2 + ((csum - sm) + hi)
        csum, f1 = sm, f1 + lo
        h = h + (csum - 1.0 + (f1 + f2)) / (2.0 * h)
        out = np.where(mx == 0.0, 0.0, h / scale)
    out = np.where(np.isnan(x) | np.isnan(y), np.nan, out)
    out = np.where(np.isinf(ax) | np.isinf(ay), np.inf, out)
    tiny = np.flatnonzero((mx > 0.0) & (mx < 2.2250738585072014e-308))
    if len(tiny):
        flat, fx, fy = out.reshape(-1), x.reshape(-1), y.reshape(-1)
        for i in tiny:
            flat[i] = math.hypot(float(fx[i]), float(fy[i]))
    return out


def dot2(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise dot products of (K, n) stacks, each as numpy computes ``a[i] @ b[i]`` alone (a stacked
    ``matmul``: the same BLAS kernel, with its fused multiply-adds)."""
    return np.matmul(a[:, None, :], b[:, :, None])[:, 0, 0]


def eig_pinv_2x2_batch(information: FloatArray, rel_tol: float = 1e-12) -> tuple[FloatArray, FloatArray]:
    """:func:`groundstation.core.estimator.eig_pinv_2x2` of a stack (K, 2, 2): eigenvalues (K, 2),
    ascending, and the pseudo-inverses (K, 2, 2) on the excited subspace; the same formulas
    elementwise (:func:`hypot` for ``math.hypot``), equal to the last bit."""
    a = information[:, 0, 0]
    b = 0.5 * (information[:, 0, 1] + information[:, 1, 0])
    c = information[:, 1, 1]
    k_n = len(a)
    finite = np.isfinite(a) & np.isfinite(b) & np.isfinite(c)
    with np.errstate(all="ignore"):
        half_tr, half_diff = 0.5 * (a + c), 0.5 * (a - c)
        r = hypot(half_diff, b)
        lo, hi = half_tr - r, half_tr + r
        det = a * c - b * b
        full = (hi > 0.0) & (lo > rel_tol * hi) & (det > 0.0)
        r0 = r == 0.0
        pos = half_diff >= 0.0
        vx = np.where(r0, 1.0, np.where(pos, half_diff + r, b))
        vy = np.where(r0, 0.0, np.where(pos, b, r - half_diff))
        n2 = vx * vx + vy * vy
        kk = 1.0 / (hi * n2)
        pinv = np.empty((k_n, 2, 2))
        pinv[:, 0, 0] = np.where(full, c / det, vx * vx * kk)
        pinv[:, 0, 1] = np.where(full, -b / det, vx * vy * kk)
        pinv[:, 1, 0] = pinv[:, 0, 1]
        pinv[:, 1, 1] = np.where(full, a / det, vy * vy * kk)
    pinv[~finite | ~(hi > 0.0)] = 0.0
    eig = np.stack([lo, hi], axis=1)
    eig[~finite] = np.nan
    return eig, pinv


def _matvec2(m: FloatArray, x: FloatArray) -> FloatArray:
    """(K, 2, 2) @ (K, 2), each row as numpy's ``m[i] @ x[i]``."""
    return np.matmul(m, x[:, :, None])[:, :, 0]


class BatchPaperTpe:
    """The paper's TPE (:class:`groundstation.core.estimator.PaperTpe`) for N teams of A agents at once."""

    name = "paper"

    def __init__(self, params: TpeParams, s_hat0_m: FloatArray, n_agents: int = 2) -> None:
        s0 = np.asarray(s_hat0_m, dtype=float).reshape(-1, 2)
        if n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {n_agents}")
        self.params = params
        self.n_teams, self.n_agents = s0.shape[0], n_agents
        self.s_hat_m = s0.copy()
        self.information = np.broadcast_to(params.information0(), (self.n_teams, 2, 2)).copy()
        self.updates = np.zeros(self.n_teams, dtype=np.int64)
        self._pairs = list(combinations(range(n_agents), 2))

    def widen(self, n_agents: int) -> None:
        """Room for ``n_agents`` agents per team (a team that grew: an outside agent joined). The RLS keeps
        no per-agent state, and the added agents' pairs carry nothing until they have ranges: the results
        stay the per-team ones (the added columns are the padding of a smaller team)."""
        if n_agents > self.n_agents:
            self.n_agents = n_agents
            self._pairs = list(combinations(range(n_agents), 2))

    def update(self, team_indices: IntArray | list[int], positions_m: FloatArray, ranges_m: FloatArray,
               t_s: float | FloatArray | None = None, sigma_m: float | FloatArray | None = None) -> BatchEstimate:
        """One RLS step of the teams ``team_indices`` (K, unique): positions (K, A, 2) [m], ranges (K, A) [m]
        (NaN: missing). ``t_s``, ``sigma_m``: accepted for the common interface, unused by the RLS."""
        idx, pos, rng = _check(team_indices, positions_m, ranges_m, self.n_teams, self.n_agents)
        s, info, est = self._step(self.s_hat_m[idx], self.information[idx], pos, rng)
        self.s_hat_m[idx], self.information[idx] = s, info
        self.updates[idx] += 1
        return BatchEstimate(idx, *est)

    def _step(self, s_hat: FloatArray, information: FloatArray, pos: FloatArray, rng: FloatArray
              ) -> tuple[FloatArray, FloatArray, tuple]:
        """The RLS step on gathered rows; returns (s_hat, information, BatchEstimate fields after team_indices)."""
        p_ = self.params
        k_n = len(rng)
        valid = np.isfinite(rng) & np.all(np.isfinite(pos), axis=2)
        n_pr = len(self._pairs)
        P = np.zeros((k_n, n_pr, 2))  # the regressors, a zero row for a pair that carries nothing
        w = np.zeros((k_n, n_pr))
        n_pairs = np.zeros(k_n, dtype=np.int64)
        used = np.zeros_like(valid)
        pair_ok = np.zeros((k_n, n_pr), dtype=bool)
        with np.errstate(all="ignore"):
            for c, (i, j) in enumerate(self._pairs):
                xi, xj = pos[:, i], pos[:, j]
                p = xi - xj
                pp = dot2(p, p)
                varpi = dot2(p, xj) + 0.5 * (pp + (rng[:, j] - rng[:, i]) * (rng[:, j] + rng[:, i]))
                ok = (valid[:, i] & valid[:, j] & ~(np.hypot(p[:, 0], p[:, 1]) < p_.min_baseline_m)
                      & np.isfinite(varpi) & (pp < MAX_REGRESSOR_M2))
                P[:, c] = np.where(ok[:, None], p, 0.0)
                w[:, c] = np.where(ok, varpi, 0.0)
                pair_ok[:, c] = ok
                n_pairs += ok
                used[:, i] |= ok
                used[:, j] |= ok
            info = p_.gamma1 * information
            eig, pinv = eig_pinv_2x2_batch(info)
            # the sums over each team's usable pairs alone, in pair order (the per-team P of that many rows)
            order = np.argsort(~pair_ok, axis=1, kind="stable")
            Pc = np.take_along_axis(P, order[:, :, None], axis=1)
            wc = np.take_along_axis(w, order, axis=1)
            ptp = np.zeros((k_n, 2, 2))
            g = np.zeros((k_n, 2))
            for mm in np.unique(n_pairs):
                if mm == 0:
                    continue
                q = np.flatnonzero(n_pairs == mm)
                Pq = np.ascontiguousarray(Pc[q, :mm])
                Pqt = np.swapaxes(Pq, 1, 2)
                ptp[q] = np.matmul(Pqt, Pq)
                innov = wc[q, :mm] - np.matmul(Pq, s_hat[q][:, :, None])[:, :, 0]
                g[q] = np.matmul(Pqt, innov[:, :, None])[:, :, 0]
            new_info = info + ptp / p_.gamma2
            new_info = 0.5 * (new_info + np.swapaxes(new_info, 1, 2))
            new_eig, new_pinv = eig_pinv_2x2_batch(new_info)
            new_s = s_hat + _matvec2(new_pinv, g) / p_.gamma2
        take = (n_pairs > 0) & np.all(np.isfinite(new_info), axis=(1, 2)) & np.all(np.isfinite(new_s), axis=1)
        info = np.where(take[:, None, None], new_info, info)
        s_out = np.where(take[:, None], new_s, s_hat)
        eig = np.where(take[:, None], new_eig, eig)
        pinv = np.where(take[:, None, None], new_pinv, pinv)
        n_pairs = np.where(take, n_pairs, 0)
        min_eig = np.maximum(eig[:, 0], 0.0)
        health = np.where(eig[:, 1] <= p_.excitation_threshold_m2 * 1e-6, _NO_DATA,
                          np.where(n_pairs == 0, _NO_BASELINE,
                                   np.where(min_eig < p_.excitation_threshold_m2, _UNEXCITED, _OK)))
        return s_out, info, (s_out.copy(), pinv, info.copy(), min_eig, health, n_pairs, used)


def _check(team_indices: IntArray | list[int], positions_m: FloatArray, ranges_m: FloatArray, n_teams: int,
           n_agents: int) -> tuple[IntArray, FloatArray, FloatArray]:
    idx = np.asarray(team_indices, dtype=np.int64).reshape(-1)
    pos = np.asarray(positions_m, dtype=float)
    rng = np.asarray(ranges_m, dtype=float)
    k_n = len(idx)
    if pos.shape != (k_n, n_agents, 2):
        raise ValueError(f"positions_m has shape {pos.shape}, expected ({k_n}, {n_agents}, 2) (teams, agents, xy)")
    if rng.shape != (k_n, n_agents):
        raise ValueError(f"ranges_m has shape {rng.shape}, expected ({k_n}, {n_agents}) (teams, agents)")
    if k_n and (idx.min() < 0 or idx.max() >= n_teams or len(np.unique(idx)) != k_n):
        raise ValueError(f"team_indices must be unique and in [0, {n_teams}), got {idx.tolist()}")
    return idx, pos, rng


class BatchWindowEstimator:
    """The window estimator (:class:`groundstation.core.window_estimator.WindowEstimator`) for N teams of A
    agents, state as stacked arrays (attributes indexed by team: ``s_m`` (N, 2), ``v_mps`` (N, 2),
    ``t_s`` (N,) NaN before the first update, ``jumps_detected`` (N,), ``last_jump`` (N,)).

    ``fallbacks`` counts the Gauss-Newton problems solved one at a time (a singular batch), and
    ``multi_start_teams`` the team updates that needed the several-start branch (after a jump, while
    ambiguous): the rare branches, vectorized as masks.
    """

    name = "window"

    def __init__(self, params: WindowParams, s_hat0_m: FloatArray, n_agents: int = 2,
                 tpe: TpeParams | None = None) -> None:
        s0 = np.asarray(s_hat0_m, dtype=float).reshape(-1, 2)
        self.params = params
        self.n_teams, self.n_agents = n, a = s0.shape[0], n_agents
        self.W = w = max(2, params.window_ticks)
        self.s_m = s0.copy()
        self.v_mps = np.zeros((n, 2))
        self.t_s = np.full(n, np.nan)
        self.jumps_detected = np.zeros(n, dtype=np.int64)
        self.last_jump = np.zeros(n, dtype=bool)
        self.has_mirror = np.zeros(n, dtype=bool)
        self._mirror = np.zeros((n, 2))
        self._since_jump = np.zeros(n, dtype=np.int64)
        self._count = np.zeros(n, dtype=np.int64)
        self._X = np.zeros((n, w, a, 2))
        self._D = np.zeros((n, w, a))
        self._T = np.zeros((n, w, a))
        self._Wt = np.zeros((n, w, a))
        self.tpe = BatchPaperTpe(tpe or TpeParams(), s0, n_agents)
        self.fallbacks = 0
        self.multi_start_teams = 0

    def widen(self, n_agents: int) -> None:
        """Room for ``n_agents`` agents per team (a team that grew: an outside agent joined): the windows get
        weightless slots for the added agents, the padding of a smaller team, so the results stay the
        per-team ones (the sums run over the weighted rows only, in window order)."""
        if n_agents <= self.n_agents:
            return
        extra = n_agents - self.n_agents
        self._X = np.concatenate([self._X, np.zeros((*self._X.shape[:2], extra, 2))], axis=2)
        self._D, self._T, self._Wt = (np.concatenate([x, np.zeros((*x.shape[:2], extra))], axis=2)
                                      for x in (self._D, self._T, self._Wt))
        self.n_agents = n_agents
        self.tpe.widen(n_agents)

    def mirror_m(self, team: int) -> FloatArray | None:
        """While team ``team`` is ambiguous, its other (mirror-image) solution [m, world xy]; else None."""
        return self._mirror[team].copy() if self.has_mirror[team] else None

    # ------------------------------------------------------------------ model
    @staticmethod
    def _residuals(X0: FloatArray, X1: FloatArray, D: FloatArray, T: FloatArray, Wt: FloatArray, s: FloatArray,
                   v: FloatArray, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Whitened residuals (P, M) and Jacobians (P, M, 4) of P problems over their windows (x, y of the
        agents, ranges, times, weights: (P, M) each); ``WindowEstimator._residuals``' arithmetic per element."""
        dt = T - t[:, None]
        dx = s[:, 0:1] + dt * v[:, 0:1] - X0
        dy = s[:, 1:2] + dt * v[:, 1:2] - X1
        dist = np.maximum(np.sqrt(dx * dx + dy * dy), 1e-9)
        J = np.empty((*D.shape, 4))
        j0 = -(dx / dist) * Wt
        j1 = -(dy / dist) * Wt
        J[:, :, 0], J[:, :, 1], J[:, :, 2], J[:, :, 3] = j0, j1, j0 * dt, j1 * dt
        return (D - dist) * Wt, J

    @staticmethod
    def _compact(win: tuple[FloatArray, FloatArray, FloatArray, FloatArray]
                 ) -> tuple[tuple[FloatArray, ...], IntArray]:
        """Each problem's window rows with a range first, in window order (the per-team estimator's rows),
        as (x, y, ranges, times, weights), and their number per problem: the sums then run over exactly
        the per-team rows."""
        live = win[3] > 0.0
        order = np.argsort(~live, axis=1, kind="stable")
        m = live.sum(axis=1)
        order = order[:, :int(m.max(initial=0))]
        return (np.take_along_axis(win[0][:, :, 0], order, axis=1), np.take_along_axis(win[0][:, :, 1], order, axis=1),
                *(np.take_along_axis(x, order, axis=1) for x in win[1:])), m

    @staticmethod
    def _groups(m: IntArray, *masks: BoolArray) -> list[tuple[int, IntArray]]:
        """(row count, problem indices) of the problems with equal row counts (and equal masks)."""
        key = m.astype(np.int64)
        for k, mk in enumerate(masks):
            key = key + (np.int64(1) << (40 + k)) * mk
        out = []
        for kv in np.unique(key):
            idx = np.flatnonzero(key == kv)
            out.append((int(m[idx[0]]), idx))
        return out

    @staticmethod
    def _gram2(J: FloatArray, m: IntArray) -> FloatArray:
        """``J[:, :2].T @ J[:, :2]`` of each problem over its m rows (P, 2, 2), as numpy computes it alone."""
        info = np.zeros((len(J), 2, 2))
        for mm, idx in BatchWindowEstimator._groups(m):
            if mm:
                J2 = J[idx, :mm][:, :, :2]  # a view into rows of 4, as the per-team J[:, :2] (BLAS follows strides)
                info[idx] = np.matmul(np.swapaxes(J2, 1, 2), J2)
        return info

    def _solve(self, win: tuple[FloatArray, FloatArray, FloatArray, FloatArray], s0: FloatArray,
               v_prior: FloatArray, t: FloatArray, fit_v: BoolArray) -> tuple[FloatArray, FloatArray, FloatArray,
                                                                              FloatArray, IntArray]:
        """Gauss-Newton of P problems at once (``WindowEstimator._solve`` per row, its branches as masks);
        ``win``: the padded windows (X (P, M, 2), D, T, Wt), compacted here (:meth:`_compact`). Returns
        (s, v, cost, J, rows per problem)."""
        p = self.params
        win, m = self._compact(win)
        n_p = len(s0)
        s, v = s0.copy(), v_prior.copy()
        wv2 = 1.0 / (p.sigma_v_mps * p.sigma_v_mps)
        cost = np.full(n_p, np.inf)
        n = np.full(n_p, np.inf)
        J = np.zeros((*win[2].shape, 4))
        r = np.zeros(win[2].shape)
        active = np.ones(n_p, dtype=bool)

        def evaluate(rows: IntArray) -> None:
            if len(rows) == n_p:  # every problem: no gather
                r[:], J[:] = self._residuals(*win, s, v, t)
            else:
                r[rows], J[rows] = self._residuals(*(x[rows] for x in win), s[rows], v[rows], t[rows])
            dv = v[rows] - v_prior[rows]
            for mm, g_idx in self._groups(m[rows]):
                q = rows[g_idx]
                rr = r[q, :mm]
                cost[q] = np.matmul(rr[:, None, :], rr[:, :, None])[:, 0, 0] + np.where(
                    fit_v[q], wv2 * dot2(dv[g_idx], dv[g_idx]), 0.0)

        for _ in range(p.iterations):
            a_idx = np.flatnonzero(active)
            if not len(a_idx):
                break
            evaluate(a_idx)
            step = np.zeros((len(a_idx), 4))
            ok = np.ones(len(a_idx), dtype=bool)
            fa = fit_v[a_idx]
            H_all = np.zeros((len(a_idx), 4, 4))
            g_all = np.zeros((len(a_idx), 4))
            for mm, g_idx in self._groups(m[a_idx], fa):  # the sums: per row count (BLAS over m rows)
                q = a_idx[g_idx]
                size = 4 if fa[g_idx[0]] else 2
                Jq, rq = J[q, :mm][:, :, :size], r[q, :mm]  # the per-team layout: a view into rows of 4
                Jt = np.swapaxes(Jq, 1, 2)
                H_all[g_idx, :size, :size] = np.matmul(Jt, Jq)
                g_all[g_idx, :size] = np.matmul(Jt, rq[:, :, None])[:, :, 0]
            for fv, size in ((True, 4), (False, 2)):  # the solves: one LAPACK call per matrix, in one batch
                g_idx = np.flatnonzero(fa == fv)
                if not len(g_idx):
                    continue
                H = H_all[g_idx, :size, :size]
                g = g_all[g_idx, :size]
                if fv:  # the normal equations with the prior on v: residual (v_prior - v) / sigma_v
                    q = a_idx[g_idx]
                    H[:, 2, 2] += wv2
                    H[:, 3, 3] += wv2
                    g[:, 2:] += wv2 * (v[q] - v_prior[q])
                H[:, range(size), range(size)] += 1e-9
                try:
                    step[g_idx, :size] = -np.linalg.solve(H, g[:, :, None])[:, :, 0]
                except np.linalg.LinAlgError:  # the rare branch: one at a time; a singular one stops here
                    for k, row in enumerate(g_idx):
                        self.fallbacks += 1
                        try:
                            step[row, :size] = -np.linalg.solve(H[k], g[k])
                        except np.linalg.LinAlgError:
                            ok[row] = False
            nn = hypot(step[:, 0], step[:, 1])
            big = nn > 2.0  # damp huge steps (far-off starts): at most 2 m per iteration
            step[big] = step[big] * (2.0 / nn[big])[:, None]
            upd = a_idx[ok]
            s[upd] = s[upd] + step[ok, :2]
            fv_upd = fit_v[upd]
            v[upd[fv_upd]] = v[upd[fv_upd]] + step[ok][fv_upd, 2:]
            n[upd] = nn[ok]
            active[a_idx[~ok]] = False
            active[upd[nn[ok] < 1e-6]] = False
        again = np.flatnonzero(n > 1e-4)  # the last step moved: the cost of where it ended
        if len(again):
            evaluate(again)
        return s, v, cost, J, m

    # ------------------------------------------------------------------ update
    def update(self, team_indices: IntArray | list[int], positions_m: FloatArray, ranges_m: FloatArray,
               t_s: float | FloatArray | None = None, sigma_m: float | FloatArray | None = None,
               range_t_s: FloatArray | None = None) -> BatchEstimate:
        """One tick of the teams ``team_indices`` (K, unique): positions (K, A, 2) [m], ranges (K, A) [m]
        (NaN: missing), time ``t_s`` [s] (scalar or (K,); None: each team's last time + 1 s, 0 at first),
        ``sigma_m`` [m] (scalar or (K,), a floor below ``params.sigma_m``), ``range_t_s`` (K, A) each
        range's measurement time [s] (None: all at ``t_s``); as ``WindowEstimator.update`` per team
        (its own innovation test decides the jumps)."""
        p = self.params
        idx, pos, rng = _check(team_indices, positions_m, ranges_m, self.n_teams, self.n_agents)
        k_n, a_n, w_n = len(idx), self.n_agents, self.W
        t_prev = self.t_s[idx]
        if t_s is None:
            t = np.where(np.isnan(t_prev), 0.0, t_prev + 1.0)
        else:
            t = np.broadcast_to(np.asarray(t_s, dtype=float), (k_n,)).copy()
        valid = np.isfinite(rng) & np.all(np.isfinite(pos), axis=2)
        if range_t_s is not None:
            times = np.asarray(range_t_s, dtype=float)
            if times.shape != rng.shape:
                raise ValueError(f"range_t_s has shape {times.shape} but ranges_m has {rng.shape}")
            times = np.minimum(np.where(np.isfinite(times), times, t[:, None]), t[:, None])
        else:
            times = np.broadcast_to(t[:, None], (k_n, a_n))
        tpe_s, tpe_info, tpe_est = self.tpe._step(self.tpe.s_hat_m[idx], self.tpe.information[idx], pos, rng)
        self.tpe.s_hat_m[idx], self.tpe.information[idx] = tpe_s, tpe_info
        self.tpe.updates[idx] += 1
        sm = np.broadcast_to(np.asarray(0.0 if sigma_m is None else sigma_m, dtype=float), (k_n,))
        sm = np.where(np.isnan(sm) | (sm == 0.0), 0.0, sm)
        sig = np.where(sm > p.sigma_m, sm, p.sigma_m)
        dt = np.where(np.isnan(t_prev), 0.0, t - t_prev)
        s, v = self.s_m[idx], self.v_mps[idx]
        s_pred = s + v * dt[:, None]
        has_m = self.has_mirror[idx]
        mirror_pred = self._mirror[idx] + v * dt[:, None]
        count = self._count[idx]
        since = self._since_jump[idx]
        X, D, T, Wt = self._X[idx], self._D[idx], self._T[idx], self._Wt[idx]
        last_jump = np.zeros(k_n, dtype=bool)
        any_v = valid.any(axis=1)
        nv = valid.sum(axis=1)
        # --- empty ticks: propagate; the oldest observation leaves the window
        empty = ~any_v
        pop = empty & (count > 1)
        if pop.any():
            for arr in (X, D, T, Wt):
                arr[pop, :-1] = arr[pop, 1:]
            count = np.where(pop, count - 1, count)
        # --- innovation test against every live hypothesis (the best and, while ambiguous, its mirror)
        back = times - t[:, None]
        sig2 = sig * sig
        with np.errstate(all="ignore"):
            nis_min = np.full(k_n, np.inf)
            res_max = np.full(k_n, np.inf)
            for h, live in ((s_pred, np.ones(k_n, dtype=bool)), (mirror_pred, has_m)):
                d = h[:, None, :] + back[:, :, None] * v[:, None, :] - pos
                pred_d = np.sqrt(d[:, :, 0] ** 2 + d[:, :, 1] ** 2)
                res = np.where(valid, rng - pred_d, 0.0)
                nis = np.sum(res * res, axis=1) / sig2
                better = live & (nis < nis_min)
                nis_min = np.where(better, nis, nis_min)
                res_max = np.where(better, np.max(np.abs(res), axis=1), res_max)
        jumped = any_v & (count > 0) & (nis_min > p.jump_gate * nv) & (res_max > p.jump_min_m)
        count = np.where(jumped, 0, count)
        since = np.where(jumped, 0, since)
        last_jump |= jumped
        # --- append the tick's observations (a full window drops its oldest)
        full = any_v & (count == w_n)
        if full.any():
            for arr in (X, D, T, Wt):
                arr[full, :-1] = arr[full, 1:]
            count = np.where(full, count - 1, count)
        ap = np.flatnonzero(any_v)
        slot = count[ap]
        vv = valid[ap]
        X[ap, slot] = np.where(vv[:, :, None], pos[ap], 0.0)
        D[ap, slot] = np.where(vv, rng[ap], 0.0)
        T[ap, slot] = np.where(vv, times[ap], t[ap, None])
        Wt[ap, slot] = np.where(vv, (1.0 / sig[ap])[:, None], 0.0)
        count = np.where(any_v, count + 1, count)
        since = np.where(any_v, since + 1, since)
        Wt[np.arange(w_n)[None, :] >= count[:, None]] = 0.0  # slots past the window (cleared, popped) weigh 0
        # --- starts: the prediction; after a jump or while ambiguous also the mirror, the circle
        # intersections of the widest pair of the newest tick (late ranges carried to t) and the TPE
        multi = any_v & (has_m | (since < p.window_ticks))
        self.multi_start_teams += int(multi.sum())
        n_s = 5
        starts = np.zeros((k_n, n_s, 2))
        present = np.zeros((k_n, n_s), dtype=bool)
        starts[:, 0], present[:, 0] = s_pred, any_v
        starts[:, 1], present[:, 1] = mirror_pred, multi & has_m
        if a_n >= 2 and multi.any():
            best_d = np.full(k_n, -1.0)
            pi = np.zeros(k_n, dtype=np.int64)
            pj = np.ones(k_n, dtype=np.int64)
            for i, j in combinations(range(a_n), 2):
                dd = pos[:, i] - pos[:, j]
                d2 = np.where(valid[:, i] & valid[:, j], dd[:, 0] ** 2 + dd[:, 1] ** 2, -1.0)
                wider = d2 > best_d
                best_d, pi, pj = np.where(wider, d2, best_d), np.where(wider, i, pi), np.where(wider, j, pj)
            rows = np.arange(k_n)
            c1, c2 = pos[rows, pi], pos[rows, pj]
            r1, r2 = rng[rows, pi], rng[rows, pj]
            ahead = v * (t - np.maximum(times[rows, pi], times[rows, pj]))[:, None]
            with np.errstate(all="ignore"):
                d_vec = c2 - c1
                d = hypot(d_vec[:, 0], d_vec[:, 1])
                meet = multi & (nv >= 2) & ~(d < 1e-9)
                dsafe = np.where(meet, d, 1.0)
                aa = (r1 * r1 - r2 * r2 + dsafe * dsafe) / (2 * dsafe)
                h2 = r1 * r1 - aa * aa
                e = d_vec / dsafe[:, None]
                base = c1 + aa[:, None] * e
                two = meet & (h2 > 0)
                hh = np.sqrt(np.where(two, h2, 0.0))
                perp = np.stack([-e[:, 1], e[:, 0]], axis=1)
                starts[:, 2] = np.where(two[:, None], base + hh[:, None] * perp, base) + ahead
                starts[:, 3] = base - hh[:, None] * perp + ahead
            present[:, 2], present[:, 3] = meet, two
        starts[:, 4], present[:, 4] = tpe_est[0], multi
        fit_v = np.full(k_n, p.velocity) & (count >= 3)
        # --- Gauss-Newton, one flat batch of (team, start) problems
        pk, ps = np.nonzero(present)
        mw = w_n * a_n  # rows of a padded window
        win = (X.reshape(k_n, mw, 2)[pk], D.reshape(k_n, mw)[pk], T.reshape(k_n, mw)[pk], Wt.reshape(k_n, mw)[pk])
        sol_s, sol_v, sol_c, sol_J, sol_m = self._solve(win, starts[pk, ps], v[pk], t[pk], fit_v[pk])
        cost = np.full((k_n, n_s), np.inf)
        cost[pk, ps] = sol_c
        prob = np.full((k_n, n_s), -1, dtype=np.int64)
        prob[pk, ps] = np.arange(len(pk))
        order = np.argsort(cost, axis=1, kind="stable")
        n_present = present.sum(axis=1)
        ranked = np.take_along_axis(prob, order, axis=1)  # problem index by rank (-1: absent, at the end)
        best = ranked[:, 0]
        new_has_m = np.zeros(k_n, dtype=bool)
        new_mirror = np.zeros((k_n, 2))
        decided = ~any_v
        for rk in range(1, n_s):
            q = ranked[:, rk]
            live = ~decided & (rk < n_present)
            if not live.any():
                break
            qs = np.where(live, q, 0)
            bs = np.where(live, best, 0)
            dd = sol_s[qs] - sol_s[bs]
            distinct = live & (np.sqrt(dot2(dd, dd)) > 3 * sig + 0.05)  # np.linalg.norm's sqrt(x @ x)
            amb = distinct & (sol_c[qs] - sol_c[bs] < p.ambiguity_chi2)
            new_has_m |= amb
            new_mirror = np.where(amb[:, None], sol_s[qs], new_mirror)
            decided |= distinct
        # --- the new state
        if len(pk):
            bsafe = np.where(any_v, best, 0)
            s_new = np.where(any_v[:, None], sol_s[bsafe], s_pred)
            v_new = np.where(any_v[:, None], sol_v[bsafe], v)
        else:  # every team's tick is empty (no problem to solve): all propagate
            s_new, v_new = s_pred.copy(), v.copy()
        info = np.zeros((k_n, 2, 2))
        if any_v.any():
            vi = np.flatnonzero(any_v)
            info[vi] = self._gram2(sol_J[best[vi]], sol_m[best[vi]])
        # empty ticks: the Jacobian at the propagated state over what is left of the window
        e_idx = np.flatnonzero(empty & (count > 0))
        if len(e_idx):
            ewin, em = self._compact((X.reshape(k_n, w_n * a_n, 2)[e_idx], D.reshape(k_n, w_n * a_n)[e_idx],
                                      T.reshape(k_n, w_n * a_n)[e_idx], Wt.reshape(k_n, w_n * a_n)[e_idx]))
            _, eJ = self._residuals(*ewin, s_new[e_idx], v_new[e_idx], t[e_idx])
            info[e_idx] = self._gram2(eJ, em)
        mirror_keep = empty & has_m
        has_m_out = np.where(any_v, new_has_m, has_m)
        mirror_out = np.where(any_v[:, None], new_mirror,
                              np.where(mirror_keep[:, None], mirror_pred, self._mirror[idx]))
        # --- write back
        self.s_m[idx], self.v_mps[idx], self.t_s[idx] = s_new, v_new, t
        self.has_mirror[idx], self._mirror[idx] = has_m_out, mirror_out
        self._count[idx], self._since_jump[idx] = count, since
        self._X[idx], self._D[idx], self._T[idx], self._Wt[idx] = X, D, T, Wt
        self.jumps_detected[idx] += jumped
        self.last_jump[idx] = last_jump
        # --- the estimates and their health
        eig, cov = eig_pinv_2x2_batch(info)
        min_eig = np.where(np.isfinite(eig[:, 0]), np.maximum(eig[:, 0], 0.0), 0.0)
        health = np.where(empty, _NO_DATA, np.where(has_m_out, _AMBIGUOUS, _OK))
        health = np.where((health == _OK) & (min_eig < p.excitation_threshold_m2), _UNEXCITED, health)
        shown = np.where(has_m_out[:, None], 0.5 * (s_new + mirror_out), s_new)
        pairs = np.where(any_v, np.maximum(nv - 1, 0), 0)
        return BatchEstimate(idx, shown, cov, info, min_eig, health, pairs, valid & any_v[:, None],
                             v_new.copy() if p.velocity else None)


class BatchTeamView:
    """One team (row ``row``) of a batched estimator with the per-team estimators' interface (``name``,
    ``jumps_detected``, ``update``): what a caller that steps one team at a time sees of it. ``update``
    here is a batch of one (slower than the per-team estimator; a service updates its teams together
    through the batch itself). Same arguments as :meth:`WindowEstimator.update` (``range_t_s`` for the
    window estimator only, as the per-team ones)."""

    def __init__(self, batch: BatchWindowEstimator | BatchPaperTpe, row: int) -> None:
        if not 0 <= row < batch.n_teams:
            raise ValueError(f"row {row} is not a team of the batch (0 to {batch.n_teams - 1})")
        self.batch = batch
        self.row = row
        self.name = batch.name
        self.takes_range_times = isinstance(batch, BatchWindowEstimator)
        """The window estimator takes each range's measurement time; the paper's TPE has no time."""

    @property
    def jumps_detected(self) -> int:
        """Jumps the team's estimator detected so far (the paper's TPE detects none: 0)."""
        jd = getattr(self.batch, "jumps_detected", None)
        return 0 if jd is None else int(jd[self.row])

    def pack(self, positions_m: FloatArray, ranges_m: FloatArray, range_t_s: FloatArray | None = None
             ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """This team's (n, 2) positions [m], (n,) ranges [m] and range times [s] as the batch's (A, 2), (A,)
        and (A,) rows (NaN padded; the batch widened first if n > A)."""
        pos = np.asarray(positions_m, dtype=float).reshape(-1, 2)
        rng = np.asarray(ranges_m, dtype=float).reshape(-1)
        n = len(rng)
        if pos.shape[0] != n:
            raise ValueError(f"{pos.shape[0]} positions but {n} ranges")
        self.batch.widen(n)
        a_n = self.batch.n_agents
        p = np.full((a_n, 2), np.nan)
        r = np.full(a_n, np.nan)
        p[:n], r[:n] = pos, rng
        rt = None
        if range_t_s is not None:
            rt = np.full(a_n, np.nan)
            rt[:n] = np.asarray(range_t_s, dtype=float).reshape(-1)
        return p, r, rt

    def update(self, positions_m: FloatArray, ranges_m: FloatArray, t_s: float | None = None,
               sigma_m: float | None = None, range_t_s: FloatArray | None = None) -> Estimate:
        """One tick of this team alone: the per-team ``update``'s arguments and result."""
        if range_t_s is not None and not self.takes_range_times:
            raise TypeError("the paper's TPE takes no range times (range_t_s)")
        p, r, rt = self.pack(positions_m, ranges_m, range_t_s)
        if isinstance(self.batch, BatchWindowEstimator):
            out = self.batch.update([self.row], p[None], r[None], t_s, sigma_m,
                                    range_t_s=None if rt is None else rt[None])
        else:
            out = self.batch.update([self.row], p[None], r[None], t_s, sigma_m)
        return out.estimate(0)
