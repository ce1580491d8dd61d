"""``controller.lag_from_velocity``: the predictive DASC's agent prediction ``x + L c + tau v`` (issue 7's Tello dry
run) on an exactly integrated plant, a first-order velocity lag ``tau`` behind a command latency ``L``."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from groundstation.config import ConfigError, check, paper_scenario
from groundstation.core.controller import DascParams, as_error, dasc_step, formation_offsets, predictive_raw

DT_S = 0.1
TAU_S = 0.15
LATENCY_S = 0.04


def fly(x: np.ndarray, v: np.ndarray, c: np.ndarray, h_s: float, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The plant ``tau v' = c - v``, ``x' = v`` over ``h_s`` with ``c`` constant, exactly."""
    decay = math.exp(-h_s / tau_s)
    return x + c * h_s + (v - c) * tau_s * (1.0 - decay), c + (v - c) * decay


def tick(x: np.ndarray, v: np.ndarray, c_old: np.ndarray, c_new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One tick: the previous command for the latency, then the new one."""
    x, v = fly(x, v, c_old, LATENCY_S, TAU_S)
    return fly(x, v, c_new, DT_S - LATENCY_S, TAU_S)


def test_the_prediction_moves_by_exactly_each_command() -> None:
    """x^p = x + L c(k-1) + tau v moves by dt c(k) each tick, whatever the commands (the Smith predictor's plant)."""
    rng = np.random.default_rng(3)
    x, v, c_old = np.zeros((2, 2)), np.array([[0.3, -0.2], [0.0, 1.0]]), np.zeros((2, 2))
    for _ in range(50):
        c_new = rng.uniform(-3.0, 3.0, (2, 2))
        pred = x + LATENCY_S * c_old + TAU_S * v
        x, v = tick(x, v, c_old, c_new)
        assert x + LATENCY_S * c_new + TAU_S * v == pytest.approx(pred + DT_S * c_new, abs=1e-12)
        c_old = c_new


def run_loop(params: DascParams, ticks: int = 200, jump_at: int = 100) -> np.ndarray:
    """Two agents around a target drifting at 0.2 m/s that jumps 1 m east at ``jump_at``, the estimate exact,
    through the lagged plant: |e_s| [m] after each tick."""
    drift = np.array([0.2, 0.1])
    x = np.array([[0.0, 2.0], [0.0, -2.0]])
    v = np.zeros((2, 2))
    c = np.zeros((2, 2))
    out = []
    for k in range(ticks):
        jump = np.array([1.0, 0.0]) if k >= jump_at else np.zeros(2)
        u, _ = dasc_step(k, x, drift * k * DT_S + jump, params, drift, DT_S, c, v)
        c_new = u / DT_S
        x, v = tick(x, v, c, c_new)
        c = c_new
        out.append(float(np.linalg.norm(as_error(x, drift * (k + 1) * DT_S + jump))))
    return np.array(out)


def settle_ticks(e_s: np.ndarray, after: int = 100, tol_m: float = 0.01) -> int | None:
    """Ticks after ``after`` until |e_s| stays within ``tol_m``."""
    post = e_s[after:]
    return next((i for i in range(len(post)) if bool(np.all(post[i:] < tol_m))), None)


def test_closed_loop_the_lag_leaves_no_settled_error_and_settles_sooner() -> None:
    base = DascParams(max_step_m=math.inf)
    lagged = dataclasses.replace(base, predictive=True, command_latency_s=LATENCY_S, response_lag_s=TAU_S,
                                 lag_from_velocity=True)
    clipped = dataclasses.replace(lagged, response_lag_s=DT_S - LATENCY_S - 0.01, lag_from_velocity=False)
    flag, clip, eq10 = run_loop(lagged), run_loop(clipped), run_loop(base)
    assert flag[90:100].max() < 1e-6 and flag[-1] < 1e-6  # no settled error, before and after the jump
    assert eq10[-1] > 0.04  # eq. (10) trails the drifting target (2 |h| / |alpha|)
    # the jump: the measured-velocity prediction settles in 9 ticks, the last-command one clipped below a tick
    # (what the config allows without the flag) in 20; eq. (10) never within 1 cm
    assert (settle_ticks(flag) or 99) <= 10 < (settle_ticks(clip) or 99)
    assert settle_ticks(eq10) is None


def test_off_by_default_and_ignored_without_velocities() -> None:
    x = np.array([[1.0, 2.0], [-1.0, -2.5]])
    s, vel, c, meas = np.array([0.1, 0.2]), np.array([0.3, -0.1]), np.array([[1.0, 0.5], [-1.0, 0.2]]), np.ones((2, 2))
    p = DascParams(predictive=True, command_latency_s=0.04, response_lag_s=0.05)
    plain = predictive_raw(3, x, s, vel, p, DT_S, c)[0]
    assert np.array_equal(predictive_raw(3, x, s, vel, p, DT_S, c, meas)[0], plain)
    on = dataclasses.replace(p, lag_from_velocity=True)
    assert np.array_equal(predictive_raw(3, x, s, vel, on, DT_S, c)[0], plain)
    want = p.alpha * (x + 0.04 * c + 0.05 * meas - (s + vel * 0.09)) + vel * DT_S
    got = predictive_raw(3, x, s, vel, on, DT_S, c, meas)[0]
    assert got == pytest.approx(want + p.alpha * formation_offsets(3, 2, p), abs=1e-12)


def test_the_config_lets_the_lag_exceed_a_tick_only_with_the_flag() -> None:
    cfg = paper_scenario()
    ctl = dataclasses.replace(cfg.controller, predictive=True, command_latency_s=LATENCY_S, response_lag_s=TAU_S)
    with pytest.raises(ConfigError, match=r"controller\.command_latency_s"):
        check(cfg.replace(controller=ctl))
    assert check(cfg.replace(controller=dataclasses.replace(ctl, lag_from_velocity=True))).controller.lag_from_velocity
    with pytest.raises(ConfigError, match=r"must be below dt_s with controller\.lag_from_velocity"):
        check(cfg.replace(controller=dataclasses.replace(ctl, lag_from_velocity=True, command_latency_s=cfg.dt_s)))
