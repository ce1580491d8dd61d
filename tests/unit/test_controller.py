"""Unit tests of the DASC controller, ``groundstation/core/controller.py`` (paper eqs. (1), (10)-(12))."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.core.controller import (
    DascParams,
    as_error,
    body_to_world,
    dasc_raw,
    dasc_step,
    displacement_to_velocity,
    facing_yaw,
    formation_offsets,
    rotation,
    saturate,
    velocity_to_displacement,
    world_to_body,
    zeta,
)
from groundstation.core.estimator import TpeParams, TpeState, tpe_update
from groundstation.core.target import EscapingTarget, TargetParams

NO_SAT = DascParams(max_step_m=math.inf)


# --------------------------------------------------------------------------- eq. (12)


def test_as_error_follows_eq12_without_saturation() -> None:
    rng = np.random.default_rng(42)
    target = EscapingTarget(TargetParams(), np.random.default_rng(0))
    params = NO_SAT
    alpha = params.alpha
    x = np.array([[0.0, 1.2], [0.0, 2.4]])
    s = target.position_m.copy()
    e_s = as_error(x, s)
    e_s_rec = e_s.copy()  # the recursion run on its own from e_s(0)
    jumps_seen = 0
    for k in range(300):
        s_hat = s + rng.normal(0.0, 0.3, 2)  # an arbitrary estimate
        e_hat = s - s_hat
        u, _ = dasc_step(k, x, s_hat, params)
        x = x + u
        s_next, jumped = target.step(k)
        jumps_seen += int(jumped)
        h = s_next - s
        predicted = (1.0 + alpha) * e_s + 2.0 * alpha * e_hat - 2.0 * h
        e_s_rec = (1.0 + alpha) * e_s_rec + 2.0 * alpha * e_hat - 2.0 * h
        s = s_next
        e_s = as_error(x, s)
        np.testing.assert_allclose(e_s, predicted, rtol=0, atol=1e-12)
        np.testing.assert_allclose(e_s, e_s_rec, rtol=0, atol=1e-12)
    assert jumps_seen >= 3  # the trajectory did exercise the impulsive term


def test_eq12_fails_for_a_wrong_gain() -> None:
    # The recursion check above is sharp: with another alpha in the formula it does not hold.
    x = np.array([[0.0, 1.2], [0.0, 2.4]])
    s = np.zeros(2)
    s_hat = np.array([0.3, -0.2])
    u, _ = dasc_step(0, x, s_hat, NO_SAT)
    e_next = as_error(x + u, s)
    wrong = (1.0 - 0.8) * as_error(x, s) + 2.0 * -0.8 * (s - s_hat)
    assert np.linalg.norm(e_next - wrong) > 1e-3


def test_dasc_raw_is_eq10_for_two_agents() -> None:
    rng = np.random.default_rng(1)
    params = DascParams(alpha=-0.6, radius_m=1.5, omega_rad_per_tick=0.2, phase_rad=0.3)
    for k in range(20):
        x = rng.normal(0.0, 5.0, (2, 2))
        s_hat = rng.normal(0.0, 5.0, 2)
        a = 0.2 * k + 0.3
        z = 1.5 * np.array([math.sin(a), math.cos(a)])
        u = dasc_raw(k, x, s_hat, params)
        np.testing.assert_allclose(u[0], -0.6 * (x[0] - s_hat + z), atol=1e-12)
        np.testing.assert_allclose(u[1], -0.6 * (x[1] - s_hat - z), atol=1e-12)


def test_fixed_point_is_the_formation_around_the_estimate() -> None:
    # With s_hat fixed and no saturation the agents converge to s_hat - offset_i(k)... rotating.
    params = NO_SAT
    s_hat = np.array([1.0, -2.0])
    x = np.array([[10.0, 10.0], [-5.0, 3.0], [0.0, 0.0]])
    for k in range(200):
        u, _ = dasc_step(k, x, s_hat, params)
        x = x + u
    # distance to the estimate approaches r (within the per-tick rotation lag)
    dist = np.linalg.norm(x - s_hat, axis=1)
    np.testing.assert_allclose(dist, dist[0], rtol=1e-9)
    assert 1.5 < dist[0] < 2.5
    np.testing.assert_allclose(as_error(x, s_hat), 0.0, atol=1e-9)


# --------------------------------------------------------------------------- offsets


@pytest.mark.parametrize("k", [0, 1, 5, 12, 23, 24, 37, 47, 1000])
def test_zeta_is_the_papers_preset_trajectory(k: int) -> None:
    expected = np.array([2.0 * math.sin(k * math.pi / 24.0), 2.0 * math.cos(k * math.pi / 24.0)])
    np.testing.assert_allclose(zeta(k, DascParams()), expected, rtol=0, atol=1e-13)
    assert np.linalg.norm(zeta(k, DascParams())) == pytest.approx(2.0, rel=1e-15)


def test_zeta_period_is_48_ticks() -> None:
    p = DascParams()
    for k in range(48):
        np.testing.assert_allclose(zeta(k + 48, p), zeta(k, p), atol=1e-12)


@pytest.mark.parametrize("k", [0, 1, 7, 30])
def test_two_agent_offsets_are_plus_and_minus_zeta(k: int) -> None:
    p = DascParams()
    off = formation_offsets(k, 2, p)
    assert off.shape == (2, 2)
    np.testing.assert_array_equal(off[0], zeta(k, p))
    np.testing.assert_allclose(off[1], -zeta(k, p), rtol=0, atol=1e-15)


@pytest.mark.parametrize("k", [0, 7])
def test_two_agent_offsets_are_exactly_minus_zeta(k: int) -> None:
    p = DascParams()
    off = formation_offsets(k, 2, p)
    np.testing.assert_array_equal(off[1], -zeta(k, p))


@pytest.mark.parametrize("n", [3, 4, 5, 6, 7, 8])
def test_n_offsets_evenly_spaced_on_the_circle(n: int) -> None:
    p = DascParams(radius_m=3.0)
    for k in (0, 5, 17):
        off = formation_offsets(k, n, p)
        assert off.shape == (n, 2)
        np.testing.assert_allclose(np.linalg.norm(off, axis=1), 3.0, rtol=1e-14)
        np.testing.assert_allclose(off[0], zeta(k, p), atol=1e-14)
        # consecutive offsets are 2 pi / N apart, counter-clockwise
        for i in range(n):
            a, b = off[i], off[(i + 1) % n]
            step = math.atan2(a[0] * b[1] - a[1] * b[0], float(a @ b))
            assert step == pytest.approx(2.0 * math.pi / n, abs=1e-12)
        # every pairwise angle is a multiple of 2 pi / N and all are distinct points
        for i in range(n):
            for j in range(i + 1, n):
                cosang = float(off[i] @ off[j]) / 9.0
                ang = math.acos(max(-1.0, min(1.0, cosang)))
                m = (j - i) % n
                expected = min(m, n - m) * 2.0 * math.pi / n
                assert ang == pytest.approx(expected, abs=1e-7)
        np.testing.assert_allclose(off.sum(axis=0), 0.0, atol=1e-13)


def test_zero_agents_has_no_offsets() -> None:
    assert formation_offsets(3, 0, DascParams()).shape == (0, 2)


# --------------------------------------------------------------------------- saturation, yaw


def test_saturation_clamps_each_axis_to_half_a_metre() -> None:
    p = DascParams()
    assert p.max_step_m == 0.5
    s_hat = np.zeros(2)
    off = formation_offsets(0, 3, p)
    # agent 1 sits close to its formation point, the others far away
    x = np.array([[10.0, -10.0], s_hat - off[1] + [0.1, -0.2], [0.0, 3.0]])
    raw = dasc_raw(0, x, s_hat, p)
    u, _ = dasc_step(0, x, s_hat, p)
    assert np.all(np.abs(u) <= 0.5)
    np.testing.assert_array_equal(u, np.clip(raw, -0.5, 0.5))
    # the clamp is per axis, not a norm clamp: a large (1, -1) step stays diagonal
    np.testing.assert_array_equal(u[0], [-0.5, 0.5])
    # components inside the limit are untouched
    small = np.abs(raw) < 0.5
    assert small.any()
    np.testing.assert_array_equal(u[small], raw[small])


def test_saturate_direct() -> None:
    d = np.array([[0.7, -0.2], [-3.0, 0.5], [0.5, -0.5]])
    np.testing.assert_array_equal(saturate(d, 0.5), [[0.5, -0.2], [-0.5, 0.5], [0.5, -0.5]])
    np.testing.assert_array_equal(saturate(d, math.inf), d)


def test_yaw_faces_the_estimate() -> None:
    rng = np.random.default_rng(9)
    x = rng.normal(0.0, 4.0, (6, 2))
    s_hat = np.array([0.5, -1.0])
    yaw = facing_yaw(x, s_hat)
    expected = np.arctan2(s_hat[1] - x[:, 1], s_hat[0] - x[:, 0])
    np.testing.assert_allclose(yaw, expected, rtol=0, atol=1e-15)
    # facing: moving forward along yaw reduces the distance to the estimate
    for xi, phi in zip(x, yaw, strict=True):
        fwd = np.array([math.cos(phi), math.sin(phi)])
        np.testing.assert_allclose(fwd * np.linalg.norm(s_hat - xi), s_hat - xi, atol=1e-12)
    _, yaw2 = dasc_step(3, x, s_hat, DascParams())
    np.testing.assert_array_equal(yaw2, yaw)


def test_yaw_quadrants() -> None:
    s_hat = np.zeros(2)
    x = np.array([[-1.0, 0.0], [0.0, -1.0], [1.0, 0.0], [0.0, 1.0]])
    np.testing.assert_allclose(facing_yaw(x, s_hat), [0.0, math.pi / 2, math.pi, -math.pi / 2], atol=1e-15)


# --------------------------------------------------------------------------- frames


def test_world_body_round_trip_for_random_yaw() -> None:
    rng = np.random.default_rng(77)
    for _ in range(200):
        vx, vy = rng.normal(0.0, 3.0, 2)
        yaw = float(rng.uniform(-4 * math.pi, 4 * math.pi))
        f, left = world_to_body(vx, vy, yaw)
        wx, wy = body_to_world(f, left, yaw)
        assert wx == pytest.approx(vx, abs=1e-12)
        assert wy == pytest.approx(vy, abs=1e-12)
        b2 = world_to_body(*body_to_world(vx, vy, yaw), yaw)
        assert b2 == pytest.approx((vx, vy), abs=1e-12)
        assert math.hypot(f, left) == pytest.approx(math.hypot(vx, vy), rel=1e-12)


def test_body_to_world_is_eq1() -> None:
    rng = np.random.default_rng(5)
    for _ in range(100):
        x, y = rng.normal(0.0, 10.0, 2)
        dxp, dyp = rng.normal(0.0, 1.0, 2)
        phi = float(rng.uniform(-math.pi, math.pi))
        wx, wy = body_to_world(dxp, dyp, phi)
        assert x + wx == pytest.approx(x + dxp * math.cos(phi) - dyp * math.sin(phi), abs=1e-12)
        assert y + wy == pytest.approx(y + dxp * math.sin(phi) + dyp * math.cos(phi), abs=1e-12)


def test_body_frame_axes() -> None:
    # yaw pi/2: forward is north, left is west
    assert body_to_world(1.0, 0.0, math.pi / 2) == pytest.approx((0.0, 1.0), abs=1e-15)
    assert body_to_world(0.0, 1.0, math.pi / 2) == pytest.approx((-1.0, 0.0), abs=1e-15)
    assert world_to_body(0.0, 1.0, math.pi / 2) == pytest.approx((1.0, 0.0), abs=1e-15)


def test_displacement_to_velocity() -> None:
    u = np.array([[0.05, -0.5], [0.0, 0.3]])
    np.testing.assert_allclose(displacement_to_velocity(u, 0.1), 10.0 * u, rtol=1e-15)
    np.testing.assert_allclose(velocity_to_displacement(displacement_to_velocity(u, 0.1), 0.1), u, rtol=1e-15)
    for bad in (0.0, -0.1):
        with pytest.raises(ValueError, match="dt_s"):
            displacement_to_velocity(u, bad)


def test_as_error_two_agents_is_the_papers_definition() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        x1, x2, s = rng.normal(0.0, 5.0, (3, 2))
        np.testing.assert_allclose(as_error(np.array([x1, x2]), s), (x1 - s) + (x2 - s), atol=1e-13)


def test_as_error_n_agents_is_twice_centroid_offset() -> None:
    x = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    np.testing.assert_allclose(as_error(x, np.zeros(2)), 0.0, atol=1e-15)
    np.testing.assert_allclose(as_error(x + np.array([0.5, 0.0]), np.zeros(2)), [1.0, 0.0], atol=1e-15)
    np.testing.assert_array_equal(as_error(np.zeros((0, 2)), np.zeros(2)), [0.0, 0.0])


def test_rotation_matrix() -> None:
    np.testing.assert_allclose(rotation(math.pi / 2) @ np.array([1.0, 0.0]), [0.0, 1.0], atol=1e-15)
    r = rotation(0.7)
    np.testing.assert_allclose(r @ r.T, np.eye(2), atol=1e-15)


# --------------------------------------------------------------------------- closed loop, the paper's scenario


def test_closed_loop_paper_scenario_settles() -> None:
    tpe = TpeParams()
    dasc = DascParams()
    target = EscapingTarget(TargetParams(), np.random.default_rng(0))
    x = np.array([[0.0, 1.2], [0.0, 2.4]])
    state = TpeState.initial(tpe, (0.0, 0.0))
    e_s, e_hat = [], []
    for k in range(300):
        s = target.position_m.copy()
        d = np.linalg.norm(x - s, axis=1)
        state, est = tpe_update(state, x, d, tpe)
        u, _ = dasc_step(k, x, est.position_m, dasc)
        assert np.all(np.abs(u) <= 0.5)
        e_s.append(float(np.linalg.norm(as_error(x, s))))
        e_hat.append(float(np.linalg.norm(s - est.position_m)))
        x = x + u
        target.step(k)
    jumps = target.jump_ticks
    assert jumps[0] == 0 and len(jumps) >= 4
    settled = [
        k for k in range(30, 300) if k - max(j for j in jumps if j <= k) >= 20
    ]
    assert len(settled) > 100
    assert max(e_s[k] for k in settled) < 0.5
    assert max(e_hat[k] for k in settled) < 0.25
    # and right after a jump the errors do grow: the test would see a loop that ignores the target
    assert max(e_s[j + 1] for j in jumps[1:] if j + 1 < 300) > 0.5
