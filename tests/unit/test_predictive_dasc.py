"""The predictive DASC (controller.predictive): exactly eq. (10) without a velocity, zero settled |e_s|
under a constant drift, and the error recursion of docs/architecture.md. Pure, on constructed targets."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from groundstation.config import ConfigError, load, paper_scenario
from groundstation.core.controller import DascParams, as_error, dasc_raw, dasc_step, facing_yaw, saturate
from groundstation.core.encircle import BoostState, team_commands
from groundstation.core.estimator import EstimateHealth, PaperTpe, TpeParams
from groundstation.core.safety import SafetyLimits
from groundstation.core.window_estimator import WindowEstimator, WindowParams

DT_S = 0.1
X0 = np.array([[0.3, 1.2], [-0.4, 2.4]])
DRIFT_M = np.array([0.02, -0.012])  # per tick


def _loop(params: DascParams, steps: int, velocity: bool, plant_latency_s: float = 0.0,
          s_err_m: np.ndarray | None = None) -> list[float]:
    """Agents x(k+1) = x(k) + u(k) (eq. 2), or with a command latency L: the previous command flies
    for L of the tick, x(k+1) = x(k) + (L/dt) u(k-1) + (1 - L/dt) u(k); target s(k+1) = s(k) + h.
    The estimate is the truth (plus ``s_err_m``) and its velocity h / dt. Returns |e_s| per tick."""
    x, s = X0.copy(), np.array([0.5, 0.0])
    last_u = np.zeros((2, 2))
    lam = plant_latency_s / DT_S
    out = []
    for k in range(steps):
        s_hat = s + (s_err_m if s_err_m is not None else 0.0)
        v = DRIFT_M / DT_S if velocity else None
        u, _ = dasc_step(k, x, s_hat, params, v, DT_S, last_u / DT_S)
        out.append(float(np.linalg.norm(as_error(x, s))))
        x, s = x + lam * last_u + (1 - lam) * u, s + DRIFT_M
        last_u = u
    return out


def test_no_velocity_is_exactly_eq10() -> None:
    p = dataclasses.replace(DascParams(), predictive=True, command_latency_s=0.3, response_lag_s=0.2)
    for k in (0, 7, 123):
        u10, yaw10 = dasc_step(k, X0, np.array([0.1, 0.2]), DascParams())
        u, yaw = dasc_step(k, X0, np.array([0.1, 0.2]), p, None, DT_S, np.ones((2, 2)))
        assert np.array_equal(u, u10) and np.array_equal(yaw, yaw10)
        assert np.array_equal(u10, saturate(dasc_raw(k, X0, np.array([0.1, 0.2]), DascParams()), 0.5))
        # a velocity is ignored unless the option is on, and a non-finite one falls back to eq. (10)
        u2, _ = dasc_step(k, X0, np.array([0.1, 0.2]), DascParams(), np.array([1.0, 2.0]), DT_S)
        assert np.array_equal(u2, u10)
        u3, _ = dasc_step(k, X0, np.array([0.1, 0.2]), p, np.array([math.nan, 0.0]), DT_S)
        assert np.array_equal(u3, u10)


def test_team_commands_default_ignores_the_velocity() -> None:
    from groundstation.core.controller import formation_offsets
    near = np.array([0.1, 0.2]) - formation_offsets(5, 2, DascParams()) + 0.05  # small commands: no limit acts
    args = (5, near, [1.0, 1.0], np.array([0.1, 0.2]), EstimateHealth.OK)
    a = team_commands(*args, BoostState(), DascParams(), SafetyLimits(), DT_S, [None, None])
    b = team_commands(*args, BoostState(), DascParams(), SafetyLimits(), DT_S, [None, None],
                      np.array([0.3, -0.2]))
    assert a.commands == b.commands and np.array_equal(a.yaw_rad, b.yaw_rad)
    c = team_commands(*args, BoostState(), dataclasses.replace(DascParams(), predictive=True), SafetyLimits(),
                      DT_S, [None, None], np.array([0.3, -0.2]))
    # on: every agent's velocity gains the target's (0.3, -0.2) m/s, nothing else changes (horizon 0)
    for ca, cc in zip(a.commands, c.commands, strict=True):
        assert cc.vx_mps == pytest.approx(ca.vx_mps + 0.3) and cc.vy_mps == pytest.approx(ca.vy_mps - 0.2)


def test_constant_drift_is_tracked_with_zero_settled_error() -> None:
    eq10 = _loop(DascParams(), 200, velocity=True)  # the option off: the velocity is not used
    pred = _loop(dataclasses.replace(DascParams(), predictive=True), 200, velocity=True)
    lag = 2 * float(np.linalg.norm(DRIFT_M)) / 0.85  # eq. (10)'s floor, 2 |h| / |alpha|
    assert max(eq10[100:]) == pytest.approx(lag, rel=1e-9) and min(eq10[100:]) == pytest.approx(lag, rel=1e-9)
    assert max(pred[100:]) < 1e-12
    # a plant with a command latency: eq. (10) is worse, the predictive law with that latency
    # (a Smith predictor: the agents' last commands say where they are when the command acts) still zero
    pred_h = _loop(dataclasses.replace(DascParams(), predictive=True, command_latency_s=0.08), 200,
                   velocity=True, plant_latency_s=0.08)
    assert max(pred_h[100:]) < 1e-12
    eq10_h = _loop(DascParams(), 200, velocity=True, plant_latency_s=0.08)
    assert max(eq10_h[100:]) == pytest.approx(lag, rel=1e-6)  # (the latency does not move its fixed point)
    # no velocity known: eq. (10)'s floor again
    assert max(_loop(dataclasses.replace(DascParams(), predictive=True), 200, velocity=False)[100:]) == \
        pytest.approx(lag, rel=1e-9)


@pytest.mark.parametrize("predictive", [False, True])
def test_error_recursion(predictive: bool) -> None:
    """e_s(k+1) = (1 + alpha) e_s(k) + 2 alpha (s - s_hat)(k) - 2 (h(k) - [predictive] v_hat dt),
    and its fixed point e_s = -2 (s - s_hat) + 2 (h - [predictive] v_hat dt) / alpha."""
    p = dataclasses.replace(DascParams(max_step_m=math.inf), predictive=predictive)
    rng = np.random.default_rng(3)
    x, s = X0.copy(), np.array([0.5, 0.0])
    for k in range(50):
        s_hat, v_hat = s + rng.normal(0, 0.05, 2), rng.normal(0, 0.3, 2)
        h = rng.normal(0, 0.03, 2)
        u, _ = dasc_step(k, x, s_hat, p, v_hat, DT_S)
        e0 = as_error(x, s)
        x, s = x + u, s + h
        want = (1 + p.alpha) * e0 + 2 * p.alpha * (s - h - s_hat) - 2 * (h - (v_hat * DT_S if predictive else 0.0))
        np.testing.assert_allclose(as_error(x, s), want, atol=1e-12)
    # the fixed point with a constant estimate error: e_s = -2 e_hat under the predictive law
    err = np.array([0.01, -0.004])
    pred = _loop(dataclasses.replace(DascParams(), predictive=True), 200, velocity=True, s_err_m=err)
    assert pred[-1] == pytest.approx(2 * float(np.linalg.norm(err)), rel=1e-9)


def test_predictive_faces_the_aim_point() -> None:
    p = dataclasses.replace(DascParams(), predictive=True, command_latency_s=0.5)
    v = np.array([1.0, 0.0])
    _, yaw = dasc_step(0, X0, np.zeros(2), p, v, DT_S)
    np.testing.assert_allclose(yaw, facing_yaw(X0, np.array([0.5, 0.0])))


def test_estimate_velocity() -> None:
    est = WindowEstimator(WindowParams(), (0.0, 0.0))
    p = DascParams()
    s = np.zeros(2)
    from groundstation.core.controller import formation_offsets
    for k in range(40):
        x = s[None, :] - formation_offsets(k, 2, p)
        e = est.update(x, np.linalg.norm(x - s, axis=1), k * DT_S, 0.0)
        s = s + DRIFT_M
    assert e.velocity_mps is not None
    np.testing.assert_allclose(e.velocity_mps, DRIFT_M / DT_S, atol=1e-9)
    no_v = WindowEstimator(dataclasses.replace(WindowParams(), velocity=False), (0.0, 0.0))
    assert no_v.update(X0, np.array([1.0, 2.0]), 0.0).velocity_mps is None
    assert PaperTpe(TpeParams()).update(X0, np.array([1.0, 2.0])).velocity_mps is None


def test_config_keys(tmp_path: Path) -> None:
    assert paper_scenario().controller.predictive is False  # the default stays eq. (10)
    f = tmp_path / "c.toml"
    f.write_text("[controller]\npredictive = true\ncommand_latency_s = 0.05\nresponse_lag_s = 0.03\n")
    c = load(f).controller
    assert c.predictive and c.horizon_s == pytest.approx(0.08)
    for bad in ('predictive = "yes"', "command_latency_s = -0.1", "response_lag_s = inf", "response_lag_s = 0.1"):
        f.write_text(f"[controller]\n{bad}\n")
        with pytest.raises(ConfigError):
            load(f)


def test_closed_loop_with_the_true_target_has_no_settled_error() -> None:
    """The paper scenario (turning drift, jumps) in the offline loop, the controller given the true
    position and velocity: eq. (10) settles at 2 |h| / |alpha|, the predictive DASC at zero."""
    from groundstation.app.offline import simulate
    from groundstation.core.metrics import settled_mask

    cfg = paper_scenario()
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, seed=1))
    pred = cfg.replace(controller=dataclasses.replace(cfg.controller, predictive=True))
    for c, want in ((cfg, 2 * 0.02 / 0.85), (pred, 0.0)):
        tr = simulate(c, 300, oracle=True)["target"]
        settled = settled_mask(np.arange(300), tr.jumps)
        assert settled.sum() > 50
        assert float(np.max(tr.as_err_m[settled])) == pytest.approx(want, abs=2e-4)


def test_bench_controller_choice() -> None:
    from groundstation.app.bench_estimators import run

    with pytest.raises(ValueError, match="unknown controller"):
        run(seeds=1, ticks=10, workers=1, controller="pid")


def test_a_horizon_the_plant_lacks_is_unstable_beyond_0_68_tick() -> None:
    """docs/architecture.md: with no latency in the plant, z^2 - (1 + alpha + alpha l) z + alpha l has a root
    beyond -1 once l > -(2 + alpha) / (2 alpha) = 0.676 tick; with that latency really there it is fine."""
    limit_ticks = -(2 - 0.85) / (2 * -0.85)
    for ticks, diverges in ((limit_ticks - 0.05, False), (limit_ticks + 0.05, True)):
        p = dataclasses.replace(DascParams(max_step_m=math.inf), predictive=True, command_latency_s=ticks * DT_S)
        assert (_loop(p, 400, velocity=True)[-1] > 1.0) is diverges
        assert _loop(p, 400, velocity=True, plant_latency_s=ticks * DT_S)[-1] < 1e-9
