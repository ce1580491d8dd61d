"""Unit tests of the central safety filter, ``groundstation/core/safety.py``."""

from __future__ import annotations

import math

import pytest

from groundstation.config import SafetyLimits
from groundstation.core.safety import FilteredCommand, filter_velocity

LIM = SafetyLimits(
    max_axis_speed_mps=2.0,
    max_horizontal_speed_mps=2.5,
    max_vertical_speed_mps=0.5,
    geofence_min_m=(-10.0, -10.0, 0.0),
    geofence_max_m=(10.0, 10.0, 5.0),
)
MID = (0.0, 0.0, 2.0)
DT = 0.1


def v(cmd: FilteredCommand) -> tuple[float, float, float]:
    return (cmd.vx_mps, cmd.vy_mps, cmd.vz_mps)


def test_command_inside_limits_passes_untouched() -> None:
    out = filter_velocity((1.0, -1.5, 0.2), MID, DT, LIM)
    assert v(out) == (1.0, -1.5, 0.2)
    assert out.limited == ()


@pytest.mark.parametrize(
    ("cmd", "expected"),
    [((3.0, 0.0, 0.0), (2.0, 0.0, 0.0)), ((0.0, -7.0, 0.0), (0.0, -2.0, 0.0)), ((-2.5, 1.0, 0.0), (-2.0, 1.0, 0.0))],
)
def test_per_axis_clamp(cmd, expected) -> None:
    out = filter_velocity(cmd, MID, DT, LIM)
    assert v(out) == pytest.approx(expected, abs=1e-12)
    assert out.limited == ("axis_speed",)


def test_norm_clamp_keeps_direction() -> None:
    # (1.8, 1.8) passes the axis clamp but its norm 2.55 exceeds 2.5
    out = filter_velocity((1.8, 1.8, 0.0), MID, DT, LIM)
    assert math.hypot(out.vx_mps, out.vy_mps) == pytest.approx(2.5, rel=1e-12)
    assert out.vx_mps == pytest.approx(out.vy_mps, rel=1e-12)
    assert out.limited == ("horizontal_speed",)
    out = filter_velocity((1.9, -1.2, 0.0), MID, DT, LIM)  # norm 2.247 < 2.5
    assert out.limited == ()
    lim = SafetyLimits(max_axis_speed_mps=10.0, max_horizontal_speed_mps=2.0)
    out = filter_velocity((3.0, -4.0, 0.0), MID, DT, lim)
    assert (out.vx_mps, out.vy_mps) == pytest.approx((1.2, -1.6), rel=1e-12)


def test_axis_then_norm_clamp() -> None:
    out = filter_velocity((5.0, 5.0, 0.0), MID, DT, LIM)
    # axis clamp to (2, 2), then norm clamp to 2.5 along the diagonal
    assert (out.vx_mps, out.vy_mps) == pytest.approx((2.5 / math.sqrt(2),) * 2, rel=1e-12)
    assert out.limited == ("axis_speed", "horizontal_speed")


@pytest.mark.parametrize(("vz", "expected"), [(2.0, 0.5), (-0.9, -0.5), (0.4, 0.4)])
def test_vertical_clamp(vz: float, expected: float) -> None:
    out = filter_velocity((0.0, 0.0, vz), MID, DT, LIM)
    assert out.vz_mps == expected
    assert (out.vx_mps, out.vy_mps) == (0.0, 0.0)
    assert ("vertical_speed" in out.limited) == (vz != expected)


@pytest.mark.parametrize(
    "cmd", [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.1, 0.2, -math.inf), (math.nan, math.nan, math.nan)]
)
def test_non_finite_is_a_hold(cmd) -> None:
    out = filter_velocity(cmd, MID, DT, LIM)
    assert v(out) == (0.0, 0.0, 0.0)
    assert out.limited == ("non_finite",)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_geofence_cuts_outward_component_at_the_max_wall(axis: int) -> None:
    pos = list(MID)
    pos[axis] = LIM.geofence_max_m[axis]
    cmd = [0.1, 0.1, 0.1]
    cmd[axis] = 0.4
    out = filter_velocity(tuple(cmd), tuple(pos), DT, LIM)
    got = v(out)
    assert got[axis] == 0.0
    for other in range(3):
        if other != axis:
            assert got[other] == pytest.approx(0.1)
    assert out.limited == ("geofence",)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_geofence_cuts_outward_component_at_the_min_wall(axis: int) -> None:
    pos = list(MID)
    pos[axis] = LIM.geofence_min_m[axis]
    cmd = [0.0, 0.0, 0.0]
    cmd[axis] = -0.4
    out = filter_velocity(tuple(cmd), tuple(pos), DT, LIM)
    assert v(out)[axis] == 0.0
    assert "geofence" in out.limited


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_geofence_lets_inward_motion_through(axis: int) -> None:
    pos = list(MID)
    pos[axis] = LIM.geofence_max_m[axis]
    cmd = [0.0, 0.0, 0.0]
    cmd[axis] = -0.4
    out = filter_velocity(tuple(cmd), tuple(pos), DT, LIM)
    assert v(out)[axis] == -0.4
    assert out.limited == ()
    pos[axis] = LIM.geofence_min_m[axis]
    cmd[axis] = 0.4
    out = filter_velocity(tuple(cmd), tuple(pos), DT, LIM)
    assert v(out)[axis] == 0.4
    assert out.limited == ()


def test_geofence_outside_the_box_still_cuts_outward_and_allows_inward() -> None:
    out = filter_velocity((1.0, 0.0, 0.0), (12.0, 0.0, 2.0), DT, LIM)
    assert out.vx_mps == 0.0 and "geofence" in out.limited
    out = filter_velocity((-1.0, 0.0, 0.0), (12.0, 0.0, 2.0), DT, LIM)
    assert out.vx_mps == -1.0


def test_geofence_reduces_to_reach_the_wall_exactly() -> None:
    # at x = 9.9 a 2 m/s command would reach 10.1 within the 0.1 s tick
    out = filter_velocity((2.0, 0.0, 0.0), (9.9, 0.0, 2.0), DT, LIM)
    assert out.vx_mps == pytest.approx(1.0, rel=1e-9)
    assert 9.9 + out.vx_mps * DT == pytest.approx(10.0, abs=1e-12)
    assert out.limited == ("geofence",)
    out = filter_velocity((0.0, -2.0, 0.0), (0.0, -9.95, 2.0), DT, LIM)
    assert out.vy_mps == pytest.approx(-0.5, rel=1e-9)


def test_reports_everything_it_limited_once_each() -> None:
    # x clamped by axis speed and then by the wall, z by the vertical limit and the floor
    out = filter_velocity((9.0, 0.0, -3.0), (10.0, 0.0, 0.0), DT, LIM)
    assert v(out) == (0.0, 0.0, 0.0)
    assert out.limited == ("axis_speed", "vertical_speed", "geofence")

