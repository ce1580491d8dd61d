"""Unit tests of the target position estimator (TPE), ``groundstation/core/estimator.py``.

The reference implementations below are written from the paper's equations
(5)-(8) independently of the module under test.
"""

from __future__ import annotations

import math
import warnings
from itertools import combinations

import numpy as np
import pytest

from groundstation.core.estimator import (
    EstimateHealth,
    TpeParams,
    TpeState,
    pair_measurement,
    tpe_update,
)

FloatArray = np.ndarray


def rot(theta: float) -> FloatArray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def formation(centre: FloatArray, k: int, n: int = 2, radius: float = 2.0) -> FloatArray:
    """(n, 2) agents evenly spaced on a circle around ``centre``, rotated by k pi / 24."""
    theta = k * math.pi / 24.0
    return np.array([centre + rot(theta + 2.0 * math.pi * i / n) @ np.array([radius, 0.0]) for i in range(n)])


def ranges(positions: FloatArray, target: FloatArray) -> FloatArray:
    return np.linalg.norm(positions - target.reshape(1, 2), axis=1)


def paper_varpi(x1: FloatArray, x2: FloatArray, d1: float, d2: float) -> float:
    """Eq. (5), written out independently."""
    return -0.5 * (d1**2 - d2**2 - float(np.dot(x1, x1)) + float(np.dot(x2, x2)))


def assert_finite_estimate(est) -> None:
    assert np.all(np.isfinite(est.position_m))
    assert np.all(np.isfinite(est.covariance))
    assert np.all(np.isfinite(est.information))
    assert math.isfinite(est.min_information_eig)


# --------------------------------------------------------------------------- convergence


@pytest.mark.parametrize(
    ("gamma1", "gamma2", "n_updates"),
    [(0.1, 0.9, 12), (0.3, 0.9, 20), (0.3, 0.5, 20), (0.5, 0.9, 40), (0.7, 0.9, 70), (0.3, 1.0, 20)],
)
def test_converges_to_static_target_from_exact_ranges(gamma1: float, gamma2: float, n_updates: int) -> None:
    params = TpeParams(gamma1=gamma1, gamma2=gamma2)
    s = np.array([3.0, -1.5])
    state = TpeState.initial(params)
    errors = []
    for k in range(n_updates):
        x = formation(s, k)
        state, est = tpe_update(state, x, ranges(x, s), params)
        errors.append(float(np.linalg.norm(est.position_m - s)))
    assert errors[0] > 1e-3  # it really started away from the target
    assert errors[-1] < 1e-9
    assert est.health is EstimateHealth.OK
    assert est.pairs_used == 1
    assert est.agents_used == (0, 1)
    assert state.updates == n_updates
    # the state and the estimate agree
    np.testing.assert_array_equal(state.s_hat_m, est.position_m)


def test_converges_from_an_arbitrary_initial_estimate() -> None:
    params = TpeParams()
    s = np.array([-7.0, 4.0])
    state = TpeState.initial(params, (25.0, 30.0))
    for k in range(25):
        x = formation(s, k)
        state, est = tpe_update(state, x, ranges(x, s), params)
    assert np.linalg.norm(est.position_m - s) < 1e-9


def drift_errors(n_agents: int, ticks: int = 400) -> np.ndarray:
    params = TpeParams()
    state = TpeState.initial(params)
    s = np.zeros(2)
    errors = []
    for k in range(ticks):
        x = formation(s, k, n_agents)
        state, est = tpe_update(state, x, ranges(x, s), params)
        assert_finite_estimate(est)
        errors.append(float(np.linalg.norm(est.position_m - s)))
        s = s + 0.02 * np.array([math.cos(0.01 * k), math.sin(0.01 * k)])
    return np.array(errors)


def test_drifting_target_two_agents_error_stays_bounded() -> None:
    # With one pair per tick the cross-baseline axis is only seen through the
    # 7.5 deg/tick rotation of the baseline, so the 0.02 m/tick drift shows up
    # amplified by ~1/sin(pi/24); the paper's recursion itself (see the
    # covariance-form reference below) peaks at 0.154 m on this trajectory.
    errors = drift_errors(2)
    settled = errors[20:]
    assert settled.max() < 0.16
    assert settled.mean() < 0.11
    # no slow divergence: the last 100 ticks are no worse than the 100 before
    assert errors[-100:].max() <= errors[-200:-100].max() + 1e-3


def test_drifting_target_four_agents_error_small() -> None:
    # Stacked pairs observe both axes every tick: the error is only the one-tick lag.
    errors = drift_errors(4)
    assert errors[20:].max() < 0.05


# --------------------------------------------------------------------------- N = 2: the paper's covariance form


def paper_covariance_rls(
    s_hat0: FloatArray, eta0: FloatArray, gamma1: float, gamma2: float
):
    """Eqs. (6)-(8) in covariance form, with the corrected gain (eta(k-1) in the denominator)."""
    s_hat = s_hat0.astype(float).copy()
    eta = eta0.astype(float).copy()

    def step(x1: FloatArray, x2: FloatArray, d1: float, d2: float) -> tuple[FloatArray, FloatArray]:
        nonlocal s_hat, eta
        p = x1 - x2
        varpi = paper_varpi(x1, x2, d1, d2)
        K = eta @ p / (gamma1 * gamma2 + float(p @ eta @ p))
        s_hat = s_hat + K * (varpi - float(p @ s_hat))
        eta = (np.eye(2) - np.outer(K, p)) @ eta / gamma1
        return s_hat.copy(), eta.copy()

    return step


@pytest.mark.parametrize(
    ("gamma1", "gamma2", "initial_information"),
    [
        (0.3, 0.9, 1.0),
        (0.6, 0.5, 0.2),
        (0.9, 0.9, ((2.0, 0.3), (0.3, 0.5))),
    ],
)
def test_two_agents_match_the_papers_covariance_recursion(gamma1, gamma2, initial_information) -> None:
    rng = np.random.default_rng(1234)
    params = TpeParams(gamma1=gamma1, gamma2=gamma2, initial_information=initial_information)
    s_hat0 = np.array([0.5, -0.25])
    state = TpeState.initial(params, s_hat0)
    eta0 = np.linalg.inv(params.information0())
    reference = paper_covariance_rls(s_hat0, eta0, gamma1, gamma2)

    s = np.array([1.0, 2.0])
    theta = 0.0
    for _k in range(100):
        theta += rng.uniform(0.1, 0.6)
        centre = s + rng.normal(0.0, 0.5, 2)
        radius = rng.uniform(0.8, 3.0)
        x1 = centre + radius * np.array([math.cos(theta), math.sin(theta)])
        x2 = centre - rng.uniform(0.5, 1.5) * radius * np.array([math.cos(theta), math.sin(theta)])
        d1, d2 = float(np.linalg.norm(x1 - s)), float(np.linalg.norm(x2 - s))
        # a little model mismatch so that the estimates do not simply sit on the truth
        d1 += rng.normal(0.0, 0.05)
        d2 += rng.normal(0.0, 0.05)

        state, est = tpe_update(state, np.array([x1, x2]), np.array([d1, d2]), params)
        s_ref, eta_ref = reference(x1, x2, d1, d2)

        scale = max(1.0, float(np.linalg.norm(s_ref)))
        assert np.linalg.norm(est.position_m - s_ref) <= 1e-9 * scale, (_k, est.position_m, s_ref)
        info_ref = np.linalg.inv(eta_ref)
        assert np.linalg.norm(est.information - info_ref) <= 1e-9 * np.linalg.norm(info_ref)
        assert np.linalg.norm(est.covariance - eta_ref) <= 1e-9 * np.linalg.norm(eta_ref)
        s = s + rng.normal(0.0, 0.05, 2)


def test_information_follows_eq8_exactly_for_two_agents() -> None:
    params = TpeParams(gamma1=0.3, gamma2=0.9)
    state = TpeState.initial(params)
    info = params.information0()
    s = np.array([0.3, 0.7])
    for k in range(30):
        x = formation(s, k)
        state, est = tpe_update(state, x, ranges(x, s), params)
        p = (x[0] - x[1]).reshape(2, 1)
        info = params.gamma1 * info + (p @ p.T) / params.gamma2
        np.testing.assert_allclose(est.information, info, rtol=1e-12, atol=1e-12)
        assert est.min_information_eig == pytest.approx(float(np.linalg.eigvalsh(info)[0]), rel=1e-9)


# --------------------------------------------------------------------------- N agents: pair stacking


def batch_reference(
    s_hat: FloatArray, info: FloatArray, positions: FloatArray, rng_m: FloatArray, agents: list[int], params: TpeParams
) -> tuple[FloatArray, FloatArray]:
    """One weighted least-squares step from the normal equations, over all pairs of ``agents``.

    info_new = gamma1 info + sum_pairs p p^T / gamma2
    info_new s_new = gamma1 info s_hat + sum_pairs p varpi / gamma2
    """
    info_new = params.gamma1 * info
    vec = params.gamma1 * info @ s_hat
    for i, j in combinations(agents, 2):
        p = positions[i] - positions[j]
        varpi = paper_varpi(positions[i], positions[j], rng_m[i], rng_m[j])
        info_new = info_new + np.outer(p, p) / params.gamma2
        vec = vec + p * varpi / params.gamma2
    return np.linalg.solve(info_new, vec), info_new


def test_four_agents_equal_a_batch_of_all_six_pairs() -> None:
    rng = np.random.default_rng(7)
    params = TpeParams()
    state = TpeState.initial(params)
    s_ref, info_ref = state.s_hat_m.copy(), params.information0()
    s = np.array([2.0, -1.0])
    for _k in range(40):
        x = s + rng.normal(0.0, 3.0, (4, 2))
        d = ranges(x, s) + rng.normal(0.0, 0.02, 4)  # noisy: every pair matters
        state, est = tpe_update(state, x, d, params)
        s_ref, info_ref = batch_reference(s_ref, info_ref, x, d, [0, 1, 2, 3], params)
        assert est.pairs_used == 6
        assert est.agents_used == (0, 1, 2, 3)
        np.testing.assert_allclose(est.information, info_ref, rtol=1e-10)
        np.testing.assert_allclose(est.position_m, s_ref, rtol=1e-9, atol=1e-9)
        s = s + rng.normal(0.0, 0.1, 2)


def test_four_agents_is_not_just_the_first_pair() -> None:
    # Guard against a batch that silently uses one pair: a noisy 4-agent step must
    # differ from the 2-agent step on the same first two agents.
    rng = np.random.default_rng(3)
    params = TpeParams()
    x = rng.normal(0.0, 3.0, (4, 2))
    s = np.array([0.5, 0.5])
    d = ranges(x, s) + np.array([0.1, -0.1, 0.05, 0.2])
    _, est4 = tpe_update(TpeState.initial(params), x, d, params)
    _, est2 = tpe_update(TpeState.initial(params), x[:2], d[:2], params)
    assert np.linalg.norm(est4.position_m - est2.position_m) > 1e-3


@pytest.mark.parametrize("dropped", [0, 1, 2, 3])
def test_dropping_one_agents_range_uses_only_the_three_remaining_pairs(dropped: int) -> None:
    rng = np.random.default_rng(11)
    params = TpeParams()
    s = np.array([-1.0, 4.0])
    x = s + rng.normal(0.0, 3.0, (4, 2))
    d = ranges(x, s) + rng.normal(0.0, 0.05, 4)
    d_drop = d.copy()
    d_drop[dropped] = np.nan
    kept = [i for i in range(4) if i != dropped]

    state0 = TpeState.initial(params, (1.0, 1.0))
    _, est = tpe_update(state0, x, d_drop, params)
    assert est.pairs_used == 3
    assert est.agents_used == tuple(kept)
    assert dropped not in est.agents_used
    s_ref, info_ref = batch_reference(state0.s_hat_m, state0.information, x, d, kept, params)
    np.testing.assert_allclose(est.information, info_ref, rtol=1e-10)
    np.testing.assert_allclose(est.position_m, s_ref, rtol=1e-9, atol=1e-9)

    # the same as running on the three agents alone
    _, est3 = tpe_update(state0, x[kept], d[kept], params)
    np.testing.assert_allclose(est.position_m, est3.position_m, rtol=1e-12, atol=1e-12)
    # and the dropped agent's position, however wild, has no effect
    x_wild = x.copy()
    x_wild[dropped] = [1e3, -1e3]
    _, est_wild = tpe_update(state0, x_wild, d_drop, params)
    np.testing.assert_array_equal(est_wild.position_m, est.position_m)


def test_agent_with_nan_position_is_left_out() -> None:
    params = TpeParams()
    s = np.array([0.0, 0.0])
    x = formation(s, 3, n=3)
    d = ranges(x, s)
    x[1] = [np.nan, 0.0]
    _, est = tpe_update(TpeState.initial(params), x, d, params)
    assert est.pairs_used == 1
    assert est.agents_used == (0, 2)
    assert_finite_estimate(est)


def test_agent_order_does_not_change_the_estimate() -> None:
    rng = np.random.default_rng(5)
    params = TpeParams()
    s = np.array([1.0, 1.0])
    x = s + rng.normal(0.0, 2.0, (5, 2))
    d = ranges(x, s) + rng.normal(0.0, 0.05, 5)
    perm = np.array([3, 0, 4, 2, 1])
    _, a = tpe_update(TpeState.initial(params), x, d, params)
    _, b = tpe_update(TpeState.initial(params), x[perm], d[perm], params)
    np.testing.assert_allclose(a.position_m, b.position_m, rtol=1e-12, atol=1e-12)
    assert a.pairs_used == b.pairs_used == 10


def test_mismatched_shapes_raise() -> None:
    params = TpeParams()
    with pytest.raises(ValueError, match="ranges_m"):
        tpe_update(TpeState.initial(params), np.zeros((3, 2)), np.ones(2), params)


# --------------------------------------------------------------------------- degenerate geometry


def test_coincident_agents_no_baseline_estimate_held() -> None:
    params = TpeParams()
    state = TpeState.initial(params, (1.5, -2.0))
    x = np.array([[3.0, 4.0], [3.0, 4.0]])
    new_state, est = tpe_update(state, x, np.array([5.0, 5.0]), params)
    assert est.health is EstimateHealth.NO_BASELINE
    assert est.pairs_used == 0
    assert est.agents_used == ()
    np.testing.assert_array_equal(est.position_m, [1.5, -2.0])
    np.testing.assert_array_equal(new_state.s_hat_m, [1.5, -2.0])
    assert_finite_estimate(est)
    # only forgetting acts on the information
    np.testing.assert_allclose(est.information, params.gamma1 * params.information0())


def test_agents_closer_than_min_baseline_carry_no_information() -> None:
    params = TpeParams(min_baseline_m=1e-3)
    x = np.array([[0.0, 0.0], [0.0, 5e-4]])
    _, est = tpe_update(TpeState.initial(params), x, np.array([1.0, 1.0]), params)
    assert est.pairs_used == 0
    assert est.health is EstimateHealth.NO_BASELINE
    x = np.array([[0.0, 0.0], [0.0, 2e-3]])
    _, est = tpe_update(TpeState.initial(params), x, np.array([1.0, 1.0]), params)
    assert est.pairs_used == 1


@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.6, 0.8), (-0.28, 0.96)])
def test_baseline_that_never_rotates_is_flagged_unexcited(direction: tuple[float, float]) -> None:
    params = TpeParams()
    u = np.array(direction)
    u_perp = np.array([-u[1], u[0]])
    s = np.array([2.0, -3.0])
    s_hat0 = np.array([0.0, 0.0])
    state = TpeState.initial(params, s_hat0)
    x = np.array([s + 1.5 * u + 0.7 * u_perp, s - 1.5 * u + 0.7 * u_perp])
    d = ranges(x, s)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow/invalid warnings either
        for _k in range(1000):
            state, est = tpe_update(state, x, d, params)
            assert_finite_estimate(est)
    assert est.health is EstimateHealth.UNEXCITED
    assert est.min_information_eig < 1e-12
    assert est.pairs_used == 1
    # along the baseline the estimate is right; across it nothing was learnt
    assert float(u @ est.position_m) == pytest.approx(float(u @ s), abs=1e-9)
    assert float(u_perp @ est.position_m) == pytest.approx(float(u_perp @ s_hat0), abs=1e-9)
    # the covariance is finite and has no component across the baseline
    assert abs(float(u_perp @ est.covariance @ u_perp)) < 1e-9
    assert float(u @ est.covariance @ u) > 0.0


def test_excitation_after_unexcited_period_recovers() -> None:
    params = TpeParams()
    s = np.array([1.0, 1.0])
    state = TpeState.initial(params)
    x = np.array([[3.0, 1.0], [-1.0, 1.0]])
    for _ in range(200):
        state, est = tpe_update(state, x, ranges(x, s), params)
    assert est.health is EstimateHealth.UNEXCITED
    for k in range(30):
        xr = formation(s, k)
        state, est = tpe_update(state, xr, ranges(xr, s), params)
    assert est.health is EstimateHealth.OK
    assert np.linalg.norm(est.position_m - s) < 1e-9


def test_all_ranges_nan_holds_estimate_and_is_flagged() -> None:
    params = TpeParams()
    state = TpeState.initial(params, (4.0, 5.0))
    x = formation(np.zeros(2), 0, n=3)
    d = np.full(3, np.nan)
    state, est = tpe_update(state, x, d, params)
    assert est.health is EstimateHealth.NO_BASELINE
    assert est.pairs_used == 0
    assert est.agents_used == ()
    np.testing.assert_array_equal(est.position_m, [4.0, 5.0])
    assert_finite_estimate(est)
    for _ in range(100):
        state, est = tpe_update(state, x, d, params)
        assert_finite_estimate(est)
        np.testing.assert_array_equal(est.position_m, [4.0, 5.0])
    # all information forgotten: no data at all
    assert est.health is EstimateHealth.NO_DATA


@pytest.mark.parametrize("n_agents", [0, 1])
def test_fewer_than_two_agents(n_agents: int) -> None:
    params = TpeParams()
    state = TpeState.initial(params, (1.0, 2.0))
    x = np.array([[3.0, 3.0]])[:n_agents]
    d = np.array([1.0])[:n_agents]
    state, est = tpe_update(state, x, d, params)
    assert est.health is EstimateHealth.NO_BASELINE
    assert est.pairs_used == 0
    assert est.agents_used == ()
    np.testing.assert_array_equal(est.position_m, [1.0, 2.0])
    assert_finite_estimate(est)


def test_two_agents_one_range_missing() -> None:
    params = TpeParams()
    state = TpeState.initial(params, (1.0, 2.0))
    _, est = tpe_update(state, np.array([[0.0, 0.0], [2.0, 0.0]]), np.array([1.0, np.nan]), params)
    assert est.health is EstimateHealth.NO_BASELINE
    assert est.pairs_used == 0
    np.testing.assert_array_equal(est.position_m, [1.0, 2.0])


def test_zero_initial_information_no_data_then_ok() -> None:
    params = TpeParams(initial_information=0.0)
    state = TpeState.initial(params)
    state, est = tpe_update(state, np.zeros((2, 2)), np.ones(2), params)
    assert est.health is EstimateHealth.NO_DATA
    assert_finite_estimate(est)
    s = np.array([1.0, -1.0])
    for k in range(10):
        x = formation(s, k)
        state, est = tpe_update(state, x, ranges(x, s), params)
        assert_finite_estimate(est)
    assert est.health is EstimateHealth.OK
    assert np.linalg.norm(est.position_m - s) < 1e-9


@pytest.mark.parametrize("scale", [1e3, 1e5, 1e6])
def test_large_coordinates_up_to_the_protocol_limit(scale: float) -> None:
    # 1e6 m is the largest position the bus contract accepts.
    params = TpeParams()
    s = np.array([scale, -0.5 * scale])
    state = TpeState.initial(params, s + np.array([3.0, -2.0]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for k in range(30):
            x = formation(s, k)
            state, est = tpe_update(state, x, ranges(x, s), params)
            assert_finite_estimate(est)
    assert est.health is EstimateHealth.OK
    assert np.linalg.norm(est.position_m - s) < 1e-3


@pytest.mark.parametrize("scale", [1e12, 1e100, 1e300])
def test_huge_coordinates_stay_finite(scale: float) -> None:
    # Agents so far out that their 2 m separation is below float resolution:
    # nothing can be learnt, but nothing may become NaN either.
    params = TpeParams()
    s = np.array([scale, -0.5 * scale])
    state = TpeState.initial(params, s)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for k in range(30):
            x = formation(s, k)
            state, est = tpe_update(state, x, ranges(x, s), params)
            assert_finite_estimate(est)
            assert np.all(np.isfinite(state.s_hat_m))


def test_huge_finite_ranges_never_give_nan() -> None:
    params = TpeParams()
    state = TpeState.initial(params)
    x = np.array([[1.0, 0.0], [-1.0, 0.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        state, est = tpe_update(state, x, np.array([1e200, 1.0]), params)
    assert np.all(np.isfinite(est.position_m))
    assert np.all(np.isfinite(state.s_hat_m))


def test_huge_finite_baseline_is_flagged_not_nan() -> None:
    params = TpeParams()
    state = TpeState.initial(params)
    x = np.array([[1e200, 0.0], [-1e200, 0.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        state, est = tpe_update(state, x, np.array([1e200, 1e200]), params)
    assert math.isfinite(est.min_information_eig)
    assert np.all(np.isfinite(est.information))
    assert est.health is not EstimateHealth.OK


# --------------------------------------------------------------------------- eq. (5)


def test_pair_measurement_is_linear_in_the_target() -> None:
    rng = np.random.default_rng(2024)
    for _ in range(500):
        x1, x2, s = rng.uniform(-50.0, 50.0, (3, 2))
        d1, d2 = float(np.linalg.norm(x1 - s)), float(np.linalg.norm(x2 - s))
        p, varpi = pair_measurement(x1, x2, d1, d2)
        np.testing.assert_array_equal(p, x1 - x2)
        assert isinstance(varpi, float)
        scale = 1.0 + float(np.dot(x1, x1) + np.dot(x2, x2) + np.dot(s, s))
        assert abs(float(p @ s) - varpi) <= 1e-12 * scale
        assert varpi == pytest.approx(paper_varpi(x1, x2, d1, d2), rel=1e-12, abs=1e-12)


def test_pair_measurement_is_antisymmetric() -> None:
    x1, x2 = np.array([1.0, 2.0]), np.array([-3.0, 0.5])
    p12, w12 = pair_measurement(x1, x2, 2.0, 3.0)
    p21, w21 = pair_measurement(x2, x1, 3.0, 2.0)
    np.testing.assert_array_equal(p12, -p21)
    assert w12 == -w21
