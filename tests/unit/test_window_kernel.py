"""The window estimator's compiled kernel (``groundstation/core/window_kernel.py``) against the numpy
implementation it replaced (``window_oracle.py``, kept verbatim as the oracle): on well-conditioned fits
(three agents circling, noise, drift, jumps, late ranges, a caller's jump flags) the two agree to 1e-9 m
in position and velocity and make the same decisions (health, jumps, mirror state); the information
matrix agrees to ~1e-6 relative (it is the last Gauss-Newton evaluation's: one iteration more or less
moves that point by the last step, ~1e-6 m). They are not equal to the last bit (plain-loop sums
against BLAS, hand-written elimination against LAPACK), and on rank-deficient fits (one range in the
window, a frozen baseline) the ~1e-16 differences are amplified along the unobserved direction;
``groundstation bench estimators`` compares the two over whole runs (docs/benchmarks.md).
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from window_oracle import NumpyWindowEstimator

from groundstation.core.estimator import TpeParams
from groundstation.core.window_estimator import WindowEstimator, WindowParams
from groundstation.core.window_kernel import WindowState, kernel


def circling(seed: int, steps: int, n_agents: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, A, 2) positions and (steps, A) ranges of agents circling a drifting, jumping target (1 cm
    noise), and (steps,) flags of the ticks it jumped at."""
    g = np.random.default_rng(seed)
    target = g.uniform(-20, 20, 2)
    drift = g.normal(0, 0.02, 2)
    radius, rate, phase = g.uniform(2.0, 4.0), g.uniform(0.05, 0.15), g.uniform(0, 2 * math.pi)
    offs = 2 * math.pi * np.arange(n_agents) / n_agents
    pos = np.zeros((steps, n_agents, 2))
    rng = np.zeros((steps, n_agents))
    jumped = np.zeros(steps, dtype=bool)
    for k in range(steps):
        if k > 0 and g.random() < 0.05:
            target = target + g.uniform(-4, 4, 2)
            jumped[k] = True
        target = target + drift
        a = phase + rate * k + offs
        pos[k] = target + g.normal(0, 0.3, 2) + radius * np.stack([np.cos(a), np.sin(a)], axis=1)
        rng[k] = np.linalg.norm(pos[k] - target, axis=1) + g.normal(0, 0.01, n_agents)
    return pos, rng, jumped


@pytest.mark.parametrize(("seed", "params", "mode"), [
    (0, WindowParams(), "own test"),
    (1, WindowParams(), "late ranges"),
    (2, WindowParams(), "caller's jumps"),
    (3, WindowParams(window_ticks=6, velocity=False, iterations=5), "own test"),
])
def test_kernel_agrees_with_the_numpy_estimator(seed: int, params: WindowParams, mode: str) -> None:
    tpe = TpeParams()
    worst = 0.0
    jumps = 0
    for run in range(3):
        pos, rng, jumped = circling(10 * seed + run, 150)
        s0 = tuple(pos[0].mean(axis=0))
        kern, oracle = WindowEstimator(params, s0, tpe=tpe), NumpyWindowEstimator(params, s0, tpe=tpe)
        gen = np.random.default_rng(seed + 100)
        for k in range(len(rng)):
            rt = k * 0.1 - gen.choice([0.0, 0.05, 0.2], size=3) if mode == "late ranges" else None
            jump = bool(jumped[k]) if mode == "caller's jumps" else None
            sigma = float(gen.choice([0.0, 0.01, 0.03]))
            a = kern.update(pos[k], rng[k], k * 0.1, sigma, range_t_s=rt, jump=jump)
            b = oracle.update(pos[k], rng[k], k * 0.1, sigma, range_t_s=rt, jump=jump)
            assert a.health is b.health and a.agents_used == b.agents_used and a.pairs_used == b.pairs_used
            assert kern.last_jump == oracle.last_jump and kern.jumps_detected == oracle.jumps_detected
            assert (kern.mirror_m is None) == (oracle.mirror_m is None)
            worst = max(worst, float(np.max(np.abs(a.position_m - b.position_m))))
            if params.velocity:
                assert a.velocity_mps is not None and b.velocity_mps is not None
                worst = max(worst, float(np.max(np.abs(a.velocity_mps - b.velocity_mps))))
            else:
                assert a.velocity_mps is None and b.velocity_mps is None
            scale = max(1.0, float(np.max(np.abs(b.information))))
            # (the information is the last evaluation's: a Gauss-Newton that stops one iteration apart, its
            # last step ~1e-6 m, evaluates it ~1e-6 m apart)
            np.testing.assert_allclose(a.information, b.information, rtol=0, atol=1e-6 * scale)
            assert a.min_information_eig == pytest.approx(b.min_information_eig, rel=1e-6, abs=1e-6)
        assert kern.t_s == oracle.t_s
        np.testing.assert_allclose(kern.s_m, oracle.s_m, rtol=0, atol=1e-9)
        jumps += kern.jumps_detected
    assert worst < 1e-9
    assert jumps >= 5  # the runs did re-acquire after jumps (the several-start branch)


def test_missing_ranges_and_whole_ticks_lost_agree_too() -> None:
    """Dropped ranges (two of three left: still determined) and ticks with no range at all (the prediction
    carried, the window shrinking) against the oracle."""
    pos, rng, _ = circling(7, 120)
    gen = np.random.default_rng(7)
    drop = gen.integers(0, 3, len(rng))
    for k in range(len(rng)):
        if gen.random() < 0.3:
            rng[k, drop[k]] = np.nan
        if gen.random() < 0.05:
            rng[k] = np.nan
    kern, oracle = WindowEstimator(WindowParams(), (0.0, 0.0)), NumpyWindowEstimator(WindowParams(), (0.0, 0.0))
    for k in range(len(rng)):
        a, b = kern.update(pos[k], rng[k], k * 0.1, 0.01), oracle.update(pos[k], rng[k], k * 0.1, 0.01)
        assert a.health is b.health and a.agents_used == b.agents_used
        if k > 20:  # (the first ticks start from far off: the same basin, but not yet well-conditioned)
            np.testing.assert_allclose(a.position_m, b.position_m, rtol=0, atol=1e-9)


def test_more_agents_than_the_state_had_widens_it() -> None:
    """A per-team estimator given more agents than before (two, then four) grows its state; the window's
    older two-agent ticks are read as they were (the oracle keeps ticks of any size)."""
    pos, rng, _ = circling(9, 60, n_agents=4)
    kern, oracle = WindowEstimator(WindowParams(), (0.0, 0.0)), NumpyWindowEstimator(WindowParams(), (0.0, 0.0))
    for k in range(60):
        n = 2 if k < 30 else 4
        a, b = kern.update(pos[k, :n], rng[k, :n], k * 0.1), oracle.update(pos[k, :n], rng[k, :n], k * 0.1)
        assert a.agents_used == b.agents_used
        if k > 20:
            np.testing.assert_allclose(a.position_m, b.position_m, rtol=0, atol=1e-9)
    assert kern._state.n_agents == 4


def test_bad_input_is_named() -> None:
    est = WindowEstimator(WindowParams(), (0.0, 0.0))
    with pytest.raises(ValueError, match="positions_m has 3 rows but ranges_m has 2"):
        est.update(np.zeros((3, 2)), np.ones(2), 0.0)
    with pytest.raises(ValueError, match="range_t_s has 1 entries but ranges_m has 2"):
        est.update(np.zeros((2, 2)), np.ones(2), 0.0, range_t_s=np.zeros(1))
    with pytest.raises(ValueError, match="sigma_v_mps must be > 0"):
        WindowEstimator(WindowParams(sigma_v_mps=0.0), (0.0, 0.0))
    with pytest.raises(ValueError, match="n_agents must be >= 1"):
        WindowState(np.zeros((1, 2)), 0, 2, TpeParams())


def test_numba_is_not_imported_by_importing_the_estimators() -> None:
    """Importing the estimator modules imports no numba and compiles nothing: the kernel is built (or loaded
    from numba's cache) by the first estimator constructed."""
    code = ("import sys; import groundstation.core.window_estimator, groundstation.core.batch_window, "
            "groundstation.core.estimators; print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "False"
    assert kernel() is kernel()  # built once per process
