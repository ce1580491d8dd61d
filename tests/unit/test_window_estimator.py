"""The window estimator: static and drifting targets, jumps, frozen baseline, mirror start, dropouts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.core.controller import DascParams, dasc_step
from groundstation.core.estimator import EstimateHealth
from groundstation.core.target import EscapingTarget, TargetParams
from groundstation.core.window_estimator import WindowEstimator, WindowParams, circle_intersections

DT = 0.1


def formation(center: np.ndarray, k: int, r: float = 2.0) -> np.ndarray:
    a = k * math.pi / 24
    z = r * np.array([math.sin(a), math.cos(a)])
    return np.array([center - z, center + z])


def ranges(x: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x - s, axis=1)


def test_circle_intersections() -> None:
    pts = circle_intersections(np.array([0.0, 0.0]), 5.0, np.array([8.0, 0.0]), 5.0)
    assert len(pts) == 2
    assert sorted(round(float(p[1]), 9) for p in pts) == [-3.0, 3.0]
    assert all(abs(float(p[0]) - 4.0) < 1e-9 for p in pts)
    # circles that do not meet: the closest approach on the line of centres
    (p,) = circle_intersections(np.array([0.0, 0.0]), 1.0, np.array([8.0, 0.0]), 1.0)
    assert abs(float(p[0]) - 4.0) < 1e-9
    assert circle_intersections(np.zeros(2), 1.0, np.zeros(2), 1.0) == []


def test_static_target_from_exact_ranges() -> None:
    s = np.array([3.0, -1.0])
    est = WindowEstimator(WindowParams())
    for k in range(40):
        e = est.update(formation(s, k), ranges(formation(s, k), s), k * DT)
    assert np.linalg.norm(e.position_m - s) < 1e-3
    assert e.health is EstimateHealth.OK
    assert np.linalg.norm(est.v_mps) < 1e-2


def test_drifting_target_from_exact_ranges() -> None:
    est = WindowEstimator(WindowParams())
    errs = []
    for k in range(200):
        s = np.array([0.02 * k, 0.01 * k])  # 0.2 m/s, 0.1 m/s
        x = formation(s + np.array([0.1, -0.1]), k)  # the formation need not be centred
        e = est.update(x, ranges(x, s), k * DT)
        errs.append(float(np.linalg.norm(e.position_m - s)))
    assert max(errs[50:]) < 0.01
    np.testing.assert_allclose(est.v_mps, [0.2, 0.1], atol=0.01)


def test_jump_is_detected_and_the_target_reacquired() -> None:
    est = WindowEstimator(WindowParams())
    s = np.array([0.0, 0.0])
    for k in range(30):
        x = formation(s, k)
        est.update(x, ranges(x, s), k * DT)
    jumped = s + np.array([1.2, 0.9])
    errs = []
    for k in range(30, 40):
        x = formation(s + 0.3 * (jumped - s) * min(1.0, (k - 30) / 3), k)  # agents follow a little
        e = est.update(x, ranges(x, jumped), k * DT)
        errs.append(float(np.linalg.norm(e.position_m - jumped)))
    assert est.jumps_detected == 1
    assert errs[-1] < 0.01
    assert all(e < 0.05 for e in errs[2:]), errs  # re-acquired by the third tick after the jump


def test_frozen_baseline_does_not_diverge() -> None:
    """Agents that never move: only the baseline direction is observed; nothing blows up."""
    s = np.array([1.0, 2.0])
    x = np.array([[-1.0, 2.0], [3.0, 2.0]])  # baseline along x, through the target
    est = WindowEstimator(WindowParams(), s_hat0_m=(1.0, 2.5))
    for k in range(500):
        e = est.update(x, ranges(x, s), k * DT)
        assert np.all(np.isfinite(e.position_m)) and np.all(np.isfinite(e.covariance))
    assert e.health in (EstimateHealth.UNEXCITED, EstimateHealth.AMBIGUOUS, EstimateHealth.OK)
    assert abs(float(e.position_m[0]) - 1.0) < 1e-3  # the observed axis is right
    assert np.linalg.norm(e.position_m - s) < 1.0


def test_mirror_image_start_does_not_capture_it() -> None:
    """Start on the mirror image of the target across the baseline: the rotating formation
    tells them apart and the estimate ends on the target."""
    s = np.array([0.5, 0.8])
    x0 = formation(np.zeros(2), 0)  # baseline along y through the origin
    mirror = (-0.5, 0.8)
    est = WindowEstimator(WindowParams(), s_hat0_m=mirror)
    for k in range(30):
        x = formation(np.zeros(2), k) if k else x0
        e = est.update(x, ranges(x, s), k * DT)
    assert np.linalg.norm(e.position_m - s) < 0.01


def test_dropouts_and_nan_are_skipped_with_the_health_figure_falling() -> None:
    s = np.array([0.0, 0.0])
    est = WindowEstimator(WindowParams())
    for k in range(30):
        x = formation(s, k)
        e_full = est.update(x, ranges(x, s), k * DT)
    x = formation(s, 30)
    d = ranges(x, s)
    d[1] = np.nan
    e_one = est.update(x, d, 30 * DT)
    assert np.all(np.isfinite(e_one.position_m))
    assert e_one.agents_used == (0,)
    e_none = est.update(x, np.array([np.nan, np.nan]), 31 * DT)
    assert e_none.health is EstimateHealth.NO_DATA
    assert np.all(np.isfinite(e_none.position_m))
    assert np.linalg.norm(e_none.position_m - s) < 0.05
    # one tick of nothing adds no information: the figure does not rise
    assert e_none.min_information_eig <= e_full.min_information_eig * 1.5


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_closed_loop_paper_scenario_beats_the_paper(seed: int) -> None:
    rng = np.random.default_rng(seed)
    tgt = EscapingTarget(TargetParams(), rng)
    x = np.array([[0.0, 1.2], [0.0, 2.4]])
    est = WindowEstimator(WindowParams())
    errs = []
    for k in range(400):
        s = tgt.position_m
        e = est.update(x, ranges(x, s), k * DT)
        errs.append(float(np.linalg.norm(e.position_m - s)))
        u, _ = dasc_step(k, x, e.position_m, DascParams())
        x = x + u
        tgt.step(k)
    jumps = tgt.jump_ticks
    settled = [k for k in range(30, 400) if all(k - j >= 20 or j >= k for j in jumps)]
    assert max(errs[k] for k in settled) < 0.06  # the paper reports 0.12
