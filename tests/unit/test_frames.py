"""Vehicle local frames <-> world frame (x east, y north, z up), and body-frame velocity helpers."""

from __future__ import annotations

import itertools
import math
import struct

import pytest

from groundstation.core.frames import (
    FRAME_CONVENTIONS,
    IDENTITY,
    FrameParams,
    VehicleFrame,
    body_to_world,
    world_to_body,
    wrap_angle,
)

ORIGINS = [(0.0, 0.0, 0.0), (10.0, -3.5, 1.25), (-250.0, 400.0, -2.0)]
YAWS = [0.0, 0.3, math.pi / 2, -2.0, math.pi - 1e-9, -math.pi + 1e-9, math.pi, 7.0]
POINTS = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (3.2, -7.1, 2.5)]
VEHICLE_YAWS = [0.0, 1.0, -1.0, math.pi / 2, math.pi, -math.pi + 1e-9, math.pi - 1e-9, 3.0]
ALL_FRAMES = [
    VehicleFrame(FrameParams(origin_m=o, yaw_rad=y, convention=c))
    for c, o, y in itertools.product(FRAME_CONVENTIONS, ORIGINS, YAWS)
]


def _ids(frames: list[VehicleFrame]) -> list[str]:
    return [f"{f.params.convention}-o{f.params.origin_m}-y{f.params.yaw_rad:.3f}" for f in frames]


def _angle_close(a: float, b: float, tol: float = 1e-9) -> bool:
    return abs(wrap_angle(a - b)) < tol


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


# -- round trips ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("frame", ALL_FRAMES, ids=_ids(ALL_FRAMES))
def test_position_round_trips(frame: VehicleFrame) -> None:
    for p in POINTS:
        assert frame.position_to_vehicle(frame.position_to_world(p)) == pytest.approx(p, abs=1e-9)
        assert frame.position_to_world(frame.position_to_vehicle(p)) == pytest.approx(p, abs=1e-9)


@pytest.mark.parametrize("frame", ALL_FRAMES, ids=_ids(ALL_FRAMES))
def test_velocity_round_trips(frame: VehicleFrame) -> None:
    for v in POINTS:
        assert frame.velocity_to_vehicle(frame.velocity_to_world(v)) == pytest.approx(v, abs=1e-12)
        assert frame.velocity_to_world(frame.velocity_to_vehicle(v)) == pytest.approx(v, abs=1e-12)


@pytest.mark.parametrize("frame", ALL_FRAMES, ids=_ids(ALL_FRAMES))
def test_yaw_round_trips_and_stays_wrapped(frame: VehicleFrame) -> None:
    for yaw in VEHICLE_YAWS:
        w = frame.yaw_to_world(yaw)
        back = frame.yaw_to_vehicle(w)
        assert -math.pi < w <= math.pi
        assert -math.pi < back <= math.pi
        assert _angle_close(back, yaw)
        assert _angle_close(frame.yaw_to_world(frame.yaw_to_vehicle(yaw)), yaw)


@pytest.mark.parametrize("frame", ALL_FRAMES, ids=_ids(ALL_FRAMES))
def test_yaw_agrees_with_the_velocity_rotation(frame: VehicleFrame) -> None:
    """A unit velocity along the vehicle's heading points along the world heading."""
    for yaw in VEHICLE_YAWS:
        # enu: (x, y) of a ccw-from-x heading; ned: (north, east) of a cw-from-north heading -- same formula
        v = (math.cos(yaw), math.sin(yaw), 0.0)
        vx, vy, _ = frame.velocity_to_world(v)
        assert _angle_close(math.atan2(vy, vx), frame.yaw_to_world(yaw))


@pytest.mark.parametrize("frame", ALL_FRAMES, ids=_ids(ALL_FRAMES))
def test_velocities_are_not_translated(frame: VehicleFrame) -> None:
    assert frame.velocity_to_world((0.0, 0.0, 0.0)) == pytest.approx((0.0, 0.0, 0.0), abs=1e-15)
    assert frame.velocity_to_vehicle((0.0, 0.0, 0.0)) == pytest.approx((0.0, 0.0, 0.0), abs=1e-15)
    assert frame.position_to_world((0.0, 0.0, 0.0)) == pytest.approx(frame.params.origin_m, abs=1e-12)


# -- known values --------------------------------------------------------------------------------------------------


def test_ned_frame_known_values() -> None:
    ned = VehicleFrame(FrameParams(convention="ned"))
    assert not ned.is_identity
    assert ned.position_to_world((1.0, 0.0, 0.0)) == pytest.approx((0.0, 1.0, 0.0))  # north
    assert ned.position_to_world((0.0, 1.0, 0.0)) == pytest.approx((1.0, 0.0, 0.0))  # east
    assert ned.position_to_world((0.0, 0.0, -2.0)) == pytest.approx((0.0, 0.0, 2.0))  # 2 m up
    assert ned.velocity_to_world((0.0, 0.0, -2.0)) == pytest.approx((0.0, 0.0, 2.0))  # climbing
    assert ned.position_to_vehicle((0.0, 1.0, 3.0)) == pytest.approx((1.0, 0.0, -3.0))
    assert ned.yaw_to_world(0.0) == pytest.approx(math.pi / 2)  # facing north
    assert ned.yaw_to_world(math.pi / 2) == pytest.approx(0.0, abs=1e-12)  # facing east
    assert ned.yaw_to_world(-math.pi / 2) == pytest.approx(math.pi)  # facing west
    assert ned.yaw_to_vehicle(0.0) == pytest.approx(math.pi / 2)  # world east is ned yaw pi/2


def test_enu_frame_rotated_and_translated_known_values() -> None:
    f = VehicleFrame(FrameParams(origin_m=(10.0, 0.0, 0.0), yaw_rad=math.pi / 2))
    assert f.position_to_world((1.0, 0.0, 0.0)) == pytest.approx((10.0, 1.0, 0.0))
    assert f.position_to_world((0.0, 1.0, 0.5)) == pytest.approx((9.0, 0.0, 0.5))
    assert f.position_to_vehicle((10.0, 1.0, 0.0)) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)
    assert f.yaw_to_world(0.0) == pytest.approx(math.pi / 2)
    assert f.yaw_to_vehicle(math.pi / 2) == pytest.approx(0.0, abs=1e-12)
    # velocities rotate but are not translated
    assert f.velocity_to_world((1.0, 0.0, 0.0)) == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)
    assert f.velocity_to_vehicle((0.0, 1.0, 0.0)) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)


def test_ned_frame_with_yaw_and_origin() -> None:
    # PX4 local frame whose axes are rotated 90 deg ccw from world: its north is world west
    f = VehicleFrame(FrameParams(origin_m=(5.0, 5.0, 0.0), yaw_rad=math.pi / 2, convention="ned"))
    assert f.position_to_world((1.0, 0.0, -1.0)) == pytest.approx((4.0, 5.0, 1.0))
    assert f.yaw_to_world(0.0) == pytest.approx(math.pi)  # facing its north = world west


def test_yaw_near_pi_wraps_into_range() -> None:
    f = VehicleFrame(FrameParams(yaw_rad=0.5))
    w = f.yaw_to_world(math.pi - 0.1)
    assert w == pytest.approx(-math.pi + 0.4)
    assert f.yaw_to_vehicle(w) == pytest.approx(math.pi - 0.1)
    assert VehicleFrame(FrameParams(yaw_rad=math.pi)).yaw_to_world(0.0) == math.pi  # pi, never -pi


# -- identity ------------------------------------------------------------------------------------------------------


def test_identity_is_exact() -> None:
    assert IDENTITY.is_identity
    assert VehicleFrame(FrameParams()).is_identity
    values = [(1.0, 2.0, 3.0), (-0.0, 0.0, -0.0), (1e-300, -1e300, 0.1), (math.pi, -math.pi, 1 / 3)]
    for p in values:
        for fn in (
            IDENTITY.position_to_world,
            IDENTITY.position_to_vehicle,
            IDENTITY.velocity_to_world,
            IDENTITY.velocity_to_vehicle,
        ):
            out = fn(p)
            assert [_bits(x) for x in out] == [_bits(x) for x in p]
    for yaw in (0.0, -0.0, 1.0, -3.0, math.pi, -math.pi + 1e-15, 0.1 + 0.2):
        assert _bits(IDENTITY.yaw_to_world(yaw)) == _bits(yaw)
        assert _bits(IDENTITY.yaw_to_vehicle(yaw)) == _bits(yaw)


@pytest.mark.parametrize(
    "params",
    [
        FrameParams(convention="ned"),
        FrameParams(yaw_rad=1e-12),
        FrameParams(origin_m=(0.0, 0.0, 0.001)),
        FrameParams(yaw_rad=2 * math.pi),
    ],
)
def test_not_identity(params: FrameParams) -> None:
    assert not VehicleFrame(params).is_identity


# -- validation ----------------------------------------------------------------------------------------------------


def test_invalid_convention_names_field_and_value() -> None:
    with pytest.raises(ValueError, match=r"convention.*'xyz'"):
        FrameParams(convention="xyz")


def test_nan_origin_names_field() -> None:
    with pytest.raises(ValueError, match=r"origin_m.*nan"):
        FrameParams(origin_m=(0.0, math.nan, 0.0))


def test_infinite_yaw_names_field() -> None:
    with pytest.raises(ValueError, match=r"yaw_rad.*inf"):
        FrameParams(yaw_rad=math.inf)


@pytest.mark.parametrize("origin", [(1.0, 2.0), (1.0, 2.0, 3.0, 4.0), ("a", 0.0, 0.0), (0.0, -math.inf, 0.0)])
def test_bad_origins_rejected(origin: object) -> None:
    with pytest.raises(ValueError, match="origin_m"):
        FrameParams(origin_m=origin)  # type: ignore[arg-type]


def test_params_are_frozen_and_normalised() -> None:
    p = FrameParams(origin_m=[1, 2, 3], yaw_rad=1)  # type: ignore[arg-type]
    assert p.origin_m == (1.0, 2.0, 3.0)
    assert isinstance(p.origin_m, tuple)
    assert isinstance(p.yaw_rad, float)
    with pytest.raises(AttributeError):
        p.yaw_rad = 2.0  # type: ignore[misc]


# -- wrap_angle ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("a", "expected"),
    [
        (0.0, 0.0),
        (math.pi, math.pi),
        (-math.pi, math.pi),
        (3 * math.pi, math.pi),
        (-3 * math.pi, math.pi),
        (2 * math.pi, 0.0),
        (math.pi + 0.5, -math.pi + 0.5),
        (-math.pi - 0.5, math.pi - 0.5),
        (100.0, 100.0 - 32 * math.pi),
    ],
)
def test_wrap_angle(a: float, expected: float) -> None:
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert w == pytest.approx(expected, abs=1e-9)


def test_wrap_angle_non_finite_gives_nan() -> None:
    assert math.isnan(wrap_angle(math.nan))
    assert math.isnan(wrap_angle(math.inf))


# -- body frame ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("heading", [0.0, 0.7, math.pi / 2, -2.5, math.pi, -math.pi + 1e-9])
def test_body_round_trip(heading: float) -> None:
    for vx, vy in [(1.0, 0.0), (0.0, 1.0), (-2.0, 3.5)]:
        f, left = world_to_body(vx, vy, heading)
        assert body_to_world(f, left, heading) == pytest.approx((vx, vy), abs=1e-12)
        assert math.hypot(f, left) == pytest.approx(math.hypot(vx, vy))


def test_body_heading_zero_is_identity() -> None:
    assert world_to_body(1.5, -2.0, 0.0) == (1.5, -2.0)
    assert body_to_world(1.5, -2.0, 0.0) == (1.5, -2.0)


def test_body_heading_north_turns_world_north_into_forward() -> None:
    assert world_to_body(0.0, 1.0, math.pi / 2) == pytest.approx((1.0, 0.0), abs=1e-12)
    assert world_to_body(1.0, 0.0, math.pi / 2) == pytest.approx((0.0, -1.0), abs=1e-12)  # east is to the right
    assert body_to_world(1.0, 0.0, math.pi / 2) == pytest.approx((0.0, 1.0), abs=1e-12)


def test_take_off_heading_instead_of_current_heading_flies_the_wrong_way() -> None:
    """The vehicle took off facing east, has since turned to face north, and must fly north."""
    take_off_heading, current_heading = 0.0, math.pi / 2
    wanted = (0.0, 1.0)  # world north [m/s]

    right = world_to_body(*wanted, current_heading)
    assert body_to_world(*right, current_heading) == pytest.approx(wanted, abs=1e-12)

    stale = world_to_body(*wanted, take_off_heading)  # (forward 0, left 1) -- left of *now* is west
    flown = body_to_world(*stale, current_heading)
    assert flown == pytest.approx((-1.0, 0.0), abs=1e-12)  # west, 90 deg off
    assert flown != pytest.approx(wanted, abs=1e-3)
