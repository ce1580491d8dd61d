"""Unit tests of the paper's escaping target, ``groundstation/core/target.py`` (eq. (3) and the numerical example)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from groundstation.core.target import GAP_DISTRIBUTIONS, EscapingTarget, TargetParams


def run(params: TargetParams, seed: int, ticks: int) -> tuple[np.ndarray, list[int], list[np.ndarray]]:
    target = EscapingTarget(params, np.random.default_rng(seed))
    positions = [target.position_m.copy()]
    steps = []
    for k in range(ticks):
        before = target.position_m.copy()
        pos, _ = target.step(k)
        positions.append(pos)
        steps.append(pos - before)
    return np.array(positions), target.jump_ticks, steps


def drift(k: int, params: TargetParams) -> np.ndarray:
    a = params.drift_rad_per_tick * k
    return params.drift_m * np.array([math.cos(a), math.sin(a)])


def test_defaults_are_the_papers_example() -> None:
    p = TargetParams()
    assert p.initial_m == (0.0, 0.0)
    assert p.drift_m == 0.02
    assert p.drift_rad_per_tick == 0.01
    assert p.jump_m == 1.5
    assert p.first_jump_tick == 0
    assert p.min_gap_ticks == 20
    assert p.gap_distribution in GAP_DISTRIBUTIONS


def test_seeded_determinism() -> None:
    a, ja, _ = run(TargetParams(), 123, 500)
    b, jb, _ = run(TargetParams(), 123, 500)
    c, _, _ = run(TargetParams(), 124, 500)
    np.testing.assert_array_equal(a, b)
    assert ja == jb
    assert not np.array_equal(a, c)


def test_first_jump_at_k0() -> None:
    target = EscapingTarget(TargetParams(), np.random.default_rng(0))
    h, jumped = target.displacement(0)
    assert jumped
    assert target.jump_ticks == [0]
    assert np.all(h - drift(0, target.params) >= 0.0)
    assert np.linalg.norm(h - drift(0, target.params)) > 0.0


def test_first_jump_tick_parameter() -> None:
    p = TargetParams(first_jump_tick=7)
    _, jumps, _ = run(p, 0, 30)
    assert jumps[0] == 7


def test_gaps_are_at_least_min_gap() -> None:
    for seed in range(20):
        p = TargetParams(min_gap_ticks=20)
        _, jumps, _ = run(p, seed, 2000)
        assert len(jumps) > 10
        gaps = np.diff(jumps)
        assert gaps.min() >= 20


def test_geometric_extra_gap_mean_is_about_20() -> None:
    # gaps - 20 ~ geometric on {0, 1, ...} with mean 20 (variance m (m + 1) = 420)
    p = TargetParams(min_gap_ticks=20, extra_gap_mean_ticks=20.0, gap_distribution="geometric")
    target = EscapingTarget(p, np.random.default_rng(99))
    while len(target.jump_ticks) < 4001:
        # skip straight to the next jump instant: between jumps only drift is computed
        _, jumped = target.displacement(target.next_jump_tick)
        assert jumped
    extras_a = np.diff(target.jump_ticks) - 20
    sem = math.sqrt(20.0 * 21.0 / len(extras_a))  # ~0.32
    assert abs(extras_a.mean() - 20.0) < 4 * sem
    assert extras_a.min() == 0  # the support starts at 0
    assert extras_a.var() == pytest.approx(420.0, rel=0.15)


def test_drift_between_jumps_is_the_formula() -> None:
    p = TargetParams()
    _, jumps, steps = run(p, 5, 300)
    for k, h in enumerate(steps):
        if k in jumps:
            continue
        np.testing.assert_allclose(h, drift(k, p), rtol=0, atol=1e-15)
    np.testing.assert_allclose(drift(100, p), [0.02 * math.cos(1.0), 0.02 * math.sin(1.0)])


def test_no_jumps_is_pure_drift() -> None:
    p = TargetParams(jumps_enabled=False, initial_m=(1.0, -2.0))
    pos, jumps, _ = run(p, 0, 200)
    assert jumps == []
    expected = np.array([1.0, -2.0]) + sum(drift(k, p) for k in range(200))
    np.testing.assert_allclose(pos[-1], expected, atol=1e-12)


def test_jump_components_in_0_to_1_5() -> None:
    p = TargetParams()
    comps = []
    for seed in range(30):
        _, jumps, steps = run(p, seed, 1000)
        for k in jumps:
            comps.extend(steps[k] - drift(k, p))
    c = np.array(comps)
    assert c.size > 500
    assert c.min() >= 0.0
    assert c.max() < 1.5
    # actually spread over the interval (uniform: mean 0.75)
    assert c.mean() == pytest.approx(0.75, abs=0.05)
    assert c.max() > 1.4 and c.min() < 0.1


def test_jump_scale_parameter() -> None:
    p = TargetParams(jump_m=4.0)
    _, jumps, steps = run(p, 3, 500)
    jc = np.array([steps[k] - drift(k, p) for k in jumps])
    assert jc.min() >= 0.0 and jc.max() < 4.0 and jc.max() > 1.5


def test_step_returns_a_copy_and_the_jump_flag() -> None:
    target = EscapingTarget(TargetParams(), np.random.default_rng(0))
    pos, jumped = target.step(0)
    assert jumped
    pos[:] = 1e9
    assert np.all(target.position_m < 1e3)
    _, jumped1 = target.step(1)
    assert not jumped1


def test_fixed_distribution() -> None:
    p = TargetParams(gap_distribution="fixed", min_gap_ticks=10, extra_gap_mean_ticks=5.0)
    _, jumps, _ = run(p, 0, 200)
    assert jumps[:5] == [0, 15, 30, 45, 60]
    assert set(np.diff(jumps)) == {15}


def test_zero_extra_gap_is_min_gap() -> None:
    p = TargetParams(min_gap_ticks=20, extra_gap_mean_ticks=0.0)
    _, jumps, _ = run(p, 0, 100)
    assert jumps == [0, 20, 40, 60, 80]


def test_uniform_distribution() -> None:
    p = TargetParams(gap_distribution="uniform", min_gap_ticks=20, extra_gap_mean_ticks=5.0)
    gaps: list[int] = []
    for seed in range(20):
        _, jumps, _ = run(p, seed, 2000)
        gaps.extend(int(g) for g in np.diff(jumps))
    extras = np.array(gaps) - 20
    assert extras.min() == 0
    assert extras.max() == 10
    assert set(extras.tolist()) == set(range(11))
    assert extras.mean() == pytest.approx(5.0, abs=0.3)


@pytest.mark.parametrize("bad", ["poisson", "", "Geometric"])
def test_bad_distribution_raises(bad: str) -> None:
    with pytest.raises(ValueError, match="gap_distribution"):
        EscapingTarget(dataclasses.replace(TargetParams(), gap_distribution=bad), np.random.default_rng(0))
