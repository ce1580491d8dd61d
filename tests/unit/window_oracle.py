"""Test oracle: the window estimator as it was before its compiled kernel (issue 10 part 3), numpy calls
and BLAS/LAPACK, kept verbatim (``groundstation/core/window_estimator.py`` at ``819ad4b``) so that
``test_window_kernel.py`` can bound the kernel's difference from it. Not used by the package.

Sliding-window range-only estimator with jump detection. Pure numpy, no I/O.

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

Frames and units: world xy [m], time [s], ranges [m].
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from groundstation.core.estimator import Estimate, EstimateHealth, TpeParams, TpeState, eig_pinv_2x2, tpe_update
from groundstation.core.window_estimator import WindowParams, circle_intersections

FloatArray = NDArray[np.float64]


@dataclass
class _Obs:
    t_s: float
    positions_m: FloatArray  # (N, 2), only agents with a valid range
    ranges_m: FloatArray  # (N,)
    sigma_m: float
    range_t_s: FloatArray | None = None  # (N,) each range's measurement time [s]; None: all at t_s

    def __post_init__(self) -> None:
        self.t_arr = np.full(len(self.ranges_m), self.t_s) if self.range_t_s is None else self.range_t_s
        self.w_arr = np.full(len(self.ranges_m), 1.0 / self.sigma_m)


class NumpyWindowEstimator:
    """Stateful sliding-window estimator; same interface as :class:`groundstation.core.estimator.PaperTpe`."""

    name = "window"

    def __init__(self, params: WindowParams, s_hat0_m: tuple[float, float] = (0.0, 0.0),
                 tpe: TpeParams | None = None) -> None:
        self.params = params
        self.s_m = np.array(s_hat0_m, dtype=float)
        self.v_mps = np.zeros(2)
        self.t_s: float | None = None
        self._obs: deque[_Obs] = deque(maxlen=max(2, params.window_ticks))
        self._tpe_params = tpe or TpeParams()
        self._tpe = TpeState.initial(self._tpe_params, s_hat0_m)
        self.jumps_detected = 0
        self._mirror_m: FloatArray | None = None
        self._stacked: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None
        self._since_jump = 0
        self.last: Estimate | None = None
        self.last_jump = False

    @property
    def position_m(self) -> FloatArray:
        return self.s_m

    @property
    def mirror_m(self) -> FloatArray | None:
        """While ambiguous, the other (mirror-image) solution [m, world xy]; else None."""
        return None if self._mirror_m is None else self._mirror_m.copy()

    # ------------------------------------------------------------------ model
    def _stack(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The window as arrays: positions (M, 2), ranges (M,), times (M,), weights 1/sigma (M,)."""
        if self._stacked is None:
            obs = list(self._obs)
            self._stacked = (
                np.vstack([o.positions_m for o in obs]),
                np.concatenate([o.ranges_m for o in obs]),
                np.concatenate([o.t_arr for o in obs]),
                np.concatenate([o.w_arr for o in obs]),
            )
        return self._stacked

    def _residuals(self, s: FloatArray, v: FloatArray, t_now: float) -> tuple[FloatArray, FloatArray]:
        """Stacked whitened residuals (M,) and Jacobian (M, 4) w.r.t. (s, v) over the window."""
        if not self._obs:
            return np.zeros(0), np.zeros((0, 4))
        X, D, T, W = self._stack()
        dt = T - t_now
        diff = s[None, :] + dt[:, None] * v[None, :] - X
        dist = np.maximum(np.sqrt(np.einsum("ij,ij->i", diff, diff)), 1e-9)
        u = diff / dist[:, None]
        # residual r = (d - dist) w; d(dist)/ds = u, d(dist)/dv = u dt
        J = np.empty((len(D), 4))
        J[:, :2] = -u * W[:, None]
        J[:, 2:] = J[:, :2] * dt[:, None]
        return (D - dist) * W, J

    def _solve(self, s0: FloatArray, v_prior: FloatArray, t_now: float,
               fit_v: bool) -> tuple[FloatArray, FloatArray, float, FloatArray]:
        """Gauss-Newton from ``s0``; returns (s, v, cost, J): the chi-square at the end and the
        Jacobian of the last evaluation (for the Fisher information)."""
        p = self.params
        s, v = s0.copy(), v_prior.copy()
        wv2 = 1.0 / (p.sigma_v_mps * p.sigma_v_mps)
        cost = math.inf
        n = math.inf
        J = np.zeros((0, 4))
        for _ in range(p.iterations):
            r, J = self._residuals(s, v, t_now)
            dv = v - v_prior
            cost = float(r @ r) + (wv2 * float(dv @ dv) if fit_v else 0.0)
            if fit_v:
                # normal equations with the prior on v: residual (v_prior - v) / sigma_v
                H = J.T @ J
                H[2, 2] += wv2
                H[3, 3] += wv2
                g = J.T @ r
                g[2:] += wv2 * dv
            else:
                J2 = J[:, :2]
                H, g = J2.T @ J2, J2.T @ r
            H[np.diag_indices_from(H)] += 1e-9
            try:
                step = -np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                break
            # damp huge steps (far-off starts): at most 2 m per iteration
            n = float(math.hypot(step[0], step[1]))
            if n > 2.0:
                step = step * (2.0 / n)
            s = s + step[:2]
            if fit_v:
                v = v + step[2:]
            if n < 1e-6:
                break
        if n > 1e-4:  # the last step moved: the cost of where it ended
            r, J = self._residuals(s, v, t_now)
            dv = v - v_prior
            cost = float(r @ r) + (wv2 * float(dv @ dv) if fit_v else 0.0)
        return s, v, cost, J

    # ------------------------------------------------------------------ update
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
        p = self.params
        positions_m = np.asarray(positions_m, dtype=float).reshape(-1, 2)
        ranges_m = np.asarray(ranges_m, dtype=float).reshape(-1)
        t = float(t_s) if t_s is not None else (self.t_s + 1.0 if self.t_s is not None else 0.0)
        valid = np.isfinite(ranges_m) & np.all(np.isfinite(positions_m), axis=1)
        times = None
        if range_t_s is not None:
            times = np.asarray(range_t_s, dtype=float).reshape(-1)
            if times.shape != ranges_m.shape:
                raise ValueError(f"range_t_s has {times.shape[0]} entries but ranges_m has {ranges_m.shape[0]}")
            times = np.minimum(np.where(np.isfinite(times), times, t), t)
        self._tpe, tpe_est = tpe_update(self._tpe, positions_m, ranges_m, self._tpe_params)
        sig = max(p.sigma_m, float(sigma_m or 0.0))
        dt = 0.0 if self.t_s is None else t - self.t_s
        s_pred = self.s_m + self.v_mps * dt
        self.last_jump = False
        if not valid.any():
            if self._mirror_m is not None:
                self._mirror_m = self._mirror_m + self.v_mps * dt
            # nothing new: propagate the prediction; the window is counted in ticks, so an empty
            # tick pushes out the oldest observation and the information (the health figure) falls
            self.s_m, self.t_s = s_pred, t
            if len(self._obs) > 1:
                self._obs.popleft()
                self._stacked = None
            return self._estimate(t, EstimateHealth.NO_DATA, ())
        ob = _Obs(t, positions_m[valid], ranges_m[valid], sig, None if times is None else times[valid])
        # innovation test against the prediction of every live hypothesis (the best and, while
        # ambiguous, its mirror image), each range at its own time: a jump only when none of
        # them explains the new ranges
        if self._obs and jump is not False:
            hyps = [s_pred] + ([self._mirror_m + self.v_mps * dt] if self._mirror_m is not None else [])
            back_s = (ob.t_arr - t)[:, None]  # <= 0: how long before t each range was taken
            nis_min, res_max = math.inf, math.inf
            for h in hyps:
                pred_d = np.sqrt(np.sum((h[None, :] + back_s * self.v_mps[None, :] - ob.positions_m) ** 2, axis=1))
                res = ob.ranges_m - pred_d
                nis = float(np.sum(res * res)) / (sig * sig)
                if nis < nis_min:
                    nis_min, res_max = nis, float(np.max(np.abs(res)))
            if jump or (nis_min > p.jump_gate * len(ob.ranges_m) and res_max > p.jump_min_m):
                self._obs.clear()
                self._since_jump = 0
                self.jumps_detected += 1
                self.last_jump = True
        self._obs.append(ob)
        self._stacked = None
        self._since_jump += 1
        # starts: prediction, circle intersections of the newest tick, the linear TPE solution
        starts = [s_pred]
        # Several starts only while a mirror image can still fit: after a jump (until the window
        # has refilled) or while ambiguous; otherwise the warm start is already in the right basin.
        if self._mirror_m is not None or self._since_jump < p.window_ticks:
            if self._mirror_m is not None:
                starts.append(self._mirror_m + self.v_mps * dt)
            if ob.positions_m.shape[0] >= 2:
                i, j = self._widest_pair(ob.positions_m)
                ahead = self.v_mps * (t - float(max(ob.t_arr[i], ob.t_arr[j])))  # late ranges: carried to t
                starts += [c + ahead for c in circle_intersections(ob.positions_m[i], ob.ranges_m[i],
                                                                   ob.positions_m[j], ob.ranges_m[j])]
            starts.append(tpe_est.position_m)
        fit_v = p.velocity and len(self._obs) >= 3
        v_prior = self.v_mps
        sols = [self._solve(s0, v_prior, t, fit_v) for s0 in starts]
        sols.sort(key=lambda x: x[2])
        best = sols[0]
        self._mirror_m = None
        # another, distinct solution that fits (almost) as well: the mirror image
        for other in sols[1:]:
            if float(np.linalg.norm(other[0] - best[0])) > 3 * sig + 0.05:
                if other[2] - best[2] < p.ambiguity_chi2:
                    self._mirror_m = other[0]
                break
        self.s_m, self.v_mps, self.t_s = best[0], best[1], t
        health = EstimateHealth.AMBIGUOUS if self._mirror_m is not None else EstimateHealth.OK
        used = tuple(int(k) for k in np.flatnonzero(valid))
        return self._estimate(t, health, used, best[3])

    @staticmethod
    def _widest_pair(pos: FloatArray) -> tuple[int, int]:
        best, pair = -1.0, (0, 1)
        for a in range(pos.shape[0]):
            for b in range(a + 1, pos.shape[0]):
                d = float(np.sum((pos[a] - pos[b]) ** 2))
                if d > best:
                    best, pair = d, (a, b)
        return pair

    def _estimate(self, t: float, health: EstimateHealth, used: tuple[int, ...],
                  J: FloatArray | None = None) -> Estimate:
        p = self.params
        if J is None and self._obs:
            _, J = self._residuals(self.s_m, self.v_mps, t)
        info = J[:, :2].T @ J[:, :2] if J is not None and len(J) else np.zeros((2, 2))
        eig, cov = eig_pinv_2x2(info)
        min_eig = float(max(eig[0], 0.0)) if math.isfinite(float(eig[0])) else 0.0
        if health is EstimateHealth.OK and min_eig < p.excitation_threshold_m2:
            health = EstimateHealth.UNEXCITED
        shown = self.s_m if self._mirror_m is None else 0.5 * (self.s_m + self._mirror_m)
        self.last = Estimate(position_m=shown.copy(), covariance=cov, information=info, min_information_eig=min_eig,
                             health=health, pairs_used=max(0, len(used) - 1), agents_used=used,
                             velocity_mps=self.v_mps.copy() if p.velocity else None)
        return self.last
