"""The controller's compiled kernel (``groundstation/core/control_kernel.py``) against the numpy arithmetic it
replaced (``control_oracle.py``, kept verbatim): random teams of 2 to 6 agents over the filter's branches (as
``test_batch_control.py``), per team and batched. The two agree to a few 1e-15 m/s in velocity and 1e-15 rad in
yaw, with the same ``limited`` reasons and boost states; they are not equal to the last bit (the C library's
``hypot`` and ``atan2`` against CPython's ``math.hypot`` and numpy's ``arctan2``, two products and a sum against
``matmul``). What the kernel does not do goes ``team_commands``' numpy path, which still gives the oracle's
figures to the last bit.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from control_oracle import numpy_batch_team_commands, numpy_team_commands
from test_batch_control import HEALTHS, teams

from groundstation.core import control_kernel
from groundstation.core.batch_control import batch_team_commands
from groundstation.core.controller import DascParams
from groundstation.core.encircle import BoostState, team_commands
from groundstation.core.safety import SafetyLimits

LIM = SafetyLimits(geofence_min_m=(-20.0, -20.0, 0.0), geofence_max_m=(20.0, 20.0, 2.5), min_separation_m=1.0,
                   max_horizontal_speed_mps=4.0)
V_TOL_MPS = 1e-14
YAW_TOL_RAD = 2e-15


@pytest.fixture
def kernel_calls(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Counts the teams that went through the compiled kernel."""
    calls: list[int] = []
    real = control_kernel.control_teams

    def counted(*args: object) -> object:
        calls.append(args[4].shape[0])  # type: ignore[attr-defined]
        return real(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(control_kernel, "control_teams", counted)
    return calls


def _velocities(tc: object) -> np.ndarray:
    return np.array([[c.vx_mps, c.vy_mps, c.vz_mps] for c in tc.commands])  # type: ignore[attr-defined]


@pytest.mark.parametrize("n", [2, 3, 6])
def test_per_team_kernel_agrees_with_the_numpy_code(n: int, kernel_calls: list[int]) -> None:
    gen = np.random.default_rng(100 + n)
    k_n = 150
    ctrl = DascParams()
    mine = [BoostState() for _ in range(k_n)]
    theirs = [BoostState() for _ in range(k_n)]
    seen: set[str] = set()
    worst_v = worst_yaw = 0.0
    for k in range(6):
        x, z, s_hat = teams(gen, k_n, n)
        health = [HEALTHS[i] for i in gen.integers(0, len(HEALTHS), k_n)]
        step_s = 0.1 if k % 2 else 0.05
        for j in range(k_n):
            got = team_commands(k, x[j], list(z[j]), s_hat[j], health[j], mine[j], ctrl, LIM, step_s)
            want = numpy_team_commands(k, x[j], list(z[j]), s_hat[j], health[j], theirs[j], ctrl, LIM, step_s)
            worst_v = max(worst_v, float(np.abs(_velocities(got) - _velocities(want)).max()))
            dyaw = np.abs(got.yaw_rad - want.yaw_rad)
            assert np.array_equal(np.isnan(got.yaw_rad), np.isnan(want.yaw_rad))
            worst_yaw = max(worst_yaw, float(np.nanmax(dyaw, initial=0.0)))
            assert [c.limited for c in got.commands] == [c.limited for c in want.commands]
            assert got.boost_changed == want.boost_changed
            assert mine[j] == theirs[j]
            seen.update(r for c in got.commands for r in c.limited)
    assert len(kernel_calls) == 6 * k_n
    assert worst_v <= V_TOL_MPS and worst_yaw <= YAW_TOL_RAD, (worst_v, worst_yaw)
    assert {"separation", "geofence", "non_finite", "axis_speed", "horizontal_speed", "vertical_speed"} <= seen


def test_batched_kernel_agrees_with_the_numpy_batch(kernel_calls: list[int]) -> None:
    gen = np.random.default_rng(7)
    k_n, n = 400, 4
    ctrl = DascParams()
    mine = [BoostState() for _ in range(k_n)]
    theirs = [BoostState() for _ in range(k_n)]
    for k in range(4):
        x, z, s_hat = teams(gen, k_n, n)
        health = [HEALTHS[i] for i in gen.integers(0, len(HEALTHS), k_n)]
        got = batch_team_commands(k, x, z, s_hat, health, mine, ctrl, LIM, 0.1)
        want = numpy_batch_team_commands(k, x, z, s_hat, health, theirs, ctrl, LIM, 0.1)
        assert float(np.abs(got.velocity_mps - want.velocity_mps).max()) <= V_TOL_MPS
        assert float(np.nanmax(np.abs(got.yaw_rad - want.yaw_rad))) <= YAW_TOL_RAD
        assert got.boost_changed == want.boost_changed
        assert mine == theirs
    assert kernel_calls == [k_n] * 4


@pytest.mark.parametrize("case", ["predictive", "lag", "accel", "polygon", "per_agent"])
def test_what_the_kernel_does_not_do_is_the_numpy_code_to_the_bit(case: str, kernel_calls: list[int]) -> None:
    gen = np.random.default_rng(3)
    n = 3
    ctrl, lim = DascParams(), LIM
    limits: SafetyLimits | list[SafetyLimits] = lim
    if case == "predictive":
        ctrl = DascParams(predictive=True, command_latency_s=0.05, response_lag_s=0.1)
    elif case == "lag":
        ctrl = DascParams(predictive=True, command_latency_s=0.05, response_lag_s=0.1, lag_from_velocity=True)
    elif case == "accel":
        limits = dataclasses.replace(lim, max_accel_mps2=3.0)
    elif case == "polygon":
        limits = dataclasses.replace(lim, geofence_polygon_m=((-25.0, -25.0), (21.0, -25.0), (21.0, 19.0)))
    else:
        limits = [lim, dataclasses.replace(lim, max_axis_speed_mps=1.0), lim]
    mine, theirs = BoostState(), BoostState()
    for k in range(40):
        x, z, s_hat = teams(gen, 1, n)
        prev = [None, *[tuple(v) for v in gen.normal(0, 2, (n - 1, 3))]]
        meas = [tuple(v) for v in gen.normal(0, 2, (n, 2))]
        vel = gen.normal(0, 0.3, 2)
        h = HEALTHS[k % len(HEALTHS)]
        got = team_commands(k, x[0], list(z[0]), s_hat[0], h, mine, ctrl, limits, 0.1, prev, vel, meas)
        want = numpy_team_commands(k, x[0], list(z[0]), s_hat[0], h, theirs, ctrl, limits, 0.1, prev, vel, meas)
        assert got.commands == want.commands
        np.testing.assert_array_equal(got.yaw_rad, want.yaw_rad)
        assert got.boost_changed == want.boost_changed and mine == theirs
    assert kernel_calls == []


def test_a_list_of_equal_limits_is_the_central_limits(kernel_calls: list[int]) -> None:
    """The service passes one limits object per agent; when they are all the same, the kernel runs."""
    gen = np.random.default_rng(5)
    x, z, s_hat = teams(gen, 1, 3)
    a = team_commands(3, x[0], list(z[0]), s_hat[0], HEALTHS[0], BoostState(), DascParams(), LIM, 0.1)
    b = team_commands(3, x[0], list(z[0]), s_hat[0], HEALTHS[0], BoostState(), DascParams(),
                      [LIM, dataclasses.replace(LIM), LIM], 0.1)
    assert a.commands == b.commands and a.boost_changed == b.boost_changed
    np.testing.assert_array_equal(a.yaw_rad, b.yaw_rad)
    assert kernel_calls == [1, 1]


def test_odd_inputs_take_the_numpy_path(kernel_calls: list[int]) -> None:
    """What the kernel is not given (a team with more positions than altitudes, a tick <= 0, no agents) goes
    the numpy path, with its results and errors."""
    x = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    got = team_commands(0, x, [1.0, 1.0], np.zeros(2), HEALTHS[0], BoostState(), DascParams(), LIM, 0.1)
    want = numpy_team_commands(0, x, [1.0, 1.0], np.zeros(2), HEALTHS[0], BoostState(), DascParams(), LIM, 0.1)
    assert got.commands == want.commands
    with pytest.raises(ValueError, match="dt_s"):
        team_commands(0, x[:2], [1.0, 1.0], np.zeros(2), HEALTHS[0], BoostState(), DascParams(), LIM, 0.0)
    assert team_commands(0, np.zeros((0, 2)), [], np.zeros(2), HEALTHS[0], BoostState(), DascParams(), LIM,
                         0.1).commands == []
    assert kernel_calls == []


def test_numba_is_not_imported_by_importing_the_controller() -> None:
    """Importing the controller modules imports no numba and compiles nothing."""
    code = ("import sys; import groundstation.core.encircle, groundstation.core.batch_control, "
            "groundstation.core.control_kernel; print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "False"


def test_every_caller_runs_the_one_compiled_version() -> None:
    """Read-only, strided or integer inputs are copied to what the kernel was compiled for, so no call compiles
    another version of it in the middle of a tick."""
    x = np.zeros((3, 2, 2))
    x[:, 1, 0] = 1.0
    x.setflags(write=False)
    s_hat = np.ones((3, 4))[:, ::2]
    batch_team_commands(1, x, np.ones((3, 2), dtype=np.int64), s_hat, [HEALTHS[0]] * 3,
                        [BoostState() for _ in range(3)], DascParams(), LIM, 0.1)
    team_commands(1, np.zeros((2, 4))[:, ::2], [1.0, 1.0], np.array([1, 1]), HEALTHS[0], BoostState(), DascParams(),
                  LIM, 0.1)
    team_commands(1, x[0], [1.0, 1.0], s_hat[0], HEALTHS[0], BoostState(), DascParams(), [LIM, LIM], 0.1)
    assert len(control_kernel.kernel().signatures) == 1
