"""``batch_team_commands`` is ``team_commands`` team by team, to the last bit: random teams of 2 to 4
agents with estimates near and far (saturation), agents near each other (separation) and on top of
each other, near and beyond the box geofence, non-finite positions and altitudes, every health (the
excitation boost turning on and off), over several ticks (``groundstation/core/batch_control.py``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from groundstation.core.batch_control import batch_team_commands, supports
from groundstation.core.controller import DascParams
from groundstation.core.encircle import BoostState, team_commands
from groundstation.core.estimator import EstimateHealth
from groundstation.core.safety import SafetyLimits

HEALTHS = list(EstimateHealth)


def teams(gen: np.random.Generator, k_n: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    centre = gen.uniform(-30, 30, (k_n, 1, 2))
    x = centre + gen.normal(0, 2.0, (k_n, n, 2)) * gen.choice([0.05, 1.0, 5.0], (k_n, 1, 1))
    same = gen.random(k_n) < 0.05
    x[same, 1] = x[same, 0]  # on top of each other
    edge = gen.random(k_n) < 0.1
    x[edge, :, 0] = 19.9 + gen.uniform(-0.5, 1.0, (int(edge.sum()), n))  # at / beyond the fence (20 m)
    x[gen.random((k_n, n)) < 0.02] = np.nan
    s_hat = centre[:, 0] + gen.normal(0, 1.0, (k_n, 2)) * gen.choice([0.1, 1.0, 20.0], (k_n, 1))
    z = gen.uniform(0.0, 3.0, (k_n, n))
    z[gen.random((k_n, n)) < 0.02] = np.nan
    return x, z, s_hat


@pytest.mark.parametrize("n", [2, 3, 4])
def test_batch_team_commands_equal_team_commands(n: int) -> None:
    gen = np.random.default_rng(n)
    k_n, ticks = 300, 6
    ctrl = DascParams()
    lim = SafetyLimits(geofence_min_m=(-20.0, -20.0, 0.0), geofence_max_m=(20.0, 20.0, 2.5), min_separation_m=1.0,
                       max_horizontal_speed_mps=4.0)
    per_b = [BoostState() for _ in range(k_n)]
    bat_b = [BoostState() for _ in range(k_n)]
    seen: set[str] = set()
    for k in range(ticks):
        x, z, s_hat = teams(gen, k_n, n)
        health = [HEALTHS[i] for i in gen.integers(0, len(HEALTHS), k_n)]
        step_s = 0.1 if k % 2 else 0.05
        got = batch_team_commands(k, x, z, s_hat, health, bat_b, ctrl, lim, step_s)
        for j in range(k_n):
            tc = team_commands(k, x[j], list(z[j]), s_hat[j], health[j], per_b[j], ctrl, lim, step_s)
            want = np.array([[c.vx_mps, c.vy_mps, c.vz_mps] for c in tc.commands])
            seen.update(r for c in tc.commands for r in c.limited)
            np.testing.assert_array_equal(got.velocity_mps[j], want)
            np.testing.assert_array_equal(got.yaw_rad[j], tc.yaw_rad)
            assert got.boost_changed[j] == tc.boost_changed
            assert bat_b[j] == per_b[j]
    assert any(b.extra_phase_rad for b in per_b)
    # every branch of the filter was taken
    assert {"separation", "geofence", "non_finite", "axis_speed", "horizontal_speed", "vertical_speed"} <= seen, seen


def test_unsupported_parameters_are_refused() -> None:
    lim = SafetyLimits()
    assert supports(DascParams(), lim, 0.1)
    assert not supports(DascParams(predictive=True), lim, 0.1)
    assert not supports(DascParams(), dataclasses.replace(lim, max_accel_mps2=2.0), 0.1)
    assert not supports(DascParams(), dataclasses.replace(lim, geofence_polygon_m=((0, 0), (1, 0), (0, 1))), 0.1)
    with pytest.raises(ValueError, match="team by team"):
        batch_team_commands(0, np.zeros((1, 2, 2)), np.zeros((1, 2)), np.zeros((1, 2)), [EstimateHealth.OK],
                            [BoostState()], DascParams(predictive=True), lim, 0.1)
    with pytest.raises(ValueError, match="expected"):
        batch_team_commands(0, np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), [EstimateHealth.OK],
                            [BoostState()], DascParams(), lim, 0.1)
    assert math.isfinite(batch_team_commands(0, np.zeros((0, 2, 2)), np.zeros((0, 2)), np.zeros((0, 2)), [], [],
                                             DascParams(), lim, 0.1).velocity_mps.sum())
