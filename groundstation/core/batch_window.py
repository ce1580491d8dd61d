"""All teams' estimator updates in one call. Pure (numpy, the window kernel), no I/O.

:class:`BatchWindowEstimator` holds the state of ``N`` teams of the window estimator
(:class:`groundstation.core.window_estimator.WindowEstimator`) packed in one
:class:`~groundstation.core.window_kernel.WindowState` and updates any subset of them at once per tick
with the compiled kernel of :mod:`groundstation.core.window_kernel`: a compiled loop over the teams of
the very function the per-team estimator runs on its one-team state, so each team's results are the
per-team ones to the last bit by construction (``tests/unit/test_batch_estimators.py``).
:class:`BatchPaperTpe` does the same for the paper's RLS (:func:`groundstation.core.estimator.tpe_update`)
as one vectorized numpy pass, equal to the per-team RLS to the last bit through the same arithmetic in
the same order (:func:`hypot` is CPython's ``math.hypot`` in numpy).

Layout: every team has the same number of agents ``A`` (a team with fewer passes NaN ranges for the
missing ones; ``widen`` makes room for more).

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

from groundstation.core.estimator import MAX_REGRESSOR_M2, Estimate, TpeParams
from groundstation.core.window_estimator import WindowParams, kernel_params
from groundstation.core.window_kernel import (
    F_M,
    F_S,
    F_T,
    F_V,
    HEALTHS,
    I_HAS_M,
    I_JUMPS,
    I_LAST_JUMP,
    JUMP_TEST,
    WindowState,
    kernel,
    update_teams,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

# ``BatchEstimate.health`` codes index HEALTHS (groundstation.core.window_kernel's)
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
    agents: their state packed in one :class:`~groundstation.core.window_kernel.WindowState` (one row per team),
    every update one call of the compiled kernel that the per-team estimator runs on its one-team state, so
    each team's results are the per-team ones to the last bit. Views of the state, indexed by team: ``s_m``
    (N, 2) [m], ``v_mps`` (N, 2) [m/s], ``t_s`` (N,) [s] (NaN before the first update), ``jumps_detected``
    (N,); copies: ``last_jump`` (N,), ``has_mirror`` (N,).

    ``multi_start_teams`` counts the team updates that took the several-start branch (after a jump, while
    ambiguous); ``fallbacks`` is 0 (kept for the benchmark's report: the numpy batch it counted for solved
    singular batches one problem at a time; the kernel solves every problem on its own).
    """

    name = "window"

    def __init__(self, params: WindowParams, s_hat0_m: FloatArray, n_agents: int = 2,
                 tpe: TpeParams | None = None) -> None:
        s0 = np.asarray(s_hat0_m, dtype=float).reshape(-1, 2)
        self.params = params
        self.n_teams = s0.shape[0]
        self.W = max(2, params.window_ticks)
        tpe = tpe or TpeParams()
        self._prm = kernel_params(params, tpe)
        self._state = WindowState(s0, n_agents, self.W, tpe)
        self.fallbacks = 0
        self.multi_start_teams = 0
        kernel()  # compiled (or loaded from the cache) now, not in the first tick

    @property
    def n_agents(self) -> int:
        """Agents per team row (teams with fewer pass NaN for the rest)."""
        return self._state.n_agents

    @property
    def s_m(self) -> FloatArray:
        return self._state.fs[:, F_S:F_S + 2]

    @property
    def v_mps(self) -> FloatArray:
        return self._state.fs[:, F_V:F_V + 2]

    @property
    def t_s(self) -> FloatArray:
        return self._state.fs[:, F_T]

    @property
    def jumps_detected(self) -> IntArray:
        return self._state.ist[:, I_JUMPS]

    @property
    def last_jump(self) -> BoolArray:
        return self._state.ist[:, I_LAST_JUMP] != 0

    @property
    def has_mirror(self) -> BoolArray:
        return self._state.ist[:, I_HAS_M] != 0

    def widen(self, n_agents: int) -> None:
        """Room for ``n_agents`` agents per team (a team that grew: an outside agent joined); the results stay
        the per-team ones (the kernel reads each tick's valid ranges only)."""
        self._state.widen(n_agents)

    def mirror_m(self, team: int) -> FloatArray | None:
        """While team ``team`` is ambiguous, its other (mirror-image) solution [m, world xy]; else None."""
        return self._state.fs[team, F_M:F_M + 2].copy() if self._state.ist[team, I_HAS_M] else None

    def update(self, team_indices: IntArray | list[int], positions_m: FloatArray, ranges_m: FloatArray,
               t_s: float | FloatArray | None = None, sigma_m: float | FloatArray | None = None,
               range_t_s: FloatArray | None = None) -> BatchEstimate:
        """One tick of the teams ``team_indices`` (K, unique): positions (K, A, 2) [m], ranges (K, A) [m]
        (NaN: missing), time ``t_s`` [s] (scalar or (K,); None: each team's last time + 1 s, 0 at first),
        ``sigma_m`` [m] (scalar or (K,), a floor below ``params.sigma_m``), ``range_t_s`` (K, A) each
        range's measurement time [s] (None: all at ``t_s``); as ``WindowEstimator.update`` per team
        (its own innovation test decides the jumps)."""
        idx, pos, rng = _check(team_indices, positions_m, ranges_m, self.n_teams, self.n_agents)
        k_n = len(idx)
        if t_s is None:
            t_prev = self.t_s[idx]
            t = np.where(np.isnan(t_prev), 0.0, t_prev + 1.0)
        else:
            t = np.array(np.broadcast_to(np.asarray(t_s, dtype=float), (k_n,)))
        sm = np.array(np.broadcast_to(np.asarray(0.0 if sigma_m is None else sigma_m, dtype=float), (k_n,)))
        if range_t_s is None:
            rt = np.full(rng.shape, np.nan)
        else:
            rt = np.ascontiguousarray(range_t_s, dtype=float)
            if rt.shape != rng.shape:
                raise ValueError(f"range_t_s has shape {rt.shape} but ranges_m has {rng.shape}")
        out = update_teams(self._state, self._prm, idx, np.ascontiguousarray(pos), np.ascontiguousarray(rng), t, sm,
                           rt, np.full(k_n, JUMP_TEST, dtype=np.int64))
        self.multi_start_teams += out.multi_start
        return BatchEstimate(idx, out.position_m, out.covariance, out.information, out.min_information_eig, out.health,
                             out.pairs_used, out.agents_used, out.velocity_mps if self.params.velocity else None)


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
