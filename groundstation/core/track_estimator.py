"""Tracking estimator with memory: a coordinated-turn EKF on the raw ranges, with the window
estimator for (re)acquisition. Pure numpy, no I/O.

The paper's target (eq. 3) drifts at a slowly turning velocity between jumps: in its example
``h(k) = 0.02 [cos 0.01k, sin 0.01k]`` m per tick, a constant speed and a constant turn rate.
The window estimator's constant-velocity model lags that turn (docs/architecture.md, the noise-free
floors) and its 16 ticks cannot average range noise along the axis the anti-synchronized baseline
sees only every few ticks. This estimator keeps a state over the whole time since the last jump,
and the drift (velocity, turn rate) across jumps:

    state  x = [s_x, s_y, v_x, v_y, w]   position [m], velocity [m/s], turn rate [rad/s]
    motion s(t + tau) = s + A(w, tau) v,  v(t + tau) = R(w tau) v                       (coordinated turn)
           A = [[sin(w tau), -(1 - cos(w tau))], [1 - cos(w tau), sin(w tau)]] / w
           plus white acceleration (``accel_psd_m2ps3``) and a random walk of w (``turn_psd_rad2ps3``)
    ranges d_i = |x_i - s| + n_i,  n_i ~ N(0, sigma^2)                                  (each range on its own)

an extended Kalman filter, iterated (Gauss-Newton on each update), each range used at its own
measurement time: a late range is filtered at the instant it was taken (the state is predicted
there, or, when it is older than the filter's state, the filter is rewound to its checkpoint before
that time and the buffered ranges after it are filtered again: ``history_s``), and the estimate
is the state predicted to the time asked for.

Jumps (an unknown displacement ``theta``): the hypothesis test is the EKF's own, the normalised
innovation squared of the new ranges against ``S = H P H^T + R``. Above ``jump_gate`` per range (and a
residual above ``jump_min_m``) the target jumped: the filter hands the position over to the
window estimator (told the jump, so it starts a new segment) for re-acquisition, with its several
starts and its mirror-image protection (``ambiguous`` while two mirror solutions fit), and keeps
the velocity and turn rate, which a jump does not change. Once the window estimator has reported
``ok`` for ``handover_ticks`` updates in a row, its position and covariance (scaled by
``window_cov_scale``, plus ``window_bias_m`` squared for its model's lag) start the filter's position
again. Between ``soft_gate`` and ``jump_gate`` the ranges are explained by a small jump the gate
does not catch: the position covariance grows by the largest residual squared before the update
(the jump hypothesis of a two-model filter, decided by the gate instead of mixed).

Health and covariance: ``Estimate.covariance`` is the filter's position covariance at the estimate's
time [m^2] (during re-acquisition, the window estimator's); ``information`` its inverse and
``min_information_eig`` the smallest eigenvalue [1/m^2] (``unexcited`` below
``excitation_threshold_m2``). docs/architecture.md reports how often the true error falls inside
its 95 % ellipse.

Frames and units: world xy [m], time [s] (any clock, as long as ranges and estimates share it),
ranges [m].
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from groundstation.core.estimator import Estimate, EstimateHealth, TpeParams, eig_pinv_2x2
from groundstation.core.window_estimator import WindowEstimator, WindowParams

FloatArray = NDArray[np.float64]

CHI2_95_2DOF = 5.991
"""The 95 % quantile of a chi-square with 2 degrees of freedom (the 95 % error ellipse of a 2-D Gaussian)."""


@dataclass(frozen=True)
class TrackParams:
    """Parameters of the tracking estimator (the range noise floor is the window's ``sigma_m``).

    accel_psd_m2ps3: power spectral density of the white acceleration on the drift [m^2/s^3].
    turn_psd_rad2ps3: power spectral density of the turn rate's random walk [rad^2/s^3].
    jump_gate: per range, the normalised innovation squared above which the target jumped.
    jump_min_m: a range residual below this never counts as a jump [m].
    soft_gate: per range, above this (and below ``jump_gate``) a small jump: the position
        covariance grows by the largest residual squared.
    handover_ticks: updates in a row the window estimator must report ``ok`` before it hands the
        position back to the filter after a jump.
    window_cov_scale: the window's position covariance is multiplied by this at the handover (its
        information treats the velocity as known).
    window_bias_m: added (squared) to the handed-over covariance: the window model's lag [m].
    velocity_sigma0_mps: standard deviation of the first velocity (the window's) [m/s].
    turn_sigma0_radps: standard deviation of the first turn rate (0) [rad/s].
    history_s: how far back a late range can still be filtered at its own time [s].
    iterations: Gauss-Newton iterations of each update.
    excitation_threshold_m2: smallest information eigenvalue [1/m^2] below which the estimate is
        ``unexcited``.
    drift_test_ticks, drift_test_z: the slow test for a jump the gate missed (one across the
        baseline moves the ranges only to second order, and shows only as the baseline turns): when
        the normalised innovations of the last ``drift_test_ticks`` updates sum beyond the chi-square
        quantile of ``drift_test_z`` standard normal deviates (3.72: 1e-4), the filter rewinds to its
        checkpoint before them, adds ``small_jump_sigma_m`` squared to the position variance there (a
        jump then) and filters them again.
    small_jump_sigma_m: that jump's standard deviation per axis [m].
    small_jump_velocity_sigma_mps, small_jump_turn_sigma_radps: added (squared) to the velocity's and
        the turn rate's variance there too: before the test fired, the filter had partly explained the
        jump by them.
    max_turn_radps: the turn rate is clamped to +- this [rad/s].
    jump_memory: how many past jumps (the displacement from the prediction to the re-acquired
        position) the filter remembers for its jump prior.
    jump_prior_min: past jumps needed before the prior is used to tell mirror images apart.
    mirror_odds: while the window estimator is ambiguous, the mirror image the jump prior favours by
        at least these odds is reported (``ok``, with the covariance of the two-point mixture);
        else the window's midpoint (``ambiguous``).
    """

    accel_psd_m2ps3: float = 1e-4
    turn_psd_rad2ps3: float = 1e-5
    jump_gate: float = 30.0
    jump_min_m: float = 0.05
    soft_gate: float = 12.0
    handover_ticks: int = 2
    window_cov_scale: float = 4.0
    window_bias_m: float = 0.02
    velocity_sigma0_mps: float = 0.1
    turn_sigma0_radps: float = 0.1
    history_s: float = 1.0
    iterations: int = 3
    excitation_threshold_m2: float = 1.0
    drift_test_ticks: int = 8
    drift_test_z: float = 3.72
    small_jump_sigma_m: float = 0.5
    small_jump_velocity_sigma_mps: float = 0.0
    small_jump_turn_sigma_radps: float = 0.0
    max_turn_radps: float = math.inf
    jump_memory: int = 50
    jump_prior_min: int = 3
    mirror_odds: float = 20.0


def ct_transition(x: FloatArray, tau_s: float) -> tuple[FloatArray, FloatArray]:
    """The coordinated-turn motion over ``tau_s`` [s]: the new state and its Jacobian (5x5)."""
    sx, sy, vx, vy, w = (float(a) for a in x)
    a = w * tau_s
    c, s = math.cos(a), math.sin(a)
    if abs(a) < 1e-5:  # series: sin(a)/w and (1 - cos a)/w and their w-derivatives near w = 0
        f1 = tau_s - w * w * tau_s ** 3 / 6.0
        f2 = w * tau_s * tau_s / 2.0
        df1 = -w * tau_s ** 3 / 3.0
        df2 = tau_s * tau_s / 2.0 - w * w * tau_s ** 4 / 8.0
    else:
        f1, f2 = s / w, (1.0 - c) / w
        df1 = (tau_s * c * w - s) / (w * w)
        df2 = (tau_s * s * w - (1.0 - c)) / (w * w)
    new = np.array([sx + f1 * vx - f2 * vy, sy + f2 * vx + f1 * vy, c * vx - s * vy, s * vx + c * vy, w])
    F = np.eye(5)
    F[0, 2], F[0, 3], F[1, 2], F[1, 3] = f1, -f2, f2, f1
    F[0, 4], F[1, 4] = df1 * vx - df2 * vy, df2 * vx + df1 * vy
    F[2, 2], F[2, 3], F[3, 2], F[3, 3] = c, -s, s, c
    F[2, 4], F[3, 4] = tau_s * (-s * vx - c * vy), tau_s * (c * vx - s * vy)
    return new, F


def ct_process_noise(tau_s: float, accel_psd: float, turn_psd: float) -> FloatArray:
    """Process noise (5x5) of white acceleration and a random-walk turn rate over ``tau_s`` [s]."""
    t = abs(tau_s)
    Q = np.zeros((5, 5))
    for i in (0, 1):
        Q[i, i] = accel_psd * t ** 3 / 3.0
        Q[i, i + 2] = Q[i + 2, i] = accel_psd * t * t / 2.0
        Q[i + 2, i + 2] = accel_psd * t
    Q[4, 4] = turn_psd * t
    return Q


def ct_predict(x: FloatArray, P: FloatArray, tau_s: float, params: TrackParams) -> tuple[FloatArray, FloatArray]:
    """State and covariance predicted ``tau_s`` [s] ahead."""
    if tau_s == 0.0:
        return x.copy(), P.copy()
    new, F = ct_transition(x, tau_s)
    Pn = F @ P @ F.T + ct_process_noise(tau_s, params.accel_psd_m2ps3, params.turn_psd_rad2ps3)
    return new, 0.5 * (Pn + Pn.T)


def range_innovation(x: FloatArray, P: FloatArray, X: FloatArray, d: FloatArray,
                     r_var: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """Innovation (n,), its covariance S (n, n) and the normalised innovation squared of ranges
    ``d`` from agents at ``X`` (n, 2) against the state ``x``, ``P``."""
    diff = x[:2][None, :] - X
    dist = np.maximum(np.sqrt(np.einsum("ij,ij->i", diff, diff)), 1e-9)
    H = np.zeros((len(d), 5))
    H[:, :2] = diff / dist[:, None]
    S = H @ P @ H.T + np.diag(r_var)
    nu = d - dist
    return nu, S, float(nu @ np.linalg.solve(S, nu))


def range_update(x_pred: FloatArray, P_pred: FloatArray, X: FloatArray, d: FloatArray, r_var: FloatArray,
                 iterations: int) -> tuple[FloatArray, FloatArray]:
    """Iterated EKF update with ranges ``d`` (n,) [m] from agents at ``X`` (n, 2) [m], variances ``r_var``."""
    x = x_pred.copy()
    R = np.diag(r_var)
    K = np.zeros((5, len(d)))
    H = np.zeros((len(d), 5))
    for _ in range(max(1, iterations)):
        diff = x[:2][None, :] - X
        dist = np.maximum(np.sqrt(np.einsum("ij,ij->i", diff, diff)), 1e-9)
        H = np.zeros((len(d), 5))
        H[:, :2] = diff / dist[:, None]
        S = H @ P_pred @ H.T + R
        K = np.linalg.solve(S, H @ P_pred).T
        x_new = x_pred + K @ (d - dist - H @ (x_pred - x))
        step = float(np.linalg.norm(x_new[:2] - x[:2]))
        x = x_new
        if step < 1e-9:
            break
    IKH = np.eye(5) - K @ H
    P = IKH @ P_pred @ IKH.T + K @ R @ K.T  # Joseph form: stays symmetric positive definite
    return x, 0.5 * (P + P.T)


@dataclass
class _Group:
    """Ranges taken at one instant."""

    t_s: float
    X: FloatArray  # (n, 2) agent positions at t_s [m]
    d: FloatArray  # (n,) ranges [m]
    r_var: FloatArray  # (n,) range variances [m^2]
    jump_var_m2: float = 0.0  # position variance added before this update (a jump found later) [m^2]
    nis: float = 0.0  # its normalised innovation squared (set when filtered)


class TrackEstimator:
    """Stateful tracking estimator; the interface of :class:`groundstation.core.estimator.PaperTpe`
    plus ``range_t_s`` (each range's measurement time)."""

    name = "track"

    def __init__(self, params: TrackParams, window: WindowParams, s_hat0_m: tuple[float, float] = (0.0, 0.0),
                 tpe: TpeParams | None = None) -> None:
        self.params = params
        self.window = WindowEstimator(window, s_hat0_m, tpe=tpe)
        self.sigma_floor_m = window.sigma_m
        self.tracking = False
        """True while the filter holds the position (False: re-acquisition by the window estimator)."""
        self.x = np.array([s_hat0_m[0], s_hat0_m[1], 0.0, 0.0, 0.0])
        self.P = np.eye(5)
        self.t_x: float | None = None
        self._drift_known = False  # the velocity and turn rate in x have been filtered
        self._ok_run = 0
        self._jumps: deque[FloatArray] = deque(maxlen=max(1, params.jump_memory))  # past jump vectors [m]
        self._groups: deque[_Group] = deque()
        self._ckpt: deque[tuple[float, FloatArray, FloatArray]] = deque()  # state before each group
        self.t_s: float | None = None
        self.jumps_detected = 0
        self.late_dropped = 0
        self.small_jumps = 0
        """Jumps found by the slow test (the filter rewound and took them into account)."""
        """Ranges older than ``history_s`` behind the filter (not filtered)."""
        self.last: Estimate | None = None
        self.last_jump = False

    @property
    def position_m(self) -> FloatArray:
        return self.last.position_m if self.last is not None else self.x[:2]

    # ------------------------------------------------------------------ filter
    def _filter_group(self, g: _Group) -> None:
        """Predict to the group's time, grow the position covariance on a small jump, update."""
        p = self.params
        assert self.t_x is not None
        x, P = ct_predict(self.x, self.P, g.t_s - self.t_x, p)
        if g.jump_var_m2 > 0.0:
            P[:2, :2] += g.jump_var_m2 * np.eye(2)
            P[2:4, 2:4] += p.small_jump_velocity_sigma_mps ** 2 * np.eye(2)
            P[4, 4] += p.small_jump_turn_sigma_radps ** 2
        nu, _S, nis = range_innovation(x, P, g.X, g.d, g.r_var)
        g.nis = nis
        if nis > p.soft_gate * len(g.d):  # a small jump the gate did not catch
            P[:2, :2] += float(np.max(nu * nu)) * np.eye(2)
        self.x, self.P = range_update(x, P, g.X, g.d, g.r_var, p.iterations)
        self.x[4] = min(max(float(self.x[4]), -p.max_turn_radps), p.max_turn_radps)
        self.t_x = g.t_s

    def _add_group(self, g: _Group) -> None:
        """Filter ``g`` at its own time, rewinding to the checkpoint before it when it is late."""
        assert self.t_x is not None
        if g.t_s >= self.t_x:
            self._ckpt.append((self.t_x, self.x.copy(), self.P.copy()))
            self._groups.append(g)
            self._filter_group(g)
        else:
            later = [i for i, old in enumerate(self._groups) if old.t_s > g.t_s]
            if not later or self._ckpt[later[0]][0] > g.t_s:
                self.late_dropped += len(g.d)  # older than the checkpoints: not filtered
                return
            self._replay_from(later[0], g)
        newest = self._groups[-1].t_s
        while self._groups and self._groups[0].t_s < newest - self.params.history_s:
            self._groups.popleft()
            self._ckpt.popleft()
        self._slow_jump_test()

    def _replay_from(self, i: int, first: _Group | None = None) -> None:
        """Rewind to the checkpoint before group ``i`` and filter ``first`` (if any) and groups i.. again."""
        self.t_x, x, P = self._ckpt[i]
        self.x, self.P = x.copy(), P.copy()
        replay = ([first] if first is not None else []) + list(self._groups)[i:]
        for _ in range(len(self._groups) - i):
            self._groups.pop()
            self._ckpt.pop()
        for r in replay:
            self._ckpt.append((self.t_x, self.x.copy(), self.P.copy()))
            self._groups.append(r)
            self._filter_group(r)

    def _slow_jump_test(self) -> None:
        """A jump the gate missed: the innovations of the last updates, summed, beyond their chi-square."""
        p = self.params
        m = p.drift_test_ticks
        if m <= 0 or len(self._groups) < m:
            return
        recent = list(self._groups)[-m:]
        if any(g.jump_var_m2 > 0.0 for g in recent):
            return
        n = sum(len(g.d) for g in recent)
        c = 2.0 / (9.0 * n)
        if sum(g.nis for g in recent) > n * (1.0 - c + p.drift_test_z * math.sqrt(c)) ** 3:  # Wilson-Hilferty
            i = len(self._groups) - m
            self._groups[i].jump_var_m2 = p.small_jump_sigma_m ** 2
            self.small_jumps += 1
            self._replay_from(i)

    def _jump_test(self, groups: list[_Group]) -> bool:
        """The EKF's innovation test of the new ranges (each at its time) against the state."""
        p = self.params
        assert self.t_x is not None
        nis_sum, n, res_max = 0.0, 0, 0.0
        for g in groups:
            x, P = ct_predict(self.x, self.P, g.t_s - self.t_x, p)
            nu, _S, nis = range_innovation(x, P, g.X, g.d, g.r_var)
            nis_sum += nis
            n += len(g.d)
            res_max = max(res_max, float(np.max(np.abs(nu))))
        return n > 0 and nis_sum > p.jump_gate * n and res_max > p.jump_min_m

    def _handover(self, w: Estimate, t: float) -> None:
        """The window estimator's position (and, the first time, velocity) starts the filter at ``t``."""
        p = self.params
        if self._drift_known and self.t_x is not None:
            x, P = ct_predict(self.x, self.P, t - self.t_x, p)
        else:
            x = np.array([0.0, 0.0, *self.window.v_mps, 0.0])
            P = np.diag([1.0, 1.0, p.velocity_sigma0_mps ** 2, p.velocity_sigma0_mps ** 2, p.turn_sigma0_radps ** 2])
        if self._drift_known:
            self._jumps.append(self.window.s_m - x[:2])  # the jump, as re-acquired
        x[:2] = self.window.s_m
        P[:2, :] = 0.0
        P[:, :2] = 0.0
        P[:2, :2] = p.window_cov_scale * np.asarray(w.covariance, dtype=float) + p.window_bias_m ** 2 * np.eye(2)
        self.x, self.P, self.t_x = x, P, t
        self._groups.clear()
        self._ckpt.clear()
        self.tracking = True
        self._drift_known = True

    # ------------------------------------------------------------------ update
    def update(self, positions_m: FloatArray, ranges_m: FloatArray, t_s: float | None = None,
               sigma_m: float | None = None, range_t_s: FloatArray | None = None) -> Estimate:
        """Ranges (N,) [m] (NaN: missing) from agents at ``positions_m`` (N, 2) [m, world xy]; the
        estimate of the target at ``t_s`` [s].

        range_t_s: (N,) each range's measurement time [s], with ``positions_m`` the agents' positions
            at those times (None: all taken at ``t_s``); times after ``t_s`` count as ``t_s``.
        sigma_m: the readings' noise [m] (the window's ``sigma_m`` is the floor).
        """
        p = self.params
        positions_m = np.asarray(positions_m, dtype=float).reshape(-1, 2)
        ranges_m = np.asarray(ranges_m, dtype=float).reshape(-1)
        if positions_m.shape[0] != ranges_m.shape[0]:
            raise ValueError(f"positions_m has {positions_m.shape[0]} rows but ranges_m has {ranges_m.shape[0]}")
        t = float(t_s) if t_s is not None else (self.t_s + 1.0 if self.t_s is not None else 0.0)
        if range_t_s is None:
            times = np.full(len(ranges_m), t)
        else:
            times = np.asarray(range_t_s, dtype=float).reshape(-1)
            if times.shape != ranges_m.shape:
                raise ValueError(f"range_t_s has {times.shape[0]} entries but ranges_m has {ranges_m.shape[0]}")
            times = np.minimum(np.where(np.isfinite(times), times, t), t)
        valid = np.isfinite(ranges_m) & np.all(np.isfinite(positions_m), axis=1)
        if self.tracking and self.t_x is not None:  # too late to filter at its time: left out (and counted)
            old = valid & (times < self.t_x - p.history_s)
            if old.any():
                self.late_dropped += int(np.count_nonzero(old))
                valid &= ~old
                ranges_m = np.where(old, np.nan, ranges_m)
        sig = max(self.sigma_floor_m, float(sigma_m or 0.0))
        groups = [
            _Group(float(tg), positions_m[valid & (times == tg)], ranges_m[valid & (times == tg)],
                   np.full(int(np.count_nonzero(valid & (times == tg))), sig * sig))
            for tg in np.unique(times[valid])]
        self.last_jump = False
        jump: bool | None = None  # while tracking the filter's test decides, else the window's own
        if self.tracking:
            jump = self._jump_test(groups) if groups else False
        w = self.window.update(positions_m, ranges_m, t, sigma_m, range_t_s=times, jump=jump)
        if jump or (not self.tracking and self.window.last_jump):
            self.last_jump = True
            self.jumps_detected += 1
            self.tracking = False
            self._ok_run = 0
        if self.tracking:
            for g in groups:
                self._add_group(g)
        else:
            self._ok_run = self._ok_run + 1 if w.health is EstimateHealth.OK else 0
            if self._ok_run >= p.handover_ticks:
                self._handover(w, t)
        self.t_s = t
        if not self.tracking:
            self.last = self._pick_mirror(w, t) if w.health is EstimateHealth.AMBIGUOUS else w
            return self.last
        return self._estimate(t, valid, bool(groups))

    def _pick_mirror(self, w: Estimate, t: float) -> Estimate:
        """Ambiguous after a jump: the mirror image the remembered jumps make far likelier, if any.

        Each candidate c is scored by the density of its jump ``c - s_pred`` (``s_pred``: the filter's
        prediction without the jump) under a Gaussian fitted to the past jumps; the reported covariance
        is the two-point mixture's about the chosen one (the other keeps its probability)."""
        p = self.params
        other = self.window.mirror_m
        if other is None or not self._drift_known or len(self._jumps) < p.jump_prior_min or self.t_x is None:
            return w
        s_pred = ct_predict(self.x, self.P, t - self.t_x, p)[0][:2]
        past = np.array(self._jumps)
        mean = past.mean(axis=0)
        C = np.cov(past.T) + np.asarray(w.covariance, dtype=float) + 0.05 ** 2 * np.eye(2)
        cands = [self.window.s_m, other]
        m2 = [float((c - s_pred - mean) @ np.linalg.solve(C, c - s_pred - mean)) for c in cands]
        log_odds = 0.5 * (m2[1] - m2[0])  # log of p(first) / p(second)
        if abs(log_odds) < math.log(p.mirror_odds):
            return w
        best, alt = (cands[0], cands[1]) if log_odds > 0 else (cands[1], cands[0])
        p_alt = 1.0 / (1.0 + math.exp(min(abs(log_odds), 700.0)))
        d = alt - best
        cov = np.asarray(w.covariance, dtype=float) + p_alt * np.outer(d, d)
        eig, info = eig_pinv_2x2(cov)
        del eig
        inv_eig = np.linalg.eigvalsh(info)
        return Estimate(position_m=best.copy(), covariance=cov, information=info,
                        min_information_eig=float(max(inv_eig[0], 0.0)), health=EstimateHealth.OK,
                        pairs_used=w.pairs_used, agents_used=w.agents_used, velocity_mps=w.velocity_mps)

    def _estimate(self, t: float, valid: NDArray[np.bool_], fresh: bool) -> Estimate:
        assert self.t_x is not None
        x, P = ct_predict(self.x, self.P, t - self.t_x, self.params)
        cov = P[:2, :2].copy()
        eig, info = eig_pinv_2x2(cov)
        inv_eig = np.linalg.eigvalsh(info) if np.all(np.isfinite(info)) else np.zeros(2)
        min_eig = float(max(inv_eig[0], 0.0))
        if not fresh:
            health = EstimateHealth.NO_DATA
        elif min_eig < self.params.excitation_threshold_m2:
            health = EstimateHealth.UNEXCITED
        else:
            health = EstimateHealth.OK
        used = tuple(int(k) for k in np.flatnonzero(valid))
        del eig
        self.last = Estimate(position_m=x[:2].copy(), covariance=cov, information=info, min_information_eig=min_eig,
                             health=health, pairs_used=max(0, len(used) - 1), agents_used=used,
                             velocity_mps=x[2:4].copy())
        return self.last
