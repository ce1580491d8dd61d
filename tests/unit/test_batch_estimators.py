"""The batched estimators equal the per-team ones bit for bit: random multi-team runs with jumps,
dropouts, NaN ranges and positions, whole ticks lost, frozen baselines and far-off (mirror-side) starts
(``groundstation/core/batch_window.py``). Every figure of every estimate is compared exactly
(``assert_array_equal``): the batched code does the per-team arithmetic in the same order, with the
same BLAS kernels on the same memory layout.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.core.batch_window import (
    BatchEstimate,
    BatchPaperTpe,
    BatchTeamView,
    BatchWindowEstimator,
    eig_pinv_2x2_batch,
    hypot,
)
from groundstation.core.estimator import Estimate, PaperTpe, TpeParams, eig_pinv_2x2
from groundstation.core.window_estimator import WindowEstimator, WindowParams

DT = 0.1


def scenario(seed: int, n_teams: int, steps: int, n_agents: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, N, A, 2) positions, (steps, N, A) ranges (NaN: dropped), (N, 2) initial estimates, for teams
    circling their targets (some frozen: the baseline never turns), targets that drift and jump."""
    rng = np.random.default_rng(seed)
    target = rng.uniform(-20, 20, (n_teams, 2))
    drift = rng.normal(0, 0.02, (n_teams, 2))
    radius = rng.uniform(1.5, 4.0, n_teams)
    rate = np.where(rng.random(n_teams) < 0.2, 0.0, rng.uniform(0.03, 0.15, n_teams))  # 0: frozen baseline
    phase0 = rng.uniform(0, 2 * math.pi, n_teams)
    offs = 2 * math.pi * np.arange(n_agents) / n_agents
    pos = np.zeros((steps, n_teams, n_agents, 2))
    rngs = np.zeros((steps, n_teams, n_agents))
    noise = rng.choice([0.0, 0.005, 0.02], n_teams)
    for k in range(steps):
        jump = rng.random(n_teams) < 0.03
        target = target + drift + np.where(jump[:, None], rng.uniform(-4, 4, (n_teams, 2)), 0.0)
        a = phase0[:, None] + rate[:, None] * k + offs[None, :]
        centre = target + rng.normal(0, 0.3, (n_teams, 2))
        pos[k] = centre[:, None, :] + radius[:, None, None] * np.stack([np.cos(a), np.sin(a)], axis=2)
        rngs[k] = np.linalg.norm(pos[k] - target[:, None, :], axis=2) + rng.normal(0, 1, (n_teams, n_agents)) * noise[
            :, None]
    drop = rng.random(rngs.shape) < 0.08
    rngs[drop] = np.nan
    rngs[rng.random((steps, n_teams)) < 0.04] = np.nan  # whole ticks lost
    pos[rng.random(pos.shape[:3]) < 0.01] = np.nan  # a non-finite position: that agent's range unused
    # mirror starts: half the teams start at the mirror image of the target across their first baseline
    s0 = target + rng.normal(0, 2.0, (n_teams, 2))
    return pos, rngs, s0


def same(e: Estimate, b: BatchEstimate, i: int) -> None:
    """Row i of the batch is the per-team estimate, to the last bit (as :meth:`BatchEstimate.estimate` and as
    :meth:`BatchEstimate.estimates` give it)."""
    same_as(e, b.estimate(i))
    every = b.estimates()
    assert len(every) == len(b.team_indices)
    same_as(e, every[i])
    assert type(every[i].min_information_eig) is float and type(every[i].pairs_used) is int
    assert all(type(a) is int for a in every[i].agents_used)
    assert not np.shares_memory(every[i].position_m, b.position_m)  # its own copy, as estimate(i)'s


def same_as(e: Estimate, got: Estimate) -> None:
    """``got`` is ``e``, to the last bit."""
    np.testing.assert_array_equal(got.position_m, e.position_m)
    np.testing.assert_array_equal(got.information, e.information)
    np.testing.assert_array_equal(got.covariance, e.covariance)
    assert got.min_information_eig == e.min_information_eig
    assert got.health is e.health
    assert got.pairs_used == e.pairs_used
    assert got.agents_used == e.agents_used
    if e.velocity_mps is None:
        assert got.velocity_mps is None
    else:
        np.testing.assert_array_equal(got.velocity_mps, e.velocity_mps)


CASES = [
    (0, WindowParams(), False),
    (1, WindowParams(), True),  # late ranges: each with its own measurement time
    (2, WindowParams(window_ticks=6, velocity=False, iterations=5), False),
]


@pytest.mark.parametrize(("seed", "params", "late"), CASES)
def test_batch_window_equals_per_team(seed: int, params: WindowParams, late: bool) -> None:
    n, steps = 16, 120
    pos, rng, s0 = scenario(seed, n, steps)
    tpe = TpeParams()
    per = [WindowEstimator(params, tuple(s0[i]), tpe=tpe) for i in range(n)]
    batch = BatchWindowEstimator(params, s0, 2, tpe=tpe)
    gen = np.random.default_rng(100 + seed)
    seen: set[str] = set()
    for k in range(steps):
        teams = np.flatnonzero(gen.random(n) < 0.9)  # not every team has a tick every step
        sigma = gen.choice([0.0, 0.01, 0.03])
        rt = k * DT - gen.choice([0.0, 0.05, 0.2], size=(len(teams), 2)) if late else None
        b = batch.update(teams, pos[k, teams], rng[k, teams], k * DT, sigma, range_t_s=rt)
        for row, i in enumerate(teams):
            e = per[i].update(pos[k, i], rng[k, i], k * DT, sigma, range_t_s=None if rt is None else rt[row])
            same(e, b, row)
            seen.add(e.health.value)
            assert bool(batch.last_jump[i]) == per[i].last_jump
            m = per[i].mirror_m
            assert (m is None) == (batch.mirror_m(i) is None)
            if m is not None:
                np.testing.assert_array_equal(batch.mirror_m(i), m)
    assert [int(j) for j in batch.jumps_detected] == [e.jumps_detected for e in per]
    assert sum(e.jumps_detected for e in per) > 5  # the runs did exercise re-acquisition
    assert batch.multi_start_teams > 0
    assert {"ok", "unexcited", "ambiguous", "no_data"} <= seen  # every branch of the health was taken


def test_batch_paper_tpe_equals_per_team() -> None:
    n, steps = 16, 120
    pos, rng, s0 = scenario(7, n, steps, n_agents=3)
    params = TpeParams()
    per = [PaperTpe(params, tuple(s0[i])) for i in range(n)]
    batch = BatchPaperTpe(params, s0, 3)
    for k in range(steps):
        b = batch.update(np.arange(n), pos[k], rng[k])
        for i in range(n):
            same(per[i].update(pos[k, i], rng[k, i]), b, i)


def test_eig_pinv_batch_equals_scalar() -> None:
    gen = np.random.default_rng(3)
    mats = [np.zeros((2, 2)), np.eye(2), np.array([[1.0, 1.0], [1.0, 1.0]]), np.array([[np.nan, 0], [0, 1.0]])]
    for _ in range(200):
        a = gen.normal(size=(2, 2))
        mats.append(a @ a.T * 10 ** gen.uniform(-8, 4))
    stack = np.array(mats)
    eig, pinv = eig_pinv_2x2_batch(stack)
    for i, m in enumerate(mats):
        e1, p1 = eig_pinv_2x2(m)
        np.testing.assert_array_equal(eig[i], e1)
        np.testing.assert_array_equal(pinv[i], p1)


def test_hypot_is_math_hypot() -> None:
    gen = np.random.default_rng(4)
    x = gen.normal(size=20000) * 10 ** gen.uniform(-8, 8, 20000)
    y = gen.normal(size=20000) * 10 ** gen.uniform(-8, 8, 20000)
    x[:5], y[:5] = [0.0, np.inf, np.nan, 1e-310, -3.0], [0.0, 1.0, 1.0, 2e-310, 4.0]
    got = hypot(x, y)
    want = np.array([math.hypot(a, b) for a, b in zip(x.tolist(), y.tolist(), strict=True)])
    np.testing.assert_array_equal(got, want)


def test_padding_to_a_larger_team_changes_nothing() -> None:
    """Teams of 2 in a batch of 4-agent rows (the missing agents NaN, as a service with room for
    outside agents would pass them): the per-team results, to the last bit."""
    n, steps = 6, 60
    pos, rng, s0 = scenario(11, n, steps)
    pad_pos = np.concatenate([pos, np.full((steps, n, 2, 2), np.nan)], axis=2)
    pad_rng = np.concatenate([rng, np.full((steps, n, 2), np.nan)], axis=2)
    per = [WindowEstimator(WindowParams(), tuple(s0[i])) for i in range(n)]
    tpe = [PaperTpe(TpeParams(), tuple(s0[i])) for i in range(n)]
    batch = BatchWindowEstimator(WindowParams(), s0, 4)
    btpe = BatchPaperTpe(TpeParams(), s0, 4)
    for k in range(steps):
        b = batch.update(np.arange(n), pad_pos[k], pad_rng[k], k * DT, 0.01)
        bt = btpe.update(np.arange(n), pad_pos[k], pad_rng[k])
        for i in range(n):
            same(per[i].update(pos[k, i], rng[k, i], k * DT, 0.01), b, i)
            same(tpe[i].update(pos[k, i], rng[k, i]), bt, i)


def test_no_teams_and_default_times() -> None:
    """An update of no team is a no-op; without ``t_s`` each team's clock advances by 1 s, as per team."""
    batch = BatchWindowEstimator(WindowParams(), np.zeros((2, 2)), 2)
    assert batch.update([], np.zeros((0, 2, 2)), np.zeros((0, 2))).position_m.shape == (0, 2)
    per = WindowEstimator(WindowParams(), (0.0, 0.0))
    x = np.array([[1.0, 0.0], [-1.0, 0.5]])
    for k in range(5):
        e = per.update(x + 0.1 * k, np.array([2.0, 2.5]))
        same(e, batch.update([1], (x + 0.1 * k)[None], np.array([[2.0, 2.5]])), 0)
    assert batch.t_s[1] == per.t_s == 4.0 and math.isnan(batch.t_s[0])


def test_bad_shapes_are_named() -> None:
    batch = BatchWindowEstimator(WindowParams(), np.zeros((3, 2)), 2)
    with pytest.raises(ValueError, match="positions_m has shape"):
        batch.update([0, 1], np.zeros((2, 3, 2)), np.zeros((2, 2)), 0.0)
    with pytest.raises(ValueError, match="team_indices"):
        batch.update([0, 0], np.zeros((2, 2, 2)), np.zeros((2, 2)), 0.0)


def test_widening_mid_run_and_ticks_with_no_range_at_all() -> None:
    """A batch widened mid-run (an outside agent joined: three agents from then on) and steps where no
    team has a range (every update propagates: no Gauss-Newton problem at all) give the per-team results;
    a :class:`BatchTeamView` of a row is that team's per-team estimator."""
    n, steps = 4, 60
    pos, rng, s0 = scenario(12, n, steps, n_agents=3)
    per = [WindowEstimator(WindowParams(), tuple(s0[i])) for i in range(n)]
    tpe = [PaperTpe(TpeParams(), tuple(s0[i])) for i in range(n)]
    batch = BatchWindowEstimator(WindowParams(), s0, 2)
    btpe = BatchPaperTpe(TpeParams(), s0, 2)
    views = [BatchTeamView(batch, i) for i in range(n)]
    for k in range(steps):
        a_n = 2 if k < 30 else 3
        if k == 30:
            batch.widen(3)
            btpe.widen(3)
            batch.widen(2)  # (narrowing is a no-op)
        r = rng[k, :, :a_n].copy()
        if k % 10 == 5:
            r[:] = np.nan  # no team has a range this step
        teams = np.arange(n - 1)  # the last team is stepped through its view, one at a time
        b = batch.update(teams, pos[k, teams, :a_n], r[teams], k * DT, 0.01)
        bt = btpe.update(teams, pos[k, teams, :a_n], r[teams])
        for i in teams:
            same(per[i].update(pos[k, i, :a_n], r[i], k * DT, 0.01), b, i)
            same(tpe[i].update(pos[k, i, :a_n], r[i]), bt, i)
        e = per[-1].update(pos[k, -1, :a_n], r[-1], k * DT, 0.01)
        got = views[-1].update(pos[k, -1, :a_n], r[-1], k * DT, 0.01)
        np.testing.assert_array_equal(got.position_m, e.position_m)
        np.testing.assert_array_equal(got.information, e.information)
        assert got.health is e.health and got.agents_used == e.agents_used
    assert batch.n_agents == btpe.n_agents == 3
    assert [views[i].jumps_detected for i in range(n)] == [e.jumps_detected for e in per]
    assert views[0].name == "window" and views[0].takes_range_times
    pview = BatchTeamView(btpe, 0)
    assert pview.jumps_detected == 0 and not pview.takes_range_times
    with pytest.raises(TypeError, match="range_t_s"):
        pview.update(pos[0, 0], rng[0, 0], range_t_s=np.zeros(3))
    with pytest.raises(ValueError, match="row 4"):
        BatchTeamView(batch, 4)
