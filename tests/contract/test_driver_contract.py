"""The driver contract, version 2 (``drivers/base.py``): every driver the project ships must pass this suite.

Part 1 runs a link and its vehicles alone against their harness (factories: ``factories.py``). It
sees and commands each vehicle in the ``world`` frame (x east, y north, z up; yaw counter-clockwise
from +x [rad]) through the agent's configured frame, mapped in one place (``framed.py``) exactly as
the host maps it, and compares with the harness's truth where it has one.

Part 2 puts the vehicles behind a real :class:`groundstation.drivers.host.DriverHost` on a real
loopback Zenoh session (explicit ``tcp/127.0.0.1`` endpoints, no scouting) and checks what every
driver shares: world-frame telemetry on the bus, commands applied on arrival with their deadline,
expiry with or without the host's loop, land, loss of the service, shutdown, the lifecycle run for
all vehicles at once, and a stalled host.

Every time window comes from the factory's harness (``settle_s``, ``response_s``, ``turn_s``,
``command_latency_s``, ...), never a fixed one; ``test_mutants_are_caught.py`` checks that the
suite fails deliberately wrong drivers (``mutants.py``).
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import pytest

from contract.factories import LAND_AFTER_S, Env, Factory, Harness, make_env, wait_until
from contract.framed import FramedVehicle, command_to_vehicle, odometry_to_world
from groundstation.bus import Bus, free_loopback_port
from groundstation.config import ZenohSettings
from groundstation.core.failsafe import Action
from groundstation.drivers.base import (
    Authority,
    Capabilities,
    DriverError,
    LandedState,
    Odometry,
    PreflightCheck,
    RangeReading,
    Vehicle,
    VehicleLimits,
    VehicleStatus,
    VelocityCommand,
)
from groundstation.drivers.host import DriverHost
from groundstation.wire.protocol import ID_RE, Keys

ALTITUDE_M = 1.5
SPEED_MPS = 0.5
Vec3 = tuple[float, float, float]


# --------------------------------------------------------------------------- helpers


def angle_diff(a: float, b: float) -> float:
    """|a - b| wrapped to [0, pi] [rad]."""
    return abs(math.remainder(a - b, math.tau))


def finite(*xs: object) -> bool:
    return all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in xs)


def sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def norm(v: Vec3) -> float:
    return math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)


def cosine(a: Vec3, b: Vec3) -> float:
    na, nb = norm(a), norm(b)
    return 0.0 if na == 0.0 or nb == 0.0 else sum(x * y for x, y in zip(a, b, strict=True)) / (na * nb)


def still_tol(h: Harness) -> float:
    """How far a vehicle that should stand still may drift between two odometry samples [m]."""
    return 2.0 * h.pos_tol_m + 0.01


def ttl(h: Harness) -> float:
    """The TTL of a command that is re-sent every step, as the host re-sends within the TTL [s]."""
    return 4.0 * h.step_s + h.command_latency_s


def check_native_odometry(od: object) -> Odometry:
    """A vehicle's odometry is well formed: finite SI numbers, yaw in radians (|yaw| <= 2 pi)."""
    assert isinstance(od, Odometry), od
    assert len(od.position_m) == 3 and len(od.velocity_mps) == 3, od
    assert finite(od.t_s, *od.position_m, od.yaw_rad, *od.velocity_mps), od
    assert abs(od.yaw_rad) <= math.tau + 1e-9, f"yaw {od.yaw_rad} is not in radians"
    assert od.position_sigma_m is None or (finite(od.position_sigma_m) and od.position_sigma_m >= 0), od
    assert isinstance(od.position_source, str), od
    return od


def latest(fv: FramedVehicle) -> Odometry:
    """The latest world odometry of ``fv``, checked for form."""
    native = fv.recorder.latest_odometry(fv.agent_id)
    assert native is not None, f"{fv.agent_id}: no odometry pushed"
    check_native_odometry(native)
    od = fv.world_odometry()
    assert od is not None
    return od


def assert_at_truth(fv: FramedVehicle, h: Harness) -> None:
    """The world odometry is where (and how) the vehicle really is, where the harness knows."""
    od = latest(fv)
    truth = h.truth_position(fv.agent_id)
    if truth is not None:
        assert od.position_m == pytest.approx(truth, abs=h.pos_tol_m), (fv.agent_id, od.position_m, truth)
    yaw = h.truth_yaw(fv.agent_id)
    if yaw is not None:
        assert angle_diff(od.yaw_rad, yaw) <= h.yaw_tol_rad, (fv.agent_id, od.yaw_rad, yaw)


def stream(h: Harness, seconds: float, *flights: tuple[FramedVehicle, Vec3, float | None]) -> None:
    """Fly each ``(vehicle, world velocity [m/s], world yaw [rad] or None)`` for ``seconds``, re-sending every step."""

    def send() -> None:
        for fv, v, yaw in flights:
            fv.command(v, yaw, ttl(h))

    h.advance(seconds, send)


def advance_until(h: Harness, pred: Callable[[], bool], seconds: float,
                  each: Callable[[], None] | None = None) -> bool:
    """Step until ``pred()`` holds, for at most ``seconds`` of harness time."""
    for _ in range(math.ceil(seconds / h.step_s) + 1):
        if pred():
            return True
        if each is not None:
            each()
        h.step()
    return pred()


def flight_z(fv: FramedVehicle, altitude_m: float = ALTITUDE_M) -> float:
    """The world z [m] of a vehicle told ``takeoff(altitude_m)``: that height above its native frame's origin
    (frames turn about z only). The host turns a world altitude into it (``DriverHost.takeoff_all``)."""
    return fv.frame.params.origin_m[2] + altitude_m


def state(v: Vehicle) -> LandedState:
    return v.status().landed_state


def all_at_once(fns: list[Callable[[], Any]]) -> None:
    """Run every ``fn`` in its own thread and wait for all; re-raise the first exception."""
    errors: list[BaseException] = []

    def one(fn: Callable[[], Any]) -> None:
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            errors.append(exc)

    threads = [threading.Thread(target=one, args=(fn,), daemon=True) for fn in fns]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    if errors:
        raise errors[0]


def open_and_connect(env: Env) -> None:
    h = env.h
    env.link.open(h.lifecycle_timeout_s)
    for v in env.vehicles:
        v.connect(h.lifecycle_timeout_s)
    h.step()


def airborne(env: Env, altitude_m: float = ALTITUDE_M) -> None:
    """Open, connect, arm and take off every vehicle, and wait until each is in the air at the altitude.

    (Whether ``takeoff`` itself returns only then is checked by its own test, not here.)
    """
    h = env.h
    open_and_connect(env)

    def lift(v: Vehicle) -> None:
        v.arm(h.lifecycle_timeout_s)
        v.takeoff(altitude_m, h.lifecycle_timeout_s)

    h.run_blocking(lambda: all_at_once([lambda v=v: lift(v) for v in env.vehicles]), h.lifecycle_timeout_s)

    def up() -> bool:
        return all(state(fv.vehicle) is LandedState.IN_AIR and fv.world_odometry() is not None
                   and abs(fv.position()[2] - flight_z(fv, altitude_m)) <= max(h.pos_tol_m, 0.05)
                   for fv in env.framed)

    assert advance_until(h, up, h.settle_s), "did not get into the air at the take-off altitude"


def timed(fn: Callable[[], Any]) -> float:
    """The wall time ``fn()`` takes [s]."""
    t0 = time.monotonic()
    fn()
    return time.monotonic() - t0


def velocity_over(h: Harness, fvs: list[FramedVehicle], seconds: float, each: Callable[[], None]) -> list[Vec3]:
    """Each vehicle's mean world velocity [m/s] over the next ``seconds``, from its world odometry: the
    displacement between its latest odometry now and then over their stamps' difference (not the host clock's,
    which would count the odometries' different ages: a state 0.1 s old at the start and fresh at the end reads
    20 % fast over 0.5 s)."""
    od0 = [fv.world_odometry() for fv in fvs]
    assert all(od is not None for od in od0), "no odometry pushed yet"
    h.advance(seconds, each)
    out: list[Vec3] = []
    for fv, a in zip(fvs, od0, strict=True):
        b = fv.world_odometry()
        assert a is not None and b is not None and b.t_s > a.t_s, f"{fv.agent_id}: no new odometry in {seconds} s"
        dt = b.t_s - a.t_s
        out.append(tuple(c / dt for c in sub(b.position_m, a.position_m)))  # type: ignore[arg-type]
    return out


# --------------------------------------------------------------------------- part 1: lifecycle and status


def test_declaring_vehicles_does_no_io_and_an_unreachable_vehicle_fails_connect(solo: Env) -> None:
    h = solo.h
    v = solo.vehicles[0]
    assert isinstance(v.agent_id, str) and ID_RE.fullmatch(v.agent_id)
    assert not solo.recorder.odometry_of(v.agent_id), "pushed telemetry before the link was opened"
    link, ghost = h.unreachable(solo.recorder, LAND_AFTER_S)
    try:
        link.open(h.lifecycle_timeout_s)  # may already fail; the vehicle's connect must
    except DriverError:
        pass
    t0 = time.monotonic()
    with pytest.raises(DriverError):
        ghost.connect(h.lifecycle_timeout_s)
    assert time.monotonic() - t0 <= h.lifecycle_timeout_s + 1.0, "connect overran its timeout"
    link.close()
    link.close()


CALLS_BEFORE_CONNECT: dict[str, Callable[[Vehicle, Harness], Any]] = {
    "arm": lambda v, h: v.arm(h.lifecycle_timeout_s),
    "takeoff": lambda v, h: v.takeoff(ALTITUDE_M, h.lifecycle_timeout_s),
    "preflight": lambda v, h: v.preflight(h.lifecycle_timeout_s),
    "hold": lambda v, h: v.hold(),
    "command": lambda v, h: v.command(VelocityCommand(0.1, 0.0, 0.0, None, h.clock() + 1.0)),
}


@pytest.mark.parametrize("call", sorted(CALLS_BEFORE_CONNECT))
def test_calls_before_connect_raise_driver_error_and_move_nothing(solo: Env, call: str) -> None:
    h, v = solo.h, solo.vehicles[0]
    solo.link.open(h.lifecycle_timeout_s)
    before = h.truth_position(v.agent_id)
    with pytest.raises(DriverError):
        CALLS_BEFORE_CONNECT[call](v, h)
    h.advance(0.5)
    assert h.truth_position(v.agent_id) == before


def test_status_before_connect_reports_the_link_down(solo: Env) -> None:
    v = solo.vehicles[0]
    for opened in (False, True):
        if opened:
            solo.link.open(solo.h.lifecycle_timeout_s)
        try:
            st = v.status()
        except DriverError:
            continue
        assert isinstance(st, VehicleStatus)
        assert st.link_ok is False and not st.flying and st.landed_state is not LandedState.IN_AIR, st


def test_link_close_is_idempotent_and_ends_the_vehicles(solo: Env) -> None:
    h, v = solo.h, solo.vehicles[0]
    solo.link.close()  # before open
    open_and_connect(solo)
    assert solo.recorder.odometry_of(v.agent_id), "no odometry after connect"
    solo.link.close()
    solo.link.close()
    with pytest.raises(DriverError):
        v.arm(h.lifecycle_timeout_s)
    with pytest.raises(DriverError):
        v.command(VelocityCommand(0.1, 0.0, 0.0, None, h.clock() + 1.0))
    n = len(solo.recorder.odometry_of(v.agent_id))
    h.advance(0.5)
    assert len(solo.recorder.odometry_of(v.agent_id)) == n, "still pushing after close"


def test_connect_starts_telemetry_and_reports_on_ground(solo: Env) -> None:
    h, v, fv = solo.h, solo.vehicles[0], solo.framed[0]
    open_and_connect(solo)
    assert isinstance(v.capabilities, Capabilities) and isinstance(v.limits, VehicleLimits)
    st = v.status()
    assert isinstance(st, VehicleStatus)
    assert st.landed_state is LandedState.ON_GROUND and not st.flying and st.link_ok, st
    assert isinstance(st.armed, bool) and isinstance(st.mode, str) and st.mode and isinstance(st.detail, str)
    assert isinstance(st.authority, Authority)
    assert st.battery_pct is None or (finite(st.battery_pct) and 0.0 <= st.battery_pct <= 100.0), st
    checks = v.preflight(h.lifecycle_timeout_s)
    assert isinstance(checks, tuple) and all(isinstance(c, PreflightCheck) for c in checks), checks
    assert_at_truth(fv, h)
    assert fv.position()[2] == pytest.approx(0.0, abs=max(h.pos_tol_m, 0.05))


def test_takeoff_returns_in_the_air_at_the_altitude(solo: Env) -> None:
    h, v, fv = solo.h, solo.vehicles[0], solo.framed[0]
    open_and_connect(solo)
    assert v.arm(h.lifecycle_timeout_s) is None
    t0 = h.clock()
    assert h.run_blocking(lambda: v.takeoff(ALTITUDE_M, h.lifecycle_timeout_s), h.lifecycle_timeout_s) is None
    st = v.status()  # at once: takeoff returns once the vehicle is in the air at the altitude
    assert st.landed_state is LandedState.IN_AIR and st.flying and st.armed and st.link_ok, st
    truth = h.truth_position(v.agent_id)
    if truth is not None:
        assert truth[2] == pytest.approx(flight_z(fv), abs=max(h.pos_tol_m, 0.05)), truth
    assert h.clock() - t0 <= h.settle_s
    h.step()
    assert fv.position()[2] == pytest.approx(flight_z(fv), abs=max(h.pos_tol_m, 0.05))
    assert_at_truth(fv, h)


# --------------------------------------------------------------------------- part 1: odometry and frames


def test_each_vehicle_reports_its_own_world_pose(pair: Env) -> None:
    h = pair.h
    airborne(pair)
    a, b = pair.framed
    for fv in pair.framed:
        assert_at_truth(fv, h)
    ta, tb = h.truth_position(a.agent_id), h.truth_position(b.agent_id)
    if ta is not None and tb is not None:
        assert sub(b.position(), a.position()) == pytest.approx(sub(tb, ta), abs=2 * h.pos_tol_m)
    assert norm(sub(b.position(), a.position())) > 0.5, "two vehicles report the same place"


def test_telemetry_is_stamped_with_the_host_clock_at_measurement(solo: Env) -> None:
    h, fv = solo.h, solo.framed[0]
    airborne(solo)
    stream(h, 1.0, (fv, (SPEED_MPS, 0.0, 0.0), None))
    odom = solo.recorder.odometry_of(fv.agent_id)
    rngs = solo.recorder.ranges_of(fv.agent_id)
    assert odom and rngs
    for kind, pushes in (("odometry", odom), ("range", rngs)):
        stamps = [p.value.t_s for p in pushes]
        for p in pushes:
            age = p.clock_s - p.value.t_s
            assert -1e-9 <= age <= h.stamp_tol_s, (kind, "stamped off the host clock", p.value.t_s, p.clock_s)
        assert all(b >= a for a, b in itertools.pairwise(stamps)), (kind, "stamps go backwards")
    assert h.clock() - odom[-1].value.t_s <= h.stamp_tol_s + h.step_s


DIRECTIONS: dict[str, Vec3] = {
    "east": (SPEED_MPS, 0.0, 0.0),
    "west": (-SPEED_MPS, 0.0, 0.0),
    "north": (0.0, SPEED_MPS, 0.0),
    "south": (0.0, -SPEED_MPS, 0.0),
    "north-west": (-SPEED_MPS * 0.6, SPEED_MPS * 0.8, 0.0),
    "up": (0.0, 0.0, 0.3),
    "down": (0.0, 0.0, -0.3),
}


def partner_of(v: Vec3) -> Vec3:
    """What the second vehicle flies meanwhile: the horizontal velocity turned 90 degrees, or the other vertical."""
    return (0.0, 0.0, -v[2]) if v[2] else (-v[1], v[0], 0.0)


@pytest.mark.parametrize("direction", DIRECTIONS)
def test_velocity_moves_each_vehicle_in_its_commanded_world_direction(pair: Env, direction: str) -> None:
    h = pair.h
    airborne(pair)
    a, b = pair.framed
    cmds = {a.agent_id: DIRECTIONS[direction], b.agent_id: partner_of(DIRECTIONS[direction])}
    flights = [(fv, cmds[fv.agent_id], None) for fv in pair.framed]
    stream(h, h.response_s + h.command_latency_s, *flights)  # up to speed

    def send() -> None:
        for fv, v, _ in flights:
            fv.command(v, None, ttl(h))

    measured = velocity_over(h, pair.framed, 1.0, send)
    for fv, got in zip(pair.framed, measured, strict=True):
        want = cmds[fv.agent_id]
        assert cosine(got, want) > 0.995, (fv.agent_id, direction, got, want)
        assert norm(got) == pytest.approx(norm(want), rel=0.05, abs=2 * h.pos_tol_m), (fv.agent_id, got, want)
        assert latest(fv).velocity_mps == pytest.approx(want, abs=0.05 * norm(want) + 0.01), fv.agent_id
        assert_at_truth(fv, h)


HEADINGS = {"east": 0.0, "north-west": 2.5, "south-west": -2.0, "west": math.pi}


@pytest.mark.parametrize("heading", HEADINGS)
def test_the_direction_is_right_at_any_heading(solo: Env, heading: str) -> None:
    h, fv = solo.h, solo.framed[0]
    yaw = HEADINGS[heading]
    airborne(solo)
    stream(h, h.turn_s + h.step_s, (fv, (0.0, 0.0, 0.0), yaw))
    assert angle_diff(fv.yaw(), yaw) <= h.yaw_tol_rad, (fv.yaw(), yaw)
    assert_at_truth(fv, h)
    for want in ((SPEED_MPS, 0.0, 0.0), (0.0, -SPEED_MPS, 0.0)):
        stream(h, h.response_s + h.command_latency_s, (fv, want, yaw))
        (got,) = velocity_over(h, [fv], 1.0, lambda want=want: fv.command(want, yaw, ttl(h)))
        assert cosine(got, want) > 0.995, (heading, got, want)
        assert norm(got) == pytest.approx(norm(want), rel=0.05), (heading, got, want)
        assert_at_truth(fv, h)


def test_the_direction_is_right_while_turning(solo: Env) -> None:
    h, fv = solo.h, solo.framed[0]
    airborne(solo)
    yaw = math.remainder(fv.yaw() + 3.0, math.tau)  # a long turn, flown while going east
    want = (SPEED_MPS, 0.0, 0.0)
    stream(h, h.response_s + h.command_latency_s, (fv, want, None))
    track: list[Vec3] = []

    def send() -> None:
        track.append(fv.position())
        fv.command(want, yaw, ttl(h))

    h.advance(h.turn_s + h.step_s, send)
    track.append(fv.position())
    assert angle_diff(fv.yaw(), yaw) <= h.yaw_tol_rad, "did not turn"
    for p, q in itertools.pairwise(track):
        assert cosine(sub(q, p), want) > 0.99, ("off course while turning", p, q)
    assert abs(track[-1][1] - track[0][1]) <= 0.02 + 2 * h.pos_tol_m, "drifted sideways while turning"


YAWS = {"1.0": 1.0, "-2.5": -2.5, "pi": math.pi}


@pytest.mark.parametrize("yaw", YAWS)
def test_a_yaw_set_point_is_reached_and_none_keeps_the_heading(solo: Env, yaw: str) -> None:
    h, fv = solo.h, solo.framed[0]
    want = YAWS[yaw]
    airborne(solo)
    stream(h, h.turn_s + h.step_s, (fv, (0.0, 0.0, 0.0), want))
    assert angle_diff(fv.yaw(), want) <= h.yaw_tol_rad, (fv.yaw(), want)
    assert_at_truth(fv, h)
    stream(h, 1.0, (fv, (0.2, 0.0, 0.0), None))
    assert angle_diff(fv.yaw(), want) <= h.yaw_tol_rad, "yaw None must keep the heading"
    assert_at_truth(fv, h)


# --------------------------------------------------------------------------- part 1: control


def test_hold_stops_the_vehicle_at_once_and_it_hovers(solo: Env) -> None:
    h, v, fv = solo.h, solo.vehicles[0], solo.framed[0]
    airborne(solo)
    fv.command((SPEED_MPS, SPEED_MPS, 0.0), None, 10.0 * (h.response_s + 1.0))  # only hold can stop it
    h.advance(h.response_s + 0.5)
    assert timed(v.hold) <= h.call_s
    h.advance(h.command_latency_s + h.response_s)
    p0 = fv.position()
    h.advance(1.0)
    assert norm(sub(fv.position(), p0)) <= still_tol(h), "still moving after hold"
    assert norm(latest(fv).velocity_mps) <= 0.02
    assert state(v) is LandedState.IN_AIR
    assert_at_truth(fv, h)


def test_a_command_stops_at_its_deadline_with_no_further_call(solo: Env) -> None:
    h, v, fv = solo.h, solo.vehicles[0], solo.framed[0]
    airborne(solo)
    p0 = fv.position()
    life = max(0.5, 3.0 * h.command_latency_s)
    cmd = fv.command((SPEED_MPS, 0.0, 0.0), None, life)
    track: list[tuple[float, Vec3]] = []
    h.advance(life + h.command_latency_s + h.response_s + 1.0, lambda: track.append((h.clock(), fv.position())))
    track.append((h.clock(), fv.position()))
    after = [p for t, p in track if t >= cmd.valid_until_s + h.command_latency_s + h.response_s]
    assert len(after) >= 2
    assert norm(sub(after[-1], after[0])) <= still_tol(h), "still flying after the command's deadline"
    moved = after[0][0] - p0[0]
    slack = SPEED_MPS * h.command_latency_s + still_tol(h)
    assert SPEED_MPS * life - slack <= moved <= SPEED_MPS * life + slack, (moved, SPEED_MPS * life)
    assert state(v) is LandedState.IN_AIR, "it holds first (it lands only land_after_s later)"


def test_the_watchdog_lands_land_after_s_after_the_deadline(solo: Env) -> None:
    h, v, fv = solo.h, solo.vehicles[0], solo.framed[0]
    airborne(solo)
    cmd = fv.command((SPEED_MPS, 0.0, 0.0), None, 0.5)
    land_at = cmd.valid_until_s + LAND_AFTER_S
    log: list[tuple[float, LandedState, float]] = []

    def sample() -> None:
        log.append((h.clock(), state(v), fv.position()[2]))

    h.advance(land_at - h.clock() + h.settle_s, sample)
    sample()
    early = [(t, s, z) for t, s, z in log if t < land_at - h.command_latency_s]
    late = [(t, s, z) for t, s, z in log if t >= land_at + h.command_latency_s]
    assert early and late
    assert all(s is LandedState.IN_AIR and abs(z - flight_z(fv)) <= 0.05 for _, s, z in early), \
        ("landed before land_after_s", [e for e in early if e[1] is not LandedState.IN_AIR][:1])
    assert all(s in (LandedState.LANDING, LandedState.ON_GROUND) for _, s, _ in late), \
        ("not landing land_after_s after the deadline", late[:1])
    assert log[-1][1] is LandedState.ON_GROUND and log[-1][2] == pytest.approx(0.0, abs=0.05), log[-1]


def test_the_watchdog_lands_land_after_s_after_take_off_if_no_command_comes(solo: Env) -> None:
    h, v, fv = solo.h, solo.vehicles[0], solo.framed[0]
    open_and_connect(solo)
    v.arm(h.lifecycle_timeout_s)
    t0 = h.clock()
    h.run_blocking(lambda: v.takeoff(ALTITUDE_M, h.lifecycle_timeout_s), h.lifecycle_timeout_s)
    t_up = h.clock()  # take-off ended between t0 and t_up
    log: list[tuple[float, LandedState]] = []
    h.advance(LAND_AFTER_S + h.command_latency_s + h.settle_s, lambda: log.append((h.clock(), state(v))))
    early = [s for t, s in log if t < t0 + LAND_AFTER_S - h.command_latency_s]
    late = [s for t, s in log if t >= t_up + LAND_AFTER_S + h.command_latency_s]
    assert early and late
    assert all(s is LandedState.IN_AIR for s in early), "landed before land_after_s"
    assert all(s in (LandedState.LANDING, LandedState.ON_GROUND) for s in late), \
        "a vehicle that never got a command hovers on after land_after_s"
    assert late[-1] is LandedState.ON_GROUND and fv.position()[2] == pytest.approx(0.0, abs=0.05)


def test_a_stream_of_fresh_commands_keeps_it_flying_past_land_after_s(solo: Env) -> None:
    h, v, fv = solo.h, solo.vehicles[0], solo.framed[0]
    airborne(solo)
    stream(h, LAND_AFTER_S + 1.0, (fv, (0.0, 0.0, 0.0), None))
    assert state(v) is LandedState.IN_AIR
    assert fv.position()[2] == pytest.approx(flight_z(fv), abs=0.05)


OVER_LIMITS: dict[str, Vec3] = {
    "east": (5.0, 0.0, 0.0),
    "north-east": (5.0, 5.0, 0.0),
    "south-west": (-3.0, -5.0, 0.0),
    "up": (0.0, 0.0, 3.0),
    "down": (0.0, 0.0, -3.0),
}


@pytest.mark.parametrize("case", OVER_LIMITS)
def test_the_speed_is_clamped_to_the_vehicles_limits(solo: Env, case: str) -> None:
    h, fv = solo.h, solo.framed[0]
    lim = solo.rig.limits
    want = OVER_LIMITS[case]
    airborne(solo, altitude_m=2.5 if case == "down" else ALTITUDE_M)
    stream(h, h.response_s + h.command_latency_s, (fv, want, None))
    (got,) = velocity_over(h, [fv], 0.5, lambda: fv.command(want, None, ttl(h)))
    native = fv.frame.velocity_to_vehicle(got)  # limits are on the vehicle's own axes
    slack = 1.02
    assert abs(native[0]) <= lim.max_axis_speed_mps * slack and abs(native[1]) <= lim.max_axis_speed_mps * slack, \
        (case, "per-axis limit", native)
    assert math.hypot(got[0], got[1]) <= lim.max_horizontal_speed_mps * slack, (case, "horizontal limit", got)
    assert abs(got[2]) <= lim.max_vertical_speed_mps * slack, (case, "vertical limit", got)
    if want[2]:
        assert got[2] * want[2] > 0 and abs(got[2]) >= 0.5 * lim.max_vertical_speed_mps, (case, "not flown", got)
    else:
        assert cosine(got, want) > 0.0 and math.hypot(got[0], got[1]) >= 0.5 * min(
            lim.max_axis_speed_mps, lim.max_horizontal_speed_mps), (case, "clamped to nothing", got)


NON_FINITE: dict[str, Callable[[float], VelocityCommand]] = {
    "vx nan": lambda until: VelocityCommand(math.nan, 0.0, 0.0, None, until),
    "vy inf": lambda until: VelocityCommand(0.0, math.inf, 0.0, None, until),
    "vz -inf": lambda until: VelocityCommand(0.0, 0.0, -math.inf, None, until),
    "yaw nan": lambda until: VelocityCommand(0.0, 0.0, 0.0, math.nan, until),
    "deadline nan": lambda until: VelocityCommand(0.1, 0.0, 0.0, None, math.nan),
    "deadline inf": lambda until: VelocityCommand(0.1, 0.0, 0.0, None, math.inf),
}


@pytest.mark.parametrize("case", NON_FINITE)
def test_a_non_finite_command_raises_driver_error_and_changes_nothing(solo: Env, case: str) -> None:
    h, v, fv = solo.h, solo.vehicles[0], solo.framed[0]
    airborne(solo)
    stream(h, h.command_latency_s + h.response_s, (fv, (0.0, 0.0, 0.0), None))
    p0, yaw0 = fv.position(), fv.yaw()
    with pytest.raises(DriverError):
        v.command(NON_FINITE[case](h.clock() + ttl(h)))
    h.advance(0.5)
    assert norm(sub(fv.position(), p0)) <= still_tol(h)
    assert angle_diff(fv.yaw(), yaw0) <= h.yaw_tol_rad
    assert_at_truth(fv, h)
    assert state(v) is LandedState.IN_AIR


def test_land_returns_at_once_is_idempotent_and_lands_where_it_is(solo: Env) -> None:
    h, v, fv = solo.h, solo.vehicles[0], solo.framed[0]
    airborne(solo)
    stream(h, 0.5, (fv, (SPEED_MPS, 0.0, 0.0), None))
    v.hold()
    h.advance(h.command_latency_s + h.response_s)
    xy0 = fv.position()[:2]
    assert timed(v.land) <= h.call_s, "land must return at once"
    assert state(v) in (LandedState.LANDING, LandedState.ON_GROUND)
    assert timed(v.land) <= h.call_s  # idempotent: again while landing
    log: list[tuple[LandedState, float, float | None]] = []

    def sample() -> bool:
        truth = h.truth_position(v.agent_id)
        log.append((state(v), fv.position()[2], None if truth is None else truth[2]))
        return log[-1][0] is LandedState.ON_GROUND

    assert advance_until(h, sample, h.settle_s), f"not on the ground after {h.settle_s} s: {log[-1]}"
    for st, z, tz in log:
        assert st in (LandedState.LANDING, LandedState.ON_GROUND), ("state while landing", st)
        if st is LandedState.ON_GROUND:
            assert z <= 0.05 and (tz is None or tz <= 0.05), ("reports on_ground in the air", z, tz)
    h.step()
    p = fv.position()
    assert p[2] == pytest.approx(0.0, abs=0.05)
    assert p[:2] == pytest.approx(xy0, abs=max(h.pos_tol_m, 0.05)), "it must land where it is"
    assert timed(v.land) <= h.call_s  # idempotent: again on the ground
    try:  # a landed vehicle does not fly off on a velocity command (refusing it is fine too)
        stream(h, 0.5, (fv, (SPEED_MPS, 0.0, 0.0), None))
    except DriverError:
        h.advance(0.5)
    assert fv.position() == pytest.approx(p, abs=still_tol(h))
    st = v.status()
    assert st.landed_state is LandedState.ON_GROUND and not st.flying, st


def test_a_command_during_landing_does_not_stop_the_landing(solo: Env) -> None:
    h, v, fv = solo.h, solo.vehicles[0], solo.framed[0]
    airborne(solo)
    v.land()
    h.advance(max(0.3, h.command_latency_s + h.response_s))
    p0 = fv.position()
    try:
        stream(h, 1.0, (fv, (SPEED_MPS, 0.0, 0.0), None))
    except DriverError:
        h.advance(1.0)
    p1 = fv.position()
    assert p1[2] < p0[2] - 0.02, "stopped descending"
    assert math.dist(p1[:2], p0[:2]) <= 0.02 + still_tol(h), "flew off during the landing"
    assert advance_until(h, lambda: state(v) is LandedState.ON_GROUND, h.settle_s)
    assert fv.position()[2] == pytest.approx(0.0, abs=0.05)


def test_control_calls_do_not_block(solo: Env) -> None:
    h, v, fv = solo.h, solo.vehicles[0], solo.framed[0]
    airborne(solo)
    worst = 0.0
    for i in range(20):
        worst = max(worst, timed(lambda i=i: fv.command((0.1 * (i % 2), 0.0, 0.0), None, ttl(h))),
                    timed(v.status), timed(v.hold))
        h.step()
    assert worst <= h.call_s, f"a control call took {worst:.3f} s"


def test_the_vehicles_of_one_link_are_independent(pair: Env) -> None:
    h = pair.h
    airborne(pair)
    a, b = pair.framed
    stay = (0.0, 0.0, 0.0)
    stream(h, h.command_latency_s + h.response_s, (b, stay, None))
    pb = b.position()
    stream(h, 1.0, (a, (SPEED_MPS, 0.0, 0.0), None), (b, stay, None))
    assert norm(sub(b.position(), pb)) <= still_tol(h), "commanding one vehicle moved the other"
    assert_at_truth(b, h)
    a.vehicle.land()
    assert advance_until(h, lambda: state(a.vehicle) is LandedState.ON_GROUND, h.settle_s,
                         lambda: b.command((0.0, 0.0, 0.0), None, ttl(h)))
    assert state(b.vehicle) is LandedState.IN_AIR and b.position()[2] == pytest.approx(flight_z(b), abs=0.05), \
        "landing one vehicle landed the other"
    assert_at_truth(a, h)
    assert_at_truth(b, h)


# --------------------------------------------------------------------------- part 1: ranges


def test_ranges_are_the_true_distances_to_the_targets_they_name(pair: Env) -> None:
    h = pair.h
    airborne(pair)
    a, b = pair.framed
    stream(h, 1.0, (a, (SPEED_MPS, 0.0, 0.0), None), (b, (0.0, -SPEED_MPS, 0.0), None))
    seen: dict[str, set[str]] = {fv.agent_id: set() for fv in pair.framed}
    for _ in range(5):
        before = {fv.agent_id: len(pair.recorder.ranges_of(fv.agent_id)) for fv in pair.framed}
        h.step()
        for fv in pair.framed:
            for r in [p.value for p in pair.recorder.ranges_of(fv.agent_id)[before[fv.agent_id]:]]:
                assert isinstance(r, RangeReading), r
                assert isinstance(r.target_id, str) and ID_RE.fullmatch(r.target_id), r
                assert r.target_id in h.target_ids, (r.target_id, h.target_ids)
                assert finite(r.range_m, r.sigma_m, r.t_s) and r.range_m >= 0.0 and r.sigma_m >= 0.0, r
                true = h.truth_range(fv.agent_id, r.target_id)
                if true is not None:
                    assert r.range_m == pytest.approx(true, abs=max(h.pos_tol_m, 3.0 * r.sigma_m)), (r, true)
                seen[fv.agent_id].add(r.target_id)
    assert all(s == set(h.target_ids) for s in seen.values()), seen


# --------------------------------------------------------------------------- part 2: DriverHost on Zenoh


HOST_LAND_AFTER_S = 2.0
"""The host's (and its links') ``land_after_s`` in part 2 [s]."""


@dataclass
class HostEnv:
    """A rig behind a DriverHost on one Zenoh session, and the service's session (listening, holding its token)."""

    env: Env
    host: DriverHost
    svc: Bus
    host_bus: Bus
    seen: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    """What the service received, by kind."""
    sent: dict[str, list[VelocityCommand]] = field(default_factory=dict)
    """What the host sent down to each vehicle (``Vehicle.command`` calls), by agent."""
    _seq: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def h(self) -> Harness:
        return self.env.h

    @property
    def ids(self) -> list[str]:
        return [v.agent_id for v in self.env.vehicles]

    def on_msg(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        with self._lock:
            self.seen.setdefault(kind, []).append({**msg, **ids})

    def msgs(self, kind: str, agent: str) -> list[dict[str, Any]]:
        with self._lock:
            return [m for m in self.seen.get(kind, []) if m["agent"] == agent]

    def send(self, agent: str, mode: str = "velocity", vx: float = 0.0, vy: float = 0.0, vz: float = 0.0,
             yaw: float | None = None, ttl_s: float = 0.3) -> float:
        """Publish a command as the service, wait until the host has it; the host clock after its arrival [s]."""
        n = self.host.commands_received
        self._seq += 1
        self.svc.publish("cmd", self.svc.keys.cmd(agent), {
            "v": 1, "t": 0.0, "seq": self._seq, "mode": mode, "vx": vx, "vy": vy, "vz": vz, "yaw": yaw,
            "ttl_s": ttl_s})
        assert wait_until(lambda: self.host.commands_received > n, 10.0), "the host did not get the command"
        return self.h.clock()

    def run(self, seconds: float) -> None:
        """Advance with the host's loop running (``tick`` before every step)."""
        self.h.advance(seconds, self.host.tick)


class BusPairs:
    """Fresh pairs of Zenoh sessions on loopback for each test: the service's (listening on a free
    ``tcp/127.0.0.1`` port) and the host's (connecting to it); scouting stays off (ZenohSettings' default).

    Opening a connecting session can take Zenoh's 0.5 s scouting delay, so the next ``depth`` pairs are
    opened in the background while tests run.
    """

    def __init__(self, depth: int = 3) -> None:
        self._pool = ThreadPoolExecutor(max_workers=depth, thread_name_prefix="contract-buses")
        self._ahead: deque[Future[tuple[Bus, Bus]]] = deque(self._pool.submit(self._open) for _ in range(depth))

    @staticmethod
    def _open() -> tuple[Bus, Bus]:
        ep = f"tcp/127.0.0.1:{free_loopback_port()}"
        svc = Bus(ZenohSettings(listen=(ep,), connect=()), Keys(), name="service").open()
        try:
            return svc, Bus(ZenohSettings(listen=(), connect=(ep,)), Keys(), name="host").open()
        except BaseException:
            svc.close()
            raise

    def take(self) -> tuple[Bus, Bus]:
        fut = self._ahead.popleft()
        self._ahead.append(self._pool.submit(self._open))
        return fut.result(timeout=30.0)

    def close(self) -> None:
        while self._ahead:
            try:
                for b in self._ahead.popleft().result(timeout=30.0):
                    b.close()
            except Exception:  # noqa: BLE001 - a pair that never opened has nothing to close
                pass
        self._pool.shutdown(wait=True)


@pytest.fixture(scope="session")
def bus_pairs() -> Iterator[BusPairs]:
    pairs = BusPairs()
    try:
        yield pairs
    finally:
        pairs.close()


@pytest.fixture
def host_env(factory: Factory, bus_pairs: BusPairs) -> Iterator[HostEnv]:
    """Two vehicles behind a DriverHost, connected, on the ground; the service sees their telemetry."""
    env = make_env(factory, 2, HOST_LAND_AFTER_S)
    h = env.h
    opened: list[Bus] = []
    host: DriverHost | None = None
    try:
        svc, hb = bus_pairs.take()
        opened += [svc, hb]
        keys = svc.keys
        svc.declare_token(keys.alive_service())
        host = DriverHost(hb, clock=env.link.context.clock, land_after_s=HOST_LAND_AFTER_S)
        env.recorder.forward = host
        for v in env.vehicles:
            host.add(v, h.frames[v.agent_id])
        henv = HostEnv(env, host, svc, hb)
        for v in env.vehicles:  # record the commands the host sends down (then pass them on)
            def recorded(cmd: VelocityCommand, fly: Callable[[VelocityCommand], None] = v.command,
                         aid: str = v.agent_id) -> None:
                henv.sent.setdefault(aid, []).append(cmd)
                fly(cmd)

            v.command = recorded  # type: ignore[method-assign]
        for kind in ("odom", "range/*", "status"):
            svc.subscribe(f"{keys.prefix}/agent/*/{kind}", henv.on_msg)
        host.start()
        env.link.open(h.lifecycle_timeout_s)
        res = host.connect_all(h.lifecycle_timeout_s)
        assert all(r.ok for r in res.values()), res
        # odometry reaching the service proves the host's session is connected (and, sent after them on the
        # same link, its command subscriptions are known to the service's session)

        def heard() -> bool:
            h.step()
            return wait_until(lambda: all(henv.msgs("odom", a) for a in henv.ids), 0.05)

        assert wait_until(heard, 10.0, period_s=0.0), "the service does not hear the host"
        yield henv
    finally:
        try:
            if host is not None:
                host.shutdown("test over")
        finally:
            env.rig.close()
            for b in reversed(opened):
                b.close()


@pytest.fixture
def flying(host_env: HostEnv) -> HostEnv:
    """``host_env`` after ``takeoff_all``, every vehicle in the air at the altitude."""
    h, host = host_env.h, host_env.host
    res = h.run_blocking(lambda: host.takeoff_all(ALTITUDE_M, h.lifecycle_timeout_s), h.lifecycle_timeout_s)
    assert all(r.ok for r in res.values()), res

    def up() -> bool:
        return all(state(fv.vehicle) is LandedState.IN_AIR and fv.world_odometry() is not None
                   and abs(fv.position()[2] - ALTITUDE_M) <= max(h.pos_tol_m, 0.05) for fv in host_env.env.framed)

    assert advance_until(h, up, h.settle_s), "did not get into the air at the take-off altitude"
    return host_env


def test_the_host_publishes_what_the_vehicles_push_in_the_world_frame(flying: HostEnv) -> None:
    env, h = flying, flying.h
    env.run(3 * h.step_s)
    for fv in env.env.framed:
        a = fv.agent_id
        native = env.env.recorder.latest_odometry(a)
        assert native is not None

        def published(a: str = a, t: float = native.t_s) -> bool:
            return any(m["t"] == t for m in env.msgs("odom", a)) and bool(env.msgs("status", a)) and all(
                any(m["target"] == tid for m in env.msgs("range", a)) for tid in h.target_ids)

        assert wait_until(published, 10.0), f"{a}: odometry, ranges or status not on the bus"
        msg = [m for m in env.msgs("odom", a) if m["t"] == native.t_s][-1]
        want = fv.world_odometry()
        assert want is not None and want == odometry_to_world(fv.frame, native)
        assert msg["frame"] == "world"
        assert (msg["x"], msg["y"], msg["z"]) == pytest.approx(want.position_m, abs=1e-9), "the host's mapping"
        assert (msg["vx"], msg["vy"], msg["vz"]) == pytest.approx(want.velocity_mps, abs=1e-9)
        assert angle_diff(msg["yaw"], want.yaw_rad) <= 1e-9
        assert_at_truth(fv, h)
        rngs = {r.value.target_id: r.value for r in env.env.recorder.ranges_of(a)}
        for m in env.msgs("range", a):
            assert m["target"] in h.target_ids and finite(m["range_m"]) and m["range_m"] >= 0, m
        for tid, r in rngs.items():
            # The snapshot may hold a range pushed after the wait above, still on its way over the
            # bus (delivery is asynchronous): wait for it rather than race it.
            def on_bus(a: str = a, tid: str = tid, r: Any = r) -> bool:
                return any(m["target"] == tid and m["t"] == r.t_s and m["range_m"] == pytest.approx(r.range_m)
                           for m in env.msgs("range", a))

            assert wait_until(on_bus, 10.0), (a, tid, r)
        st = env.msgs("status", a)[-1]
        assert st["flying"] and st["armed"] and st["link_ok"] and st["landed_state"] == "in_air", st


def test_a_command_is_flown_on_arrival_until_its_ttl_then_the_vehicle_holds(flying: HostEnv) -> None:
    env, h = flying, flying.h
    a, fa = env.ids[0], env.env.framed[0]
    p0, yaw = fa.position(), fa.yaw()
    life = max(0.3, 3.0 * h.command_latency_s)
    t_rx = env.send(a, vx=SPEED_MPS, yaw=yaw, ttl_s=life)
    assert env.host.last_action(a) is Action.VELOCITY, "not applied on arrival"
    if not h.realtime:  # the host maps it to the native frame as FramedVehicle does, deadline = arrival + TTL
        assert env.sent[a][-1] == command_to_vehicle(fa.frame, (SPEED_MPS, 0.0, 0.0), yaw, t_rx + life)
    actions: list[tuple[float, Action | None]] = []
    end = t_rx + life + h.command_latency_s + h.response_s + 2 * h.step_s  # well before land_after_s
    while h.clock() < end:
        env.host.tick()
        actions.append((h.clock(), env.host.last_action(a)))
        h.step()
    assert all(act is Action.VELOCITY for t, act in actions if t < t_rx + life - 1e-6), actions
    assert all(act is Action.HOLD for t, act in actions if t > t_rx + life + 1e-6), actions
    moved = fa.position()[0] - p0[0]
    slack = SPEED_MPS * h.command_latency_s + still_tol(h)
    assert SPEED_MPS * life - slack <= moved <= SPEED_MPS * life + slack, (moved, SPEED_MPS * life)
    p1 = fa.position()
    env.run(2 * h.step_s)
    assert env.host.last_action(a) is Action.HOLD
    assert norm(sub(fa.position(), p1)) <= still_tol(h)


def test_a_command_stops_at_its_deadline_even_if_the_host_loop_does_not_run(flying: HostEnv) -> None:
    env, h = flying, flying.h
    a, fa = env.ids[0], env.env.framed[0]
    p0 = fa.position()
    life = max(0.3, 3.0 * h.command_latency_s)
    t_rx = env.send(a, vx=SPEED_MPS, vy=-SPEED_MPS, ttl_s=life)
    track: list[tuple[float, Vec3]] = []
    h.advance(life + h.command_latency_s + h.response_s + 0.5, lambda: track.append((h.clock(), fa.position())))
    after = [p for t, p in track if t >= t_rx + life + h.command_latency_s + h.response_s]
    assert len(after) >= 2 and norm(sub(after[-1], after[0])) <= still_tol(h), "flown past its deadline"
    moved = norm(sub(after[0], p0))
    speed = math.hypot(SPEED_MPS, SPEED_MPS)
    slack = speed * h.command_latency_s + still_tol(h)
    assert speed * life - slack <= moved <= speed * life + slack, (moved, speed * life)


def test_a_land_command_lands_only_that_vehicle_and_it_stays_landed(flying: HostEnv) -> None:
    env, h = flying, flying.h
    a, b = env.ids
    fa, fb = env.env.framed
    env.send(a, mode="land", ttl_s=1.0)
    assert env.host.last_action(a) is Action.LAND and env.host.gate(a).landed

    def keep_b() -> None:  # the service keeps the other vehicle hovering
        env.send(b, ttl_s=ttl(h))

    assert advance_until(h, lambda: state(fa.vehicle) is LandedState.ON_GROUND, h.settle_s, keep_b)
    p = fa.position()
    assert p[2] == pytest.approx(0.0, abs=0.05)
    env.send(a, vx=SPEED_MPS, ttl_s=1.0)  # no take-off again
    h.advance(0.5, keep_b)
    assert env.host.last_action(a) is Action.LAND
    assert state(fa.vehicle) is LandedState.ON_GROUND and fa.position() == pytest.approx(p, abs=still_tol(h))
    assert state(fb.vehicle) is LandedState.IN_AIR, "only the commanded vehicle lands"
    assert fb.position()[2] == pytest.approx(ALTITUDE_M, abs=0.05)


def test_fresh_hold_commands_keep_it_hovering_past_land_after_s(flying: HostEnv) -> None:
    env, h = flying, flying.h
    a, fa = env.ids[0], env.env.framed[0]
    env.send(a, vx=SPEED_MPS, ttl_s=ttl(h))
    env.run(0.5)
    t_hold = h.clock()
    p0: Vec3 | None = None
    while h.clock() < t_hold + HOST_LAND_AFTER_S + 1.0:  # the service keeps it holding: it must not land
        env.send(a, mode="hold", ttl_s=ttl(h))
        env.host.tick()
        h.step()
        if p0 is None and h.clock() >= t_hold + h.command_latency_s + h.response_s:
            p0 = fa.position()
    assert env.host.last_action(a) is Action.HOLD and not env.host.gate(a).landed
    assert state(fa.vehicle) is LandedState.IN_AIR, "landed while the service kept it holding"
    assert p0 is not None and norm(sub(fa.position(), p0)) <= still_tol(h)


def test_losing_the_service_holds_at_once_then_lands(flying: HostEnv) -> None:
    env, h = flying, flying.h
    a, fa = env.ids[0], env.env.framed[0]
    env.send(a, vx=SPEED_MPS, ttl_s=5.0)
    env.host.tick()
    assert env.host.last_action(a) is Action.VELOCITY
    t_loss = h.clock()
    env.svc.close()  # the service's session ends: its liveliness token disappears
    assert wait_until(lambda: env.host.last_action(a) is Action.HOLD, 10.0), \
        "the host kept flying a command of a service that is gone"
    assert h.clock() - t_loss <= h.command_latency_s + (5.0 if h.realtime else 0.0)
    h.advance(h.command_latency_s + h.response_s)
    p0 = fa.position()
    env.run(0.5)
    assert norm(sub(fa.position(), p0)) <= still_tol(h), "still flying the voided command"
    assert advance_until(h, lambda: env.host.last_action(a) is Action.LAND,
                         HOST_LAND_AFTER_S + h.command_latency_s + h.step_s, env.host.tick), \
        "no landing land_after_s after the service went"
    assert advance_until(h, lambda: state(fa.vehicle) is LandedState.ON_GROUND, h.settle_s, env.host.tick)


def test_shutdown_holds_and_lands_every_vehicle(flying: HostEnv) -> None:
    env, h = flying, flying.h
    for a in env.ids:
        env.send(a, vx=SPEED_MPS, ttl_s=5.0)
    env.run(0.5)
    assert all(env.host.last_action(a) is Action.VELOCITY for a in env.ids)
    env.host.shutdown("test")
    assert all(env.host.gate(a).landed and env.host.last_action(a) is Action.LAND for a in env.ids)
    xy = {fv.agent_id: fv.position()[:2] for fv in env.env.framed}
    assert advance_until(h, lambda: all(state(v) is LandedState.ON_GROUND for v in env.env.vehicles),
                         h.settle_s, env.host.tick)
    coast = SPEED_MPS * (h.command_latency_s + h.response_s) + 0.05
    for fv in env.env.framed:  # it stopped (held) before coming down
        assert fv.position()[:2] == pytest.approx(xy[fv.agent_id], abs=coast)
        assert fv.position()[2] == pytest.approx(0.0, abs=0.05)
    env.host.shutdown("again")  # idempotent
    assert all(env.host.last_action(a) is Action.LAND for a in env.ids)


def test_shutdown_with_wait_returns_once_every_vehicle_is_down(flying: HostEnv) -> None:
    env, h = flying, flying.h
    states = h.run_blocking(lambda: env.host.shutdown("test", timeout_s=h.settle_s, wait=True), h.settle_s)
    assert states == dict.fromkeys(env.ids, "landed"), states
    for fv in env.env.framed:
        truth = h.truth_position(fv.agent_id)
        assert truth is None or truth[2] <= 0.05, ("reported down in the air", fv.agent_id, truth)


def test_takeoff_all_and_land_all_run_every_vehicle_at_once(host_env: HostEnv) -> None:
    env, h = host_env, host_env.h
    host = env.host
    pre = host.preflight_all(h.lifecycle_timeout_s)
    assert all(r.ok for r in pre.values()), pre
    for phase, call, want, during in (
            ("takeoff", lambda: host.takeoff_all(ALTITUDE_M, h.lifecycle_timeout_s), LandedState.IN_AIR,
             LandedState.TAKING_OFF),
            ("land", lambda: host.land_all("test", h.settle_s), LandedState.ON_GROUND, LandedState.LANDING)):
        t0 = h.clock()
        seen: list[set[str]] = []  # per step, the vehicles in the middle of the phase

        def watch(during: LandedState = during, seen: list[set[str]] = seen) -> None:
            seen.append({v.agent_id for v in env.env.vehicles if state(v) is during})

        res = h.run_blocking(call, h.settle_s, watch)
        assert set(res) == set(env.ids) and all(r.ok for r in res.values()), (phase, res)
        assert h.clock() - t0 <= h.settle_s, phase
        for v in env.env.vehicles:  # the phase ends when each vehicle is there
            assert state(v) is want, (phase, v.agent_id, state(v))
            truth = h.truth_position(v.agent_id)
            alt = ALTITUDE_M if want is LandedState.IN_AIR else 0.0
            assert truth is None or truth[2] == pytest.approx(alt, abs=0.05), (phase, v.agent_id, truth)
        if any(seen):  # the phase takes time: all vehicles at once, not one after the other
            assert set(env.ids) in seen, (phase, "the vehicles did not go at once", seen)
    assert host.final_states() == dict.fromkeys(env.ids, "landed")


def test_a_stalled_host_cannot_keep_a_vehicle_flying(flying: HostEnv) -> None:
    env, h = flying, flying.h
    a, fa = env.ids[0], env.env.framed[0]
    p0 = fa.position()
    life = max(0.3, 3.0 * h.command_latency_s)
    t_rx = env.send(a, vx=SPEED_MPS, ttl_s=life)
    stall_s = 2.0
    stall = threading.Thread(target=env.host.stall, args=(stall_s,), name="host-stall", daemon=True)
    stall.start()
    time.sleep(0.05)
    track: list[tuple[float, Vec3]] = []
    h.advance(stall_s - 0.1, lambda: track.append((h.clock(), fa.position())))
    track.append((h.clock(), fa.position()))
    assert h.realtime or stall.is_alive(), "the host was not stalled while time passed"
    stall.join(stall_s + 5.0)
    after = [p for t, p in track if t >= t_rx + life + h.command_latency_s + h.response_s]
    assert len(after) >= 2, "the stall was too short for this vehicle's timing"
    assert norm(sub(after[-1], after[0])) <= still_tol(h), "the vehicle flew on while the host was stalled"
    moved = after[0][0] - p0[0]
    slack = SPEED_MPS * h.command_latency_s + still_tol(h)
    assert moved <= SPEED_MPS * life + slack, (moved, SPEED_MPS * life)
