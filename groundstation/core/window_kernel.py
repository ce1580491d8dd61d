"""The window estimator's update as one compiled kernel (numba), for one team or many. Pure, no I/O.

:class:`groundstation.core.window_estimator.WindowEstimator` (one team) and
:class:`groundstation.core.batch_window.BatchWindowEstimator` (N teams) both hold their state in a
:class:`WindowState` (packed arrays, one row per team) and call :func:`update_teams`, a compiled
loop over the teams due that runs the same per-team kernel (``_update_team``) on each row: the two
agree to the last bit by construction, whatever the number of teams or their padding.

The model, the branches and the arithmetic are the window estimator's (its module docstring): the
paper's TPE step that gives one start, the innovation (jump) test against every live hypothesis,
Gauss-Newton from several starts on the range residuals over the window, the mirror-image
(ambiguity) test, the Fisher information and its 2x2 eigen/pseudo-inverse for the health. The sums
run in window order in plain loops, and the small solves are Gaussian elimination with partial
pivoting written out here (numba's ``np.linalg`` would need scipy): the results agree with the
former numpy implementation (BLAS sums, LAPACK solves) to ~1e-12 m on well-conditioned fits, not to
the last bit (``tests/unit/test_window_kernel.py`` bounds it against that implementation).

Compilation: numba is imported, and the kernel compiled, at the first :func:`kernel` call (an
estimator's construction warms it), never at import. ``cache=True`` keeps the machine code next to
this file (``groundstation/core/__pycache__``, an editable install's source tree) or, where that is
not writable, in numba's user-wide cache (``NUMBA_CACHE_DIR``, else ``~/.cache/numba``); with no
writable place at all it compiles in memory in each process (a warning says so).

Layout of a team's window: ``W = max(2, window_ticks)`` slots, oldest first, ``count`` of them live;
slot ``j`` holds ``nrows[j]`` ranges (the tick's valid ones, in agent order) in its first rows of
``A`` (the agents per team, :meth:`WindowState.widen` grows it), their common weight ``1/sigma``.

Frames and units: world xy [m], time [s], ranges [m].
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from groundstation.core.estimator import MAX_REGRESSOR_M2, EstimateHealth, TpeParams
from groundstation.core.jit import compile_in_place

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

HEALTHS: tuple[EstimateHealth, ...] = (EstimateHealth.OK, EstimateHealth.UNEXCITED, EstimateHealth.NO_BASELINE,
                                       EstimateHealth.NO_DATA, EstimateHealth.AMBIGUOUS)
"""The kernel's health codes index this tuple."""
H_OK, H_UNEXCITED, H_NO_BASELINE, H_NO_DATA, H_AMBIGUOUS = range(5)

# the parameter vector (float64): WindowParams and TpeParams packed
(P_WINDOW_TICKS, P_SIGMA, P_WV2, P_GATE, P_JUMP_MIN, P_AMB, P_ITERS, P_VELOCITY, P_EXC, P_G1, P_G2,
 P_MIN_BASE) = range(12)
N_PARAMS = 12
# float state per team: s (2), v (2), t (NaN before the first update), mirror (2), TPE s_hat (2), TPE information (4)
F_S, F_V, F_T, F_M, F_TS, F_TI = 0, 2, 4, 5, 7, 9
N_FLOAT = 13
# integer state per team: mirror live (0/1), ticks since the segment started, jumps, last update a jump (0/1),
# live slots of the window
I_HAS_M, I_SINCE, I_JUMPS, I_LAST_JUMP, I_COUNT = range(5)
N_INT = 5
JUMP_TEST, JUMP_NO, JUMP_YES = -1, 0, 1
"""``update_teams``' ``jump`` codes: the innovation test decides, a caller found no jump, a caller found one."""


def params_vector(window_ticks: int, sigma_m: float, sigma_v_mps: float, jump_gate: float, jump_min_m: float,
                  ambiguity_chi2: float, iterations: int, velocity: bool, excitation_threshold_m2: float,
                  tpe: TpeParams) -> FloatArray:
    """The kernel's parameter vector from the window estimator's parameters (``WindowParams``' fields) and the
    TPE's (its start). ``sigma_v_mps`` must be > 0 (it weighs the velocity prior)."""
    if not sigma_v_mps > 0.0:
        raise ValueError(f"sigma_v_mps must be > 0, got {sigma_v_mps}")
    out = np.zeros(N_PARAMS)
    out[P_WINDOW_TICKS], out[P_SIGMA], out[P_WV2] = window_ticks, sigma_m, 1.0 / (sigma_v_mps * sigma_v_mps)
    out[P_GATE], out[P_JUMP_MIN], out[P_AMB] = jump_gate, jump_min_m, ambiguity_chi2
    out[P_ITERS], out[P_VELOCITY], out[P_EXC] = iterations, 1.0 if velocity else 0.0, excitation_threshold_m2
    out[P_G1], out[P_G2], out[P_MIN_BASE] = tpe.gamma1, tpe.gamma2, tpe.min_baseline_m
    return out


class WindowState:
    """The packed state of N teams of up to A agents (row i: team i); see the module docstring for the window.

    fs (N, 13) float, ist (N, 5) int64 (the F_* / I_* columns), X (N, W, A, 2) agent positions [m],
    D (N, W, A) ranges [m], T (N, W, A) range times [s], WS (N, W) slot weights 1/sigma [1/m],
    NR (N, W) int64 ranges per slot.
    """

    def __init__(self, s_hat0_m: FloatArray, n_agents: int, window_slots: int, tpe: TpeParams) -> None:
        s0 = np.asarray(s_hat0_m, dtype=np.float64).reshape(-1, 2)
        if n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {n_agents}")
        n, a, w = s0.shape[0], n_agents, window_slots
        self.n_agents = a
        self.fs = np.zeros((n, N_FLOAT))
        self.fs[:, F_S:F_S + 2] = s0
        self.fs[:, F_T] = np.nan
        self.fs[:, F_TS:F_TS + 2] = s0
        self.fs[:, F_TI:F_TI + 4] = tpe.information0().reshape(4)
        self.ist = np.zeros((n, N_INT), dtype=np.int64)
        self.X = np.zeros((n, w, a, 2))
        self.D = np.zeros((n, w, a))
        self.T = np.zeros((n, w, a))
        self.WS = np.zeros((n, w))
        self.NR = np.zeros((n, w), dtype=np.int64)

    def widen(self, n_agents: int) -> None:
        """Room for ``n_agents`` agents per team (never narrows): the window's rows are compacted per slot, so
        the added columns are never read and the results do not change."""
        if n_agents <= self.n_agents:
            return
        extra = n_agents - self.n_agents
        n, w = self.WS.shape
        self.X = np.concatenate([self.X, np.zeros((n, w, extra, 2))], axis=2)
        self.D = np.concatenate([self.D, np.zeros((n, w, extra))], axis=2)
        self.T = np.concatenate([self.T, np.zeros((n, w, extra))], axis=2)
        self.n_agents = n_agents


class Outputs:
    """The estimates of K team updates (row k: the k-th team index passed): shown position (K, 2) [m],
    covariance and information (K, 2, 2), smallest information eigenvalue (K,), health code (K,) into
    :data:`HEALTHS`, pairs used (K,), agents used (K, A) bool, velocity (K, 2) [m/s], and how many of the
    updates took the several-start branch."""

    def __init__(self, k_n: int, a_n: int) -> None:
        self.position_m = np.zeros((k_n, 2))
        self.covariance = np.zeros((k_n, 2, 2))
        self.information = np.zeros((k_n, 2, 2))
        self.min_information_eig = np.zeros(k_n)
        self.health = np.zeros(k_n, dtype=np.int64)
        self.pairs_used = np.zeros(k_n, dtype=np.int64)
        self.agents_used = np.zeros((k_n, a_n), dtype=np.bool_)
        self.velocity_mps = np.zeros((k_n, 2))
        self.multi_start = 0


def update_teams(state: WindowState, prm: FloatArray, idx: IntArray, pos: FloatArray, rng: FloatArray,
                 t: FloatArray, sigma: FloatArray, range_t: FloatArray, jump: IntArray) -> Outputs:
    """One update of the teams ``idx`` (K, unique rows of ``state``), in place: positions (K, A, 2) [m], ranges
    (K, A) [m] (NaN: missing), times (K,) [s], range sigmas (K,) [m] (a floor below ``prm[P_SIGMA]``: 0 for
    none), each range's time (K, A) [s] (NaN: at the team's time; later than it: at it), ``jump`` (K,) codes
    :data:`JUMP_TEST` / :data:`JUMP_NO` / :data:`JUMP_YES`. A is ``state.n_agents`` (pad with NaN)."""
    out = Outputs(len(idx), state.n_agents)
    out.multi_start = int(kernel()(
        prm, idx, pos, rng, t, sigma, range_t, jump, state.fs, state.ist, state.X, state.D, state.T, state.WS,
        state.NR, out.position_m, out.covariance, out.information, out.min_information_eig, out.health,
        out.pairs_used, out.agents_used, out.velocity_mps))
    return out


# ---------------------------------------------------------------------------------------------------- the kernel
# Plain Python functions, compiled by kernel() (numba resolves the calls between them through this module's
# globals, which kernel() replaces by their compiled dispatchers).

def _eig_pinv_2x2(a: float, b: float, c: float, out: FloatArray) -> tuple[float, float]:
    """Eigenvalues (lo, hi) of the symmetric 2x2 [[a, b], [b, c]] and its pseudo-inverse on the subspace
    whose eigenvalues exceed 1e-12 * hi, into ``out`` (2, 2): ``estimator.eig_pinv_2x2``'s closed form."""
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
        out[:, :] = 0.0
        return math.nan, math.nan
    half_tr, half_diff = 0.5 * (a + c), 0.5 * (a - c)
    r = math.hypot(half_diff, b)
    lo, hi = half_tr - r, half_tr + r
    if hi <= 0.0:
        out[:, :] = 0.0
        return lo, hi
    if lo > 1e-12 * hi:
        det = a * c - b * b
        if det > 0.0:
            out[0, 0], out[0, 1], out[1, 0], out[1, 1] = c / det, -b / det, -b / det, a / det
            return lo, hi
    if r == 0.0:
        vx, vy = 1.0, 0.0
    elif half_diff >= 0.0:
        vx, vy = half_diff + r, b
    else:
        vx, vy = b, r - half_diff
    k = 1.0 / (hi * (vx * vx + vy * vy))
    out[0, 0], out[0, 1], out[1, 0], out[1, 1] = vx * vx * k, vx * vy * k, vx * vy * k, vy * vy * k
    return lo, hi


def _solve(H: FloatArray, g: FloatArray, size: int, x: FloatArray) -> bool:
    """x = H^-1 g for the leading ``size`` x ``size`` block (Gaussian elimination with partial pivoting, on H
    and g in place); False when a pivot is exactly zero (singular, as LAPACK's ``gesv`` reports it)."""
    for c in range(size):
        p = c
        best = abs(H[c, c])
        for r in range(c + 1, size):
            if abs(H[r, c]) > best:
                best, p = abs(H[r, c]), r
        if H[p, c] == 0.0:
            return False
        if p != c:
            for k in range(c, size):
                H[c, k], H[p, k] = H[p, k], H[c, k]
            g[c], g[p] = g[p], g[c]
        for r in range(c + 1, size):
            f = H[r, c] / H[c, c]
            if f != 0.0:
                for k in range(c + 1, size):
                    H[r, k] -= f * H[c, k]
                g[r] -= f * g[c]
    for c in range(size - 1, -1, -1):
        acc = g[c]
        for k in range(c + 1, size):
            acc -= H[c, k] * x[k]
        x[c] = acc / H[c, c]
    return True


def _evaluate(X: FloatArray, D: FloatArray, T: FloatArray, WS: FloatArray, NR: IntArray, count: int,
              s0: float, s1: float, v0: float, v1: float, t_now: float, H: FloatArray, g: FloatArray) -> float:
    """Over the window's live rows: the whitened residuals' sum of squares (returned), ``H = J^T J`` (4, 4) and
    ``g = J^T r`` (4,) with J the residuals' Jacobian w.r.t. (s, v); residual ``r = (d - |x - s - v dt|) w``."""
    H[:, :] = 0.0
    g[:] = 0.0
    rr = 0.0
    for j in range(count):
        w = WS[j]
        for a in range(NR[j]):
            dt = T[j, a] - t_now
            dx = s0 + dt * v0 - X[j, a, 0]
            dy = s1 + dt * v1 - X[j, a, 1]
            dist = max(math.sqrt(dx * dx + dy * dy), 1e-9)
            r = (D[j, a] - dist) * w
            j0 = -(dx / dist) * w
            j1 = -(dy / dist) * w
            j2 = j0 * dt
            j3 = j1 * dt
            rr += r * r
            H[0, 0] += j0 * j0
            H[0, 1] += j0 * j1
            H[0, 2] += j0 * j2
            H[0, 3] += j0 * j3
            H[1, 1] += j1 * j1
            H[1, 2] += j1 * j2
            H[1, 3] += j1 * j3
            H[2, 2] += j2 * j2
            H[2, 3] += j2 * j3
            H[3, 3] += j3 * j3
            g[0] += j0 * r
            g[1] += j1 * r
            g[2] += j2 * r
            g[3] += j3 * r
    H[1, 0], H[2, 0], H[3, 0], H[2, 1], H[3, 1], H[3, 2] = H[0, 1], H[0, 2], H[0, 3], H[1, 2], H[1, 3], H[2, 3]
    return rr


def _gauss_newton(X: FloatArray, D: FloatArray, T: FloatArray, WS: FloatArray, NR: IntArray, count: int,
                  start0: float, start1: float, vp0: float, vp1: float, t_now: float, fit_v: bool, iters: int,
                  wv2: float, sol: FloatArray, info: FloatArray) -> None:
    """Gauss-Newton from ``start`` with the velocity prior ``vp``: ``sol`` = (s0, s1, v0, v1, cost) with the cost
    the chi-square where it ended, ``info`` the 2x2 ``J_s^T J_s`` of the last evaluation (the Fisher
    information of s). Steps longer than 2 m are cut to 2 m (far-off starts)."""
    H = np.empty((4, 4))
    g = np.empty(4)
    step = np.zeros(4)
    s0, s1, v0, v1 = start0, start1, vp0, vp1
    cost = math.inf
    n = math.inf
    info[:, :] = 0.0
    size = 4 if fit_v else 2
    for _ in range(iters):
        rr = _evaluate(X, D, T, WS, NR, count, s0, s1, v0, v1, t_now, H, g)
        dv0, dv1 = v0 - vp0, v1 - vp1
        cost = rr + (wv2 * (dv0 * dv0 + dv1 * dv1) if fit_v else 0.0)
        info[0, 0], info[0, 1], info[1, 0], info[1, 1] = H[0, 0], H[0, 1], H[1, 0], H[1, 1]
        if fit_v:  # the normal equations with the prior on v: residual (v_prior - v) / sigma_v
            H[2, 2] += wv2
            H[3, 3] += wv2
            g[2] += wv2 * dv0
            g[3] += wv2 * dv1
        for d in range(size):
            H[d, d] += 1e-9
        if not _solve(H, g, size, step):
            break
        st0, st1, st2, st3 = -step[0], -step[1], -step[2], -step[3]
        n = math.hypot(st0, st1)
        if n > 2.0:  # damp huge steps (far-off starts): at most 2 m per iteration
            f = 2.0 / n
            st0, st1, st2, st3 = st0 * f, st1 * f, st2 * f, st3 * f
        s0 += st0
        s1 += st1
        if fit_v:
            v0 += st2
            v1 += st3
        if n < 1e-6:
            break
    if n > 1e-4:  # the last step moved: the cost (and information) of where it ended
        rr = _evaluate(X, D, T, WS, NR, count, s0, s1, v0, v1, t_now, H, g)
        dv0, dv1 = v0 - vp0, v1 - vp1
        cost = rr + (wv2 * (dv0 * dv0 + dv1 * dv1) if fit_v else 0.0)
        info[0, 0], info[0, 1], info[1, 0], info[1, 1] = H[0, 0], H[0, 1], H[1, 0], H[1, 1]
    sol[0], sol[1], sol[2], sol[3], sol[4] = s0, s1, v0, v1, cost


def _tpe_step(prm: FloatArray, pos: FloatArray, rng: FloatArray, valid: BoolArray, a_n: int, f: FloatArray
              ) -> None:
    """The paper's RLS step (``estimator.tpe_update``) on the team's TPE state in ``f`` (s_hat, information),
    every pair of valid agents in index order; a step that gives non-finite figures is not taken. The gain is
    the standard RLS form, not the paper's eq. (7) as printed (an index typo there): see
    :mod:`groundstation.core.estimator`."""
    g1, g2, min_base = prm[P_G1], prm[P_G2], prm[P_MIN_BASE]
    i00, i01, i10, i11 = g1 * f[F_TI], g1 * f[F_TI + 1], g1 * f[F_TI + 2], g1 * f[F_TI + 3]
    sx, sy = f[F_TS], f[F_TS + 1]
    p00 = p01 = p11 = 0.0
    q0 = q1 = 0.0
    n_pairs = 0
    for i in range(a_n):
        if not valid[i]:
            continue
        for j in range(i + 1, a_n):
            if not valid[j]:
                continue
            px, py = pos[i, 0] - pos[j, 0], pos[i, 1] - pos[j, 1]
            pp = px * px + py * py
            varpi = px * pos[j, 0] + py * pos[j, 1] + 0.5 * (pp + (rng[j] - rng[i]) * (rng[j] + rng[i]))
            if math.hypot(px, py) < min_base or not math.isfinite(varpi) or not pp < MAX_REGRESSOR_M2:
                continue
            n_pairs += 1
            p00 += px * px
            p01 += px * py
            p11 += py * py
            innov = varpi - (px * sx + py * sy)
            q0 += px * innov
            q1 += py * innov
    if n_pairs:
        n00, n01, n10, n11 = i00 + p00 / g2, i01 + p01 / g2, i10 + p01 / g2, i11 + p11 / g2
        n01 = n10 = 0.5 * (n01 + n10)
        pinv = np.empty((2, 2))
        _eig_pinv_2x2(n00, n01, n11, pinv)
        nsx = sx + (pinv[0, 0] * q0 + pinv[0, 1] * q1) / g2
        nsy = sy + (pinv[1, 0] * q0 + pinv[1, 1] * q1) / g2
        if (math.isfinite(n00) and math.isfinite(n01) and math.isfinite(n11) and math.isfinite(nsx)
                and math.isfinite(nsy)):
            i00, i01, i10, i11, sx, sy = n00, n01, n10, n11, nsx, nsy
    f[F_TI], f[F_TI + 1], f[F_TI + 2], f[F_TI + 3] = i00, i01, i10, i11
    f[F_TS], f[F_TS + 1] = sx, sy


def _shift_out_oldest(X: FloatArray, D: FloatArray, T: FloatArray, WS: FloatArray, NR: IntArray, count: int) -> None:
    """Slots 1..count-1 move down by one (the oldest leaves the window)."""
    for j in range(count - 1):
        for a in range(NR[j + 1]):
            X[j, a, 0], X[j, a, 1] = X[j + 1, a, 0], X[j + 1, a, 1]
            D[j, a], T[j, a] = D[j + 1, a], T[j + 1, a]
        WS[j], NR[j] = WS[j + 1], NR[j + 1]


def _finish(prm: FloatArray, info: FloatArray, health: int, f: FloatArray, has_m: bool, k: int, o_pos: FloatArray,
            o_cov: FloatArray, o_info: FloatArray, o_eig: FloatArray, o_health: IntArray, o_vel: FloatArray) -> None:
    """Row k of the outputs from the information ``info`` (2, 2) and the team's state ``f``."""
    o_info[k, 0, 0], o_info[k, 0, 1], o_info[k, 1, 0], o_info[k, 1, 1] = info[0, 0], info[0, 1], info[1, 0], info[1, 1]
    lo, _ = _eig_pinv_2x2(info[0, 0], 0.5 * (info[0, 1] + info[1, 0]), info[1, 1], o_cov[k])
    min_eig = max(lo, 0.0) if math.isfinite(lo) else 0.0
    if health == H_OK and min_eig < prm[P_EXC]:
        health = H_UNEXCITED
    o_eig[k], o_health[k] = min_eig, health
    if has_m:
        o_pos[k, 0], o_pos[k, 1] = 0.5 * (f[F_S] + f[F_M]), 0.5 * (f[F_S + 1] + f[F_M + 1])
    else:
        o_pos[k, 0], o_pos[k, 1] = f[F_S], f[F_S + 1]
    o_vel[k, 0], o_vel[k, 1] = f[F_V], f[F_V + 1]


def _update_team(prm: FloatArray, k: int, pos: FloatArray, rng: FloatArray, t: float, sigma_in: float,
                 range_t: FloatArray, jump: int, f: FloatArray, ist: IntArray, X: FloatArray, D: FloatArray,
                 T: FloatArray, WS: FloatArray, NR: IntArray, o_pos: FloatArray, o_cov: FloatArray,
                 o_info: FloatArray, o_eig: FloatArray, o_health: IntArray, o_pairs: IntArray, o_used: BoolArray,
                 o_vel: FloatArray) -> bool:
    """One team's update (``WindowEstimator.update``'s steps) on its state row (``f``, ``ist``, the window) and
    its inputs (``pos`` (A, 2), ``rng`` (A,), ``range_t`` (A,)), writing output row k; True when it took the
    several-start branch."""
    a_n = rng.shape[0]
    w_n = WS.shape[0]
    valid = np.empty(a_n, dtype=np.bool_)
    nv = 0
    for a in range(a_n):
        valid[a] = math.isfinite(rng[a]) and math.isfinite(pos[a, 0]) and math.isfinite(pos[a, 1])
        nv += valid[a]
    _tpe_step(prm, pos, rng, valid, a_n, f)
    sig = sigma_in if sigma_in > prm[P_SIGMA] else prm[P_SIGMA]
    t_prev = f[F_T]
    dt = 0.0 if math.isnan(t_prev) else t - t_prev
    v0, v1 = f[F_V], f[F_V + 1]
    sp0, sp1 = f[F_S] + v0 * dt, f[F_S + 1] + v1 * dt
    has_m = ist[I_HAS_M] != 0
    mp0, mp1 = f[F_M] + v0 * dt, f[F_M + 1] + v1 * dt
    ist[I_LAST_JUMP] = 0
    count = ist[I_COUNT]
    info = np.zeros((2, 2))
    H = np.empty((4, 4))
    g = np.empty(4)
    if nv == 0:
        # nothing new: propagate; the window is counted in ticks, so the oldest observation leaves it
        if has_m:
            f[F_M], f[F_M + 1] = mp0, mp1
        f[F_S], f[F_S + 1], f[F_T] = sp0, sp1, t
        if count > 1:
            _shift_out_oldest(X, D, T, WS, NR, count)
            count -= 1
            ist[I_COUNT] = count
        if count > 0:
            _evaluate(X, D, T, WS, NR, count, sp0, sp1, v0, v1, t, H, g)
            info[0, 0], info[0, 1], info[1, 0], info[1, 1] = H[0, 0], H[0, 1], H[1, 0], H[1, 1]
        for a in range(a_n):
            o_used[k, a] = False
        o_pairs[k] = 0
        _finish(prm, info, H_NO_DATA, f, has_m, k, o_pos, o_cov, o_info, o_eig, o_health, o_vel)
        return False
    # the tick's valid ranges, compacted, with each range's time (none later than t)
    ox = np.empty((nv, 2))
    od = np.empty(nv)
    ot = np.empty(nv)
    m = 0
    for a in range(a_n):
        if valid[a]:
            ox[m, 0], ox[m, 1], od[m] = pos[a, 0], pos[a, 1], rng[a]
            rt = range_t[a]
            ot[m] = t if not math.isfinite(rt) else min(rt, t)
            m += 1
    # innovation test against every live hypothesis (the best and, while ambiguous, its mirror image), each
    # range at its own time: a jump only when none of them explains the new ranges
    if count > 0 and jump != JUMP_NO:
        nis_min, res_max = math.inf, math.inf
        for hyp in range(2 if has_m else 1):
            h0, h1 = (sp0, sp1) if hyp == 0 else (mp0, mp1)
            ss = 0.0
            mx = 0.0
            for q in range(nv):
                back = ot[q] - t
                ex = h0 + back * v0 - ox[q, 0]
                ey = h1 + back * v1 - ox[q, 1]
                res = od[q] - math.sqrt(ex * ex + ey * ey)
                ss += res * res
                mx = max(mx, abs(res))
            nis = ss / (sig * sig)
            if nis < nis_min:
                nis_min, res_max = nis, mx
        if jump == JUMP_YES or (nis_min > prm[P_GATE] * nv and res_max > prm[P_JUMP_MIN]):
            count = 0
            ist[I_SINCE] = 0
            ist[I_JUMPS] += 1
            ist[I_LAST_JUMP] = 1
    # append the tick (a full window drops its oldest)
    if count == w_n:
        _shift_out_oldest(X, D, T, WS, NR, count)
        count -= 1
    for q in range(nv):
        X[count, q, 0], X[count, q, 1], D[count, q], T[count, q] = ox[q, 0], ox[q, 1], od[q], ot[q]
    WS[count], NR[count] = 1.0 / sig, nv
    count += 1
    ist[I_COUNT] = count
    ist[I_SINCE] += 1
    # starts: the prediction; after a jump (until the window has refilled) or while ambiguous also the mirror,
    # the circle intersections of the newest tick's widest pair (late ranges carried to t), the TPE's solution
    starts = np.empty((5, 2))
    starts[0, 0], starts[0, 1] = sp0, sp1
    n_s = 1
    multi = has_m or ist[I_SINCE] < prm[P_WINDOW_TICKS]
    if multi:
        if has_m:
            starts[n_s, 0], starts[n_s, 1] = mp0, mp1
            n_s += 1
        if nv >= 2:
            best_d, pi, pj = -1.0, 0, 1
            for a in range(nv):
                for b in range(a + 1, nv):
                    ddx, ddy = ox[a, 0] - ox[b, 0], ox[a, 1] - ox[b, 1]
                    d2 = ddx * ddx + ddy * ddy
                    if d2 > best_d:
                        best_d, pi, pj = d2, a, b
            back = t - max(ot[pi], ot[pj])
            ah0, ah1 = v0 * back, v1 * back
            c10, c11, r1 = ox[pi, 0], ox[pi, 1], od[pi]
            e0, e1 = ox[pj, 0] - c10, ox[pj, 1] - c11
            d = math.hypot(e0, e1)
            if not d < 1e-9:
                aa = (r1 * r1 - od[pj] * od[pj] + d * d) / (2 * d)
                h2 = r1 * r1 - aa * aa
                e0, e1 = e0 / d, e1 / d
                b0, b1 = c10 + aa * e0, c11 + aa * e1
                if h2 <= 0:
                    starts[n_s, 0], starts[n_s, 1] = b0 + ah0, b1 + ah1
                    n_s += 1
                else:
                    hh = math.sqrt(h2)
                    starts[n_s, 0], starts[n_s, 1] = b0 + hh * -e1 + ah0, b1 + hh * e0 + ah1
                    starts[n_s + 1, 0], starts[n_s + 1, 1] = b0 - hh * -e1 + ah0, b1 - hh * e0 + ah1
                    n_s += 2
        starts[n_s, 0], starts[n_s, 1] = f[F_TS], f[F_TS + 1]
        n_s += 1
    fit_v = prm[P_VELOCITY] != 0.0 and count >= 3
    iters = int(prm[P_ITERS])
    sols = np.empty((n_s, 5))
    infos = np.empty((n_s, 2, 2))
    for q in range(n_s):
        _gauss_newton(X, D, T, WS, NR, count, starts[q, 0], starts[q, 1], v0, v1, t, fit_v, iters, prm[P_WV2],
                      sols[q], infos[q])
    # rank by cost, stable (the start order breaks ties; a NaN cost ranks last)
    order = np.arange(n_s)
    for q in range(1, n_s):
        o = order[q]
        c = sols[o, 4]
        r = q
        while r > 0 and (not math.isnan(c)) and (math.isnan(sols[order[r - 1], 4]) or c < sols[order[r - 1], 4]):
            order[r] = order[r - 1]
            r -= 1
        order[r] = o
    bq = order[0]
    # another, distinct solution that fits (almost) as well: the mirror image
    new_m = False
    for q in range(1, n_s):
        o = order[q]
        ddx, ddy = sols[o, 0] - sols[bq, 0], sols[o, 1] - sols[bq, 1]
        if math.sqrt(ddx * ddx + ddy * ddy) > 3 * sig + 0.05:
            if sols[o, 4] - sols[bq, 4] < prm[P_AMB]:
                new_m = True
                f[F_M], f[F_M + 1] = sols[o, 0], sols[o, 1]
            break
    if not new_m:
        f[F_M], f[F_M + 1] = 0.0, 0.0
    ist[I_HAS_M] = 1 if new_m else 0
    f[F_S], f[F_S + 1], f[F_V], f[F_V + 1], f[F_T] = sols[bq, 0], sols[bq, 1], sols[bq, 2], sols[bq, 3], t
    for a in range(a_n):
        o_used[k, a] = valid[a]
    o_pairs[k] = max(0, nv - 1)
    _finish(prm, infos[bq], H_AMBIGUOUS if new_m else H_OK, f, new_m, k, o_pos, o_cov, o_info, o_eig, o_health,
            o_vel)
    return multi


def _update_teams(prm: FloatArray, idx: IntArray, pos: FloatArray, rng: FloatArray, t: FloatArray,
                  sigma: FloatArray, range_t: FloatArray, jump: IntArray, fs: FloatArray, ist: IntArray,
                  X: FloatArray, D: FloatArray, T: FloatArray, WS: FloatArray, NR: IntArray, o_pos: FloatArray,
                  o_cov: FloatArray, o_info: FloatArray, o_eig: FloatArray, o_health: IntArray, o_pairs: IntArray,
                  o_used: BoolArray, o_vel: FloatArray) -> int:
    """``_update_team`` for every row of ``idx``, in order; returns how many took the several-start branch."""
    multi = 0
    for k in range(idx.shape[0]):
        i = idx[k]
        multi += _update_team(prm, k, pos[k], rng[k], t[k], sigma[k], range_t[k], jump[k], fs[i], ist[i], X[i],
                              D[i], T[i], WS[i], NR[i], o_pos, o_cov, o_info, o_eig, o_health, o_pairs, o_used,
                              o_vel)
    return multi


_JIT = ("_eig_pinv_2x2", "_solve", "_evaluate", "_gauss_newton", "_tpe_step", "_shift_out_oldest", "_finish",
        "_update_team", "_update_teams")
_compiled: Any = None


def kernel() -> Any:
    """The compiled ``_update_teams`` (numba imported and the module's kernel functions compiled, or loaded
    from numba's cache, on the first call; ~0.2 s from the cache, a few seconds cold)."""
    global _compiled
    if _compiled is None:
        jitted = compile_in_place(globals(), _JIT, "window kernel")
        _warm(jitted["_update_teams"])
        _compiled = jitted["_update_teams"]
    return _compiled


def _warm(fn: Any) -> None:
    """Compile (or load) the kernel for the argument types every caller passes: one update of a 1-team state."""
    st = WindowState(np.zeros((1, 2)), 2, 2, TpeParams())
    prm = params_vector(2, 0.01, 0.05, 30.0, 0.05, 9.0, 1, True, 1.0, TpeParams())
    o = Outputs(1, 2)
    fn(prm, np.zeros(1, dtype=np.int64), np.zeros((1, 2, 2)), np.full((1, 2), np.nan), np.zeros(1), np.zeros(1),
       np.full((1, 2), np.nan), np.full(1, JUMP_TEST, dtype=np.int64), st.fs, st.ist, st.X, st.D, st.T, st.WS,
       st.NR, o.position_m, o.covariance, o.information, o.min_information_eig, o.health, o.pairs_used,
       o.agents_used, o.velocity_mps)
