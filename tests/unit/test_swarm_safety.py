"""Polygon geofence, minimum separation and the acceleration limit (groundstation/core/swarm_safety.py)."""

from __future__ import annotations

import math

import pytest

from groundstation.core.swarm_safety import (
    inside,
    keep_separation,
    limit_acceleration,
    nearest_on_boundary,
    polygon_fence,
    polygon_ok,
)

SQUARE = ((0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (0.0, 10.0))
L_SHAPE = ((0.0, 0.0), (10.0, 0.0), (10.0, 4.0), (4.0, 4.0), (4.0, 10.0), (0.0, 10.0))


def test_polygon_checks() -> None:
    assert polygon_ok(SQUARE) is None and polygon_ok(L_SHAPE) is None
    assert "3 vertices" in polygon_ok(((0.0, 0.0), (1.0, 1.0)))
    assert "area" in polygon_ok(((0.0, 0.0), (1.0, 1.0), (2.0, 2.0)))
    assert "cross" in polygon_ok(((0.0, 0.0), (10.0, 10.0), (10.0, 0.0), (0.0, 10.0)))
    assert "finite" in polygon_ok(((0.0, 0.0), (math.nan, 1.0), (1.0, 0.0)))


def test_inside_and_nearest() -> None:
    assert inside(L_SHAPE, (2.0, 8.0)) and not inside(L_SHAPE, (8.0, 8.0)) and inside(L_SHAPE, (10.0, 2.0))
    assert nearest_on_boundary(SQUARE, (5.0, 12.0)) == pytest.approx((5.0, 10.0))


def test_inside_a_command_never_crosses_the_boundary() -> None:
    v, changed = polygon_fence(SQUARE, (9.0, 5.0), (5.0, 0.0), 0.5)
    assert changed and v == pytest.approx((2.0, 0.0))  # reaches x = 10 exactly
    v, changed = polygon_fence(SQUARE, (5.0, 5.0), (1.0, 1.0), 0.1)
    assert not changed and v == (1.0, 1.0)
    # the inner corner of the L: a straight path from one arm to the other leaves the polygon
    v, changed = polygon_fence(L_SHAPE, (8.0, 2.0), (-10.0, 10.0), 0.5)
    assert changed and inside(L_SHAPE, (8.0 + v[0] * 0.5, 2.0 + v[1] * 0.5))


def test_outside_only_the_way_back_is_allowed() -> None:
    v, changed = polygon_fence(SQUARE, (12.0, 5.0), (1.0, 3.0), 0.1)  # further out and along
    assert changed and v == pytest.approx((0.0, 0.0))
    v, changed = polygon_fence(SQUARE, (12.0, 5.0), (-2.0, 3.0), 0.1)  # back in, and along
    assert changed and v == pytest.approx((-2.0, 0.0))


def test_separation_removes_the_approach_and_keeps_the_rest() -> None:
    pos = {"a": (0.0, 0.0), "b": (1.0, 0.0)}
    vel = {"a": (4.0, 1.0), "b": (0.0, 0.0)}
    out, changed = keep_separation(pos, vel, 0.1, 0.8)
    assert changed == {"a"} and out["a"] == pytest.approx((0.0, 1.0)) and out["b"] == (0.0, 0.0)
    out, changed = keep_separation(pos, {"a": (1.0, 0.0), "b": (0.0, 0.0)}, 0.1, 0.8)  # stays at 0.9 m
    assert not changed
    out, changed = keep_separation({"a": (0.0, 0.0), "b": (0.3, 0.0)}, {"a": (-2.0, 0.0), "b": (2.0, 0.0)}, 0.1, 0.8)
    assert not changed  # too close already: moving apart is allowed
    out, changed = keep_separation({"a": (0.0, 0.0), "b": (0.0, 0.0)}, {"a": (1.0, 0.0)}, 0.1, 0.8)
    assert changed == {"a"} and out["a"] == (0.0, 0.0)


def test_acceleration_is_bounded_and_slowing_down_is_not() -> None:
    v, changed = limit_acceleration((5.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.1, 4.0)
    assert changed and v == pytest.approx((0.4, 0.0, 0.0))
    v, changed = limit_acceleration((0.0, 0.0, 0.0), (5.0, 0.0, 0.0), 0.1, 4.0)
    assert not changed and v == (0.0, 0.0, 0.0)  # a stop is never delayed
    v, changed = limit_acceleration((-5.0, 0.0, 0.0), (5.0, 0.0, 0.0), 0.1, 4.0)
    assert changed and v == pytest.approx((4.6, 0.0, 0.0))  # a reversal ramps
    v, changed = limit_acceleration((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), 0.1, 4.0)
    assert changed and v == pytest.approx((0.0, 0.0, 0.4))
    assert limit_acceleration((5.0, 0.0, 0.0), None, 0.1, 4.0) == ((5.0, 0.0, 0.0), False)


def test_on_the_boundary_a_vehicle_slides_along_it_or_stops() -> None:
    v, changed = polygon_fence(SQUARE, (10.0, 5.0), (5.0, 1.0), 0.1)  # on the east edge, pushing out
    assert changed and v == pytest.approx((0.0, 1.0))
    v, changed = polygon_fence(SQUARE, (10.0, 5.0), (-1.0, 1.0), 0.1)  # on it, heading in: untouched
    assert not changed
