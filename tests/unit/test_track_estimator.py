"""The tracking estimator (coordinated-turn EKF + window re-acquisition): its motion model, the
paper's turning drift, jumps, late and out-of-sequence ranges, and an honest covariance."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from groundstation.app.offline import simulate
from groundstation.config import paper_scenario
from groundstation.core.estimator import EstimateHealth
from groundstation.core.estimators import ESTIMATORS, make_estimator
from groundstation.core.metrics import settled_mask
from groundstation.core.track_estimator import CHI2_95_2DOF, TrackEstimator, TrackParams, ct_transition
from groundstation.core.window_estimator import WindowEstimator, WindowParams

DT = 0.1


def formation(center: np.ndarray, k: int, r: float = 2.0) -> np.ndarray:
    a = k * math.pi / 24
    z = r * np.array([math.sin(a), math.cos(a)])
    return np.array([center - z, center + z])


def ranges(x: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x - s, axis=1)


def paper_drift(k: int) -> np.ndarray:
    """s(k) of the paper's drift without jumps: s(k+1) = s(k) + 0.02 [cos 0.01k, sin 0.01k]."""
    j = np.arange(k)
    return 0.02 * np.array([np.cos(0.01 * j).sum(), np.sin(0.01 * j).sum()])


@pytest.mark.parametrize("w", [0.0, 1e-7, 0.1, -2.0])
def test_ct_jacobian_matches_finite_differences(w: float) -> None:
    x = np.array([1.0, -2.0, 0.2, 0.1, w])
    _, F = ct_transition(x, 0.37)
    eps = 1e-6
    num = np.column_stack([(ct_transition(x + eps * e, 0.37)[0] - ct_transition(x - eps * e, 0.37)[0]) / (2 * eps)
                           for e in np.eye(5)])
    np.testing.assert_allclose(F, num, atol=1e-6)


def test_ct_transition_is_a_turn() -> None:
    # a quarter turn at 0.2 m/s on a circle of radius v / w = 2 m
    x = np.array([0.0, 0.0, 0.2, 0.0, 0.1])
    new, _ = ct_transition(x, math.pi / 2 / 0.1)
    np.testing.assert_allclose(new[:4], [2.0, 2.0, 0.0, 0.2], atol=1e-12)


def test_turning_drift_without_lag() -> None:
    """The paper's turning drift, exact ranges: the window's constant-velocity lag (~0.02 m) is gone."""
    trk = TrackEstimator(TrackParams(), WindowParams())
    win = WindowEstimator(WindowParams())
    et, ew = [], []
    for k in range(300):
        s = paper_drift(k)
        x = formation(s, k)
        et.append(float(np.linalg.norm(trk.update(x, ranges(x, s), k * DT).position_m - s)))
        ew.append(float(np.linalg.norm(win.update(x, ranges(x, s), k * DT).position_m - s)))
    assert max(et[150:]) < 2e-3
    assert max(ew[150:]) > 5e-3  # the window lags the turn: what the filter is for
    assert trk.tracking and trk.last is not None and trk.last.health is EstimateHealth.OK
    assert trk.x[4] == pytest.approx(0.1, abs=0.01)  # the turn rate [rad/s]: 0.01 rad per 0.1 s tick
    assert trk.last.velocity_mps is not None and np.linalg.norm(trk.last.velocity_mps) == pytest.approx(0.2, abs=0.01)


def test_jump_hands_over_and_reacquires() -> None:
    trk = TrackEstimator(TrackParams(), WindowParams())
    jump = np.array([1.2, 0.4])
    flags: list[bool] = []
    errs: list[float] = []
    for k in range(120):
        s = paper_drift(k) + (jump if k > 80 else 0.0)
        x = formation(paper_drift(k), k)  # the formation keeps its course: ranges from a moving baseline
        e = trk.update(x, ranges(x, s), k * DT)
        flags.append(trk.tracking)
        errs.append(float(np.linalg.norm(e.position_m - s)))
    assert trk.jumps_detected == 1
    assert flags[80] and not flags[81]  # the filter's own test found it at the first tick after
    assert all(flags[90:])  # and took the position back from the window
    assert max(errs[100:]) < 2e-3


def test_late_ranges_used_at_their_time() -> None:
    """Every range 0.1 s (one tick) late: with its time, the estimate of now is as good as on time;
    taken as of its arrival it is a tick of drift behind (what the service does today)."""
    aware = TrackEstimator(TrackParams(), WindowParams())
    naive = TrackEstimator(TrackParams(), WindowParams())
    ea, en = [], []
    for k in range(1, 300):
        s_now, s_then = paper_drift(k), paper_drift(k - 1)
        x_then = formation(s_then, k - 1)
        d = ranges(x_then, s_then)
        ea.append(float(np.linalg.norm(aware.update(x_then, d, k * DT, range_t_s=[(k - 1) * DT] * 2).position_m
                                       - s_now)))
        en.append(float(np.linalg.norm(naive.update(x_then, d, k * DT).position_m - s_now)))
    assert max(ea[150:]) < 2e-3
    assert min(en[150:]) > 0.015  # 0.02 m a tick of drift


def test_out_of_sequence_range_rewinds() -> None:
    """A range that arrives after a newer one is filtered at its own time: the same state as in order."""
    p = TrackParams()
    inorder = TrackEstimator(p, WindowParams())
    shuffled = TrackEstimator(p, WindowParams())
    nan = np.nan
    for k in range(200):
        s = paper_drift(k)
        x = formation(s, k)
        d = ranges(x, s)
        inorder.update(x, d, k * DT)
        if k < 150:
            shuffled.update(x, d, k * DT)
    # ticks 150 and 151: agent 1's range of tick 150 arrives after both of tick 151
    ref = TrackEstimator(p, WindowParams())
    for k in range(150):
        s = paper_drift(k)
        x = formation(s, k)
        ref.update(x, ranges(x, s), k * DT)
    x0, d0 = formation(paper_drift(150), 150), ranges(formation(paper_drift(150), 150), paper_drift(150))
    x1, d1 = formation(paper_drift(151), 151), ranges(formation(paper_drift(151), 151), paper_drift(151))
    for est, order in ((ref, "in"), (shuffled, "out")):
        est.update(x0, np.array([d0[0], nan]), 150 * DT)
        if order == "in":
            est.update(x0, np.array([nan, d0[1]]), 150.5 * DT, range_t_s=[150 * DT] * 2)
            est.update(x1, d1, 151 * DT)
        else:
            est.update(x1, d1, 151 * DT)
            e = est.update(x0, np.array([nan, d0[1]]), 151 * DT, range_t_s=[150 * DT] * 2)
    assert shuffled.tracking and ref.tracking
    np.testing.assert_allclose(shuffled.x, ref.x, atol=1e-9)
    np.testing.assert_allclose(shuffled.P, ref.P, atol=1e-12)
    assert np.linalg.norm(e.position_m - paper_drift(151)) < 2e-3
    # a range older than the history is counted and left out
    shuffled.update(x0, np.array([d0[0], nan]), 152 * DT, range_t_s=[100 * DT] * 2)
    assert shuffled.late_dropped == 1
    del inorder


def test_selectable_by_kind() -> None:
    assert "track" in ESTIMATORS
    cfg = paper_scenario()
    est = make_estimator("track", cfg.estimator, cfg.estimator.window, (0.0, 0.0))
    assert isinstance(est, TrackEstimator) and est.name == "track"
    with pytest.raises(ValueError, match="unknown estimator kind"):
        make_estimator("nope", cfg.estimator, cfg.estimator.window, (0.0, 0.0))


def _nees(noise_m: float, seeds: int, ticks: int, latency_s: float = 0.0) -> tuple[np.ndarray, float]:
    out, p95 = [], []
    for seed in range(seeds):
        cfg = paper_scenario()
        cfg = cfg.replace(estimator=dataclasses.replace(cfg.estimator, kind="track"),
                          sim=dataclasses.replace(cfg.sim, seed=seed, steps=ticks, range_noise_m=noise_m))
        tr = simulate(cfg, range_latency_s=latency_s)["target"]
        m = settled_mask(np.arange(ticks), tr.jumps)
        assert tr.estimate_m is not None and tr.covariance_m2 is not None
        err = (tr.target_m - tr.estimate_m)[m]
        out += [float(e @ np.linalg.solve(c, e)) for e, c in zip(err, tr.covariance_m2[m], strict=True)]
        p95.append(np.percentile(np.linalg.norm(err, axis=1), 95))
    return np.array(out), float(np.max(p95))


def test_covariance_is_honest_with_noise() -> None:
    """0.05 m range noise, the paper's scenario in closed loop: about 95 % of the settled errors fall
    inside the reported 95 % ellipse, and the mean NEES is about 2 (the state's 2 dimensions)."""
    nees, p95 = _nees(0.05, seeds=2, ticks=500)
    assert 0.88 <= float(np.mean(nees < CHI2_95_2DOF)) <= 0.995
    assert 1.0 <= float(np.mean(nees)) <= 4.0
    assert p95 < 0.12  # (the window estimator: ~0.13; the bench has the 100-seed figure)


def test_closed_loop_latency_noise_free() -> None:
    """Noise-free, 0.1 s late ranges, closed loop: the estimate of now stays a few mm from the target."""
    nees, p95 = _nees(0.0, seeds=1, ticks=400, latency_s=0.1)
    assert p95 < 0.005
    assert float(np.mean(nees < CHI2_95_2DOF)) > 0.95  # noise-free: the covariance (the 0.01 m floor) covers it


def test_window_estimator_uses_late_ranges_at_their_time() -> None:
    """The window estimator given each range's time: a straight drift seen one tick late is exact now."""
    est = WindowEstimator(WindowParams())
    errs = []
    for k in range(1, 120):
        s_now, s_then = np.array([0.02 * k, 0.01 * k]), np.array([0.02 * (k - 1), 0.01 * (k - 1)])
        x = formation(s_then, k - 1)
        e = est.update(x, ranges(x, s_then), k * DT, range_t_s=[(k - 1) * DT] * 2)
        errs.append(float(np.linalg.norm(e.position_m - s_now)))
    assert max(errs[60:]) < 1e-3
    with pytest.raises(ValueError, match="range_t_s"):
        est.update(x, ranges(x, s_then), 200 * DT, range_t_s=[0.0])


def test_bench_bounds() -> None:
    from groundstation.app.bench_estimators import crb_rms_m, p95_of_bound_m, pcrb_rms_m

    assert p95_of_bound_m(np.full(10, 0.02)) == pytest.approx(0.02 * math.sqrt(math.log(20.0)), rel=1e-6)
    # a formation turning about a target on the paper's drift: the bound falls as the drift is learnt,
    # a jump sends it back up, and dropped ranges raise it
    ticks = 200
    target = np.array([paper_drift(k) for k in range(ticks)])
    agents = np.array([formation(target[k], k) for k in range(ticks)])
    rng = np.ones((ticks, 2))
    pc = pcrb_rms_m(agents, target, rng, [100], 0.05, DT, 0.02, 0.01)
    assert pc[99] < pc[30] < pc[5]
    assert pc[101] > 3 * pc[99]
    dropped = rng.copy()
    dropped[::2, 0] = np.nan
    assert pcrb_rms_m(agents, target, dropped, [100], 0.05, DT, 0.02, 0.01)[99] > pc[99]
    assert crb_rms_m(agents, target, 99, 0.05, 16, dropped) > crb_rms_m(agents, target, 99, 0.05, 16, rng)
    # late by one tick: the bound of now is the bound of the tick before, predicted on (not smaller)
    assert pcrb_rms_m(agents, target, rng, [100], 0.05, DT, 0.02, 0.01, latency_ticks=1)[99] >= pc[98] - 1e-12
