"""The driver contract (``drivers/base.py``): every driver must pass this suite.

Part 1 exercises a driver alone against its harness (see ``conftest.py`` for the factories).
Part 2 puts drivers behind a :class:`groundstation.drivers.host.DriverHost` on a real loopback Zenoh session
and checks the failsafe shared by all drivers (:class:`groundstation.core.failsafe.CommandGate`):
expiry, land, loss of the service, shutdown.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
from groundstation.drivers.base import Driver, DriverError, Odometry, RangeReading, VehicleStatus
from groundstation.drivers.host import DriverHost

from contract.factories import Harness, wait_until
from groundstation.bus import Bus, free_loopback_port
from groundstation.config import ZenohSettings
from groundstation.core.failsafe import Action
from groundstation.wire.protocol import ID_RE, Keys

ALTITUDE_M = 1.5
SPEED_MPS = 0.5


# --------------------------------------------------------------------------- helpers


def angle_diff(a: float, b: float) -> float:
    """|a - b| wrapped to [0, pi]."""
    return abs(math.remainder(a - b, math.tau))


def advance(h: Harness, seconds: float, each: Callable[[], None] | None = None) -> None:
    """Advance the harness by ``seconds``, calling ``each()`` before every step."""
    for _ in range(max(1, math.ceil(seconds / h.step_s - 1e-9))):
        if each is not None:
            each()
        h.step()


def advance_until(h: Harness, pred: Callable[[], bool], seconds: float,
                  each: Callable[[], None] | None = None) -> bool:
    for _ in range(math.ceil(seconds / h.step_s)):
        if pred():
            return True
        if each is not None:
            each()
        h.step()
    return pred()


def pos(d: Driver) -> tuple[float, float, float]:
    od = d.odometry()
    assert od is not None
    return od.position_m


def fly(d: Driver, h: Harness, v: tuple[float, float, float], seconds: float, yaw: float | None = None) -> None:
    """Fly ``v`` for ``seconds``, re-sending the command every step (as the host does within the TTL)."""
    advance(h, seconds, lambda: d.send_velocity(*v, yaw))


def airborne(d: Driver, h: Harness, altitude_m: float = ALTITUDE_M) -> None:
    d.connect()
    d.arm()
    d.takeoff(altitude_m)
    assert advance_until(h, lambda: d.status().flying and abs(pos(d)[2] - altitude_m) <= max(h.pos_tol_m, 0.05),
                         h.settle_s), "did not reach the take-off altitude"
    d.hold()
    advance(h, 0.5)


def finite(*xs: float) -> bool:
    return all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in xs)


def check_odometry(od: object) -> Odometry:
    assert isinstance(od, Odometry), od
    assert len(od.position_m) == 3 and len(od.velocity_mps) == 3
    assert finite(od.t_s, *od.position_m, od.yaw_rad, *od.velocity_mps), od
    return od


# --------------------------------------------------------------------------- part 1: the driver alone


def test_constructor_does_no_io_and_a_failed_connect_raises_driver_error(driver_env: tuple[Driver, Harness]) -> None:
    _, h = driver_env
    d = h.unreachable_driver()  # constructing must not touch the (missing) vehicle
    assert isinstance(d.agent_id, str)
    with pytest.raises(DriverError):
        d.connect()
    d.close()
    d.close()


CALLS_BEFORE_CONNECT: dict[str, Callable[[Driver], Any]] = {
    "arm": lambda d: d.arm(),
    "takeoff": lambda d: d.takeoff(ALTITUDE_M),
    "land": lambda d: d.land(),
    "hold": lambda d: d.hold(),
    "send_velocity": lambda d: d.send_velocity(0.1, 0.0, 0.0, None),
    "odometry": lambda d: d.odometry(),
    "ranges": lambda d: d.ranges(),
}


@pytest.mark.parametrize("call", sorted(CALLS_BEFORE_CONNECT))
def test_methods_before_connect_raise_driver_error(driver_env: tuple[Driver, Harness], call: str) -> None:
    d, h = driver_env
    before = h.truth_position(d.agent_id)
    with pytest.raises(DriverError):
        CALLS_BEFORE_CONNECT[call](d)
    assert h.truth_position(d.agent_id) == before


def test_status_before_connect_reports_the_link_down(driver_env: tuple[Driver, Harness]) -> None:
    d, _ = driver_env
    try:
        st = d.status()
    except DriverError:
        return
    assert isinstance(st, VehicleStatus) and st.link_ok is False and st.flying is False


def test_close_is_idempotent_and_never_raises(driver_env: tuple[Driver, Harness]) -> None:
    d, _ = driver_env
    d.close()  # before connect
    d.connect()
    d.close()
    d.close()
    with pytest.raises(DriverError):
        d.arm()
    with pytest.raises(DriverError):
        d.odometry()


def test_status_fields_have_their_types(driver_env: tuple[Driver, Harness]) -> None:
    d, h = driver_env
    d.connect()
    for st in (d.status(), (airborne(d, h), d.status())[1]):
        assert isinstance(st, VehicleStatus)
        assert isinstance(st.armed, bool) and isinstance(st.flying, bool) and isinstance(st.link_ok, bool)
        assert st.battery_pct is None or (finite(st.battery_pct) and 0.0 <= st.battery_pct <= 100.0)
        assert isinstance(st.mode, str) and st.mode
        assert isinstance(st.detail, str)
        assert st.link_ok
    assert st.flying and st.armed


def test_arm_takeoff_flies_at_the_altitude_in_the_world_frame(driver_env: tuple[Driver, Harness]) -> None:
    d, h = driver_env
    d.connect()
    assert d.arm() is None
    assert d.takeoff(ALTITUDE_M) is None
    assert advance_until(h, lambda: d.status().flying, h.settle_s)
    assert advance_until(h, lambda: abs(pos(d)[2] - ALTITUDE_M) <= max(h.pos_tol_m, 0.05), h.settle_s)
    od = check_odometry(d.odometry())
    assert od.position_m[2] == pytest.approx(ALTITUDE_M, abs=max(h.pos_tol_m, 0.05))
    truth = h.truth_position(d.agent_id)
    if truth is not None:  # odometry is in the world frame: it is where the vehicle is
        assert od.position_m == pytest.approx(truth, abs=h.pos_tol_m)
    st = d.status()
    assert st.flying and st.armed and st.link_ok


DIRECTIONS = {
    "east": (SPEED_MPS, 0.0, 0.0),
    "west": (-SPEED_MPS, 0.0, 0.0),
    "north": (0.0, SPEED_MPS, 0.0),
    "south": (0.0, -SPEED_MPS, 0.0),
    "north-west": (-SPEED_MPS * 0.6, SPEED_MPS * 0.8, 0.0),
    "up": (0.0, 0.0, 0.3),
    "down": (0.0, 0.0, -0.3),
}


@pytest.mark.parametrize("direction", DIRECTIONS)
def test_send_velocity_moves_the_vehicle_in_the_commanded_world_direction(
        driver_env: tuple[Driver, Harness], direction: str) -> None:
    d, h = driver_env
    airborne(d, h)
    v = DIRECTIONS[direction]
    p0 = pos(d)
    fly(d, h, v, 1.0)
    p1 = pos(d)
    disp = [b - a for a, b in zip(p0, p1, strict=True)]
    n_disp, n_cmd = math.hypot(*disp), math.hypot(*v)
    assert n_disp > 0.0
    cosine = sum(a * b for a, b in zip(disp, v, strict=True)) / (n_disp * n_cmd)
    assert cosine > 0.99, (disp, v)
    assert 0.6 * n_cmd <= n_disp <= 1.2 * n_cmd, (disp, v)  # about 1 s at the commanded speed
    od = check_odometry(d.odometry())
    assert od.velocity_mps == pytest.approx(v, abs=0.1 * n_cmd)
    truth = h.truth_position(d.agent_id)
    if truth is not None:
        assert p1 == pytest.approx(truth, abs=h.pos_tol_m)


def test_hold_stops_the_vehicle(driver_env: tuple[Driver, Harness]) -> None:
    d, h = driver_env
    airborne(d, h)
    fly(d, h, (SPEED_MPS, SPEED_MPS, 0.0), 1.0)
    assert d.hold() is None
    advance(h, 1.0)  # let it stop
    p0 = pos(d)
    advance(h, 1.0)  # no more calls: hold persists
    p1 = pos(d)
    assert math.dist(p0, p1) <= max(h.pos_tol_m, 0.02)
    assert math.hypot(*check_odometry(d.odometry()).velocity_mps) <= 0.02
    assert d.status().flying


@pytest.mark.parametrize("yaw", [1.0, -2.5, math.pi])
def test_yaw_command_is_honoured_and_none_keeps_the_heading(driver_env: tuple[Driver, Harness], yaw: float) -> None:
    d, h = driver_env
    airborne(d, h)
    fly(d, h, (0.0, 0.0, 0.0), 1.0, yaw=yaw)
    assert angle_diff(check_odometry(d.odometry()).yaw_rad, yaw) <= 0.05
    fly(d, h, (0.2, 0.0, 0.0), 1.0, yaw=None)
    assert angle_diff(check_odometry(d.odometry()).yaw_rad, yaw) <= 0.05


def test_land_brings_it_down_and_is_idempotent(driver_env: tuple[Driver, Harness]) -> None:
    d, h = driver_env
    airborne(d, h)
    xy0 = pos(d)[:2]
    assert d.land() is None
    assert advance_until(h, lambda: not d.status().flying, h.settle_s), "still flying"
    p = pos(d)
    assert p[2] == pytest.approx(0.0, abs=0.05)
    assert p[:2] == pytest.approx(xy0, abs=max(h.pos_tol_m, 0.05)), "it must land where it is"
    d.land()  # idempotent
    assert not d.status().flying
    # a landed vehicle does not fly off on a velocity command (refusing it is fine too)
    try:
        fly(d, h, (SPEED_MPS, 0.0, 0.0), 0.5)
    except DriverError:
        pass
    assert pos(d) == pytest.approx(p, abs=max(h.pos_tol_m, 0.02))
    assert not d.status().flying


def test_ranges_are_finite_non_negative_and_name_their_target(driver_env: tuple[Driver, Harness]) -> None:
    d, h = driver_env
    airborne(d, h)
    d.ranges()  # drain
    h.step()
    readings = d.ranges()
    assert isinstance(readings, list) and readings
    for r in readings:
        assert isinstance(r, RangeReading)
        assert isinstance(r.target_id, str) and ID_RE.fullmatch(r.target_id) and r.target_id in h.target_ids
        assert finite(r.range_m, r.sigma_m, r.t_s) and r.range_m >= 0.0 and r.sigma_m >= 0.0, r
        true = h.truth_range(d.agent_id, r.target_id)
        if true is not None:
            assert r.range_m == pytest.approx(true, abs=max(h.pos_tol_m, 3 * r.sigma_m))
    again = d.ranges()  # "produced since the previous call": nothing is delivered twice
    seen = {(r.target_id, r.t_s, r.tick) for r in readings}
    assert not [r for r in again if (r.target_id, r.t_s, r.tick) in seen]


NON_FINITE = {"vx nan": (math.nan, 0.0, 0.0), "vy inf": (0.0, math.inf, 0.0), "vz -inf": (0.0, 0.0, -math.inf)}


@pytest.mark.parametrize("v", NON_FINITE.values(), ids=list(NON_FINITE))
def test_non_finite_velocity_raises_driver_error_and_changes_nothing(
        driver_env: tuple[Driver, Harness], v: tuple[float, float, float]) -> None:
    d, h = driver_env
    airborne(d, h)
    p0 = pos(d)
    with pytest.raises(DriverError):
        d.send_velocity(*v, None)
    advance(h, 0.5)
    assert pos(d) == pytest.approx(p0, abs=max(h.pos_tol_m, 0.02))
    check_odometry(d.odometry())
    assert d.status().flying


def test_non_finite_yaw_raises_driver_error_and_changes_nothing(
        driver_env: tuple[Driver, Harness]) -> None:
    d, h = driver_env
    airborne(d, h)
    yaw0 = check_odometry(d.odometry()).yaw_rad
    with pytest.raises(DriverError):
        d.send_velocity(0.0, 0.0, 0.0, math.nan)
    advance(h, 0.5)
    od = check_odometry(d.odometry())  # finite numbers, whatever happened
    assert angle_diff(od.yaw_rad, yaw0) <= 0.05


# --------------------------------------------------------------------------- part 2: DriverHost + CommandGate


LAND_AFTER_S = 1.0


@dataclass
class HostEnv:
    drivers: list[Driver]
    harness: Harness
    host: DriverHost
    svc: Bus
    """The service's side: listening, holding the service's liveliness token."""
    host_bus: Bus
    seen: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    _seq: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def ids(self) -> list[str]:
        return [d.agent_id for d in self.drivers]

    def on_msg(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        with self._lock:
            self.seen.setdefault(kind, []).append({**msg, **ids})

    def send(self, agent: str, mode: str = "velocity", vx: float = 0.0, vy: float = 0.0, vz: float = 0.0,
             yaw: float | None = None, ttl_s: float = 0.25) -> None:
        """Publish a command as the service and wait until the host has it."""
        n = self.host.commands_received
        self._seq += 1
        self.svc.publish("cmd", self.svc.keys.cmd(agent), {
            "v": 1, "t": 0.0, "seq": self._seq, "mode": mode, "vx": vx, "vy": vy, "vz": vz, "yaw": yaw,
            "ttl_s": ttl_s})
        assert wait_until(lambda: self.host.commands_received > n, 10.0), "the host did not get the command"

    def step(self) -> None:
        """One step as a lockstep world does it: the host applies what the gates decide, then time passes."""
        self.host.apply()
        self.harness.step()

    def run(self, seconds: float) -> None:
        advance(self.harness, seconds, self.host.apply)


@pytest.fixture
def host_env(fleet_env: tuple[list[Driver], Harness]) -> Iterator[HostEnv]:
    drivers, h = fleet_env
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    keys = Keys()
    opened: list[Bus] = []
    try:
        svc = Bus(ZenohSettings(listen=(ep,)), keys, name="service")
        opened.append(svc)
        svc.open()
        svc.declare_token(keys.alive_service())
        hb = Bus(ZenohSettings(listen=(), connect=(ep,)), keys, name="host")
        opened.append(hb)
        hb.open()
        host = DriverHost(hb, drivers, clock=h.clock, land_after_s=LAND_AFTER_S)
        env = HostEnv(drivers, h, host, svc, hb)
        for kind in ("odom", "range/*", "status"):
            svc.subscribe(f"{keys.prefix}/agent/*/{kind}", env.on_msg)
        host.start()
        host.takeoff_all(ALTITUDE_M)
        assert advance_until(h, lambda: all(d.status().flying for d in drivers), h.settle_s)
        # telemetry reaching the service proves the host's session is connected (and, sent after
        # them on the same link, its command subscriptions are known to the service's session)
        assert wait_until(lambda: (host.publish_telemetry() is not None and
                                   {m["agent"] for m in env.seen.get("odom", [])} == set(env.ids)), 10.0)
        yield env
        host.shutdown("test over")
        host.close()
    finally:
        for b in reversed(opened):
            b.close()


def test_host_publishes_world_frame_telemetry(host_env: HostEnv) -> None:
    env = host_env

    def all_kinds_seen() -> bool:  # status is rate-limited (status_period_s): let time pass
        env.harness.step()
        env.host.publish_telemetry()
        return wait_until(lambda: all({m["agent"] for m in env.seen.get(k, [])} == set(env.ids)
                                      for k in ("odom", "range", "status")), 0.05)

    assert wait_until(all_kinds_seen, 10.0, period_s=0.0)
    n = len(env.seen["odom"])
    env.host.publish_telemetry()
    assert wait_until(lambda: len(env.seen.get("odom", [])) >= n + len(env.ids), 10.0)
    with env._lock:
        latest = {m["agent"]: m for m in env.seen["odom"][n:]}
    for d in env.drivers:
        m = latest[d.agent_id]
        od = check_odometry(d.odometry())
        assert m["frame"] == "world"
        assert (m["x"], m["y"], m["z"]) == pytest.approx(od.position_m, abs=1e-9)
        assert m["yaw"] == pytest.approx(od.yaw_rad)
    assert {m["target"] for m in env.seen["range"]} <= set(env.harness.target_ids)
    assert all(finite(m["range_m"]) and m["range_m"] >= 0 for m in env.seen["range"])
    assert all(m["flying"] and m["armed"] and m["link_ok"] for m in env.seen["status"])


def test_a_fresh_command_is_flown_until_its_ttl_then_the_vehicle_holds(host_env: HostEnv) -> None:
    env = host_env
    a, d = env.ids[0], env.drivers[0]
    env.run(0.5)
    p0 = pos(d)
    ttl = 0.3
    env.send(a, vx=SPEED_MPS, ttl_s=ttl)
    t_rx = env.harness.clock()
    actions = []
    while env.harness.clock() < t_rx + ttl + 0.3:  # well before land_after_s (1 s) without a command
        t = env.harness.clock()
        env.step()
        actions.append((t, env.host.last_action(a)))
    assert all(act is Action.VELOCITY for t, act in actions if t < t_rx + ttl - 1e-9), actions
    assert all(act is Action.HOLD for t, act in actions if t >= t_rx + ttl - 1e-9), actions
    moved = pos(d)[0] - p0[0]
    assert 0.5 * SPEED_MPS * ttl <= moved <= 1.5 * SPEED_MPS * ttl + env.harness.step_s * SPEED_MPS, moved
    p1 = pos(d)
    env.run(0.3)
    assert env.host.last_action(a) is Action.HOLD
    assert math.dist(pos(d), p1) <= max(env.harness.pos_tol_m, 0.02)


def test_a_command_older_than_its_ttl_is_never_applied(host_env: HostEnv) -> None:
    env = host_env
    a, d = env.ids[0], env.drivers[0]
    env.run(0.5)  # holding (no command yet)
    assert env.host.last_action(a) is Action.HOLD
    ttl = 0.2
    env.send(a, vx=SPEED_MPS, vy=-SPEED_MPS, ttl_s=ttl)
    advance(env.harness, ttl + 0.1)  # time passes before the host looks at its gates
    p0 = pos(d)
    env.run(0.5)
    assert env.host.last_action(a) is Action.HOLD
    assert math.dist(pos(d), p0) <= max(env.harness.pos_tol_m, 0.02), "a stale command was flown"


def test_a_land_command_lands_and_it_stays_landed(host_env: HostEnv) -> None:
    env = host_env
    a, d = env.ids[0], env.drivers[0]
    other = env.drivers[1]
    env.send(a, mode="land", ttl_s=1.0)
    env.step()
    assert env.host.last_action(a) is Action.LAND and env.host.gate(a).landed
    assert advance_until(env.harness, lambda: not d.status().flying, env.harness.settle_s, env.host.apply)
    p = pos(d)
    env.send(a, vx=SPEED_MPS, ttl_s=1.0)  # no take-off again
    env.run(0.5)
    assert env.host.last_action(a) is Action.LAND
    assert not d.status().flying and pos(d) == pytest.approx(p, abs=max(env.harness.pos_tol_m, 0.02))
    assert other.status().flying, "only the commanded vehicle lands"


def test_losing_the_service_token_holds_at_once_then_lands(host_env: HostEnv) -> None:
    env = host_env
    a, d = env.ids[0], env.drivers[0]
    env.send(a, vx=SPEED_MPS, ttl_s=5.0)
    env.step()
    assert env.host.last_action(a) is Action.VELOCITY
    t_loss = env.harness.clock()
    env.svc.close()  # the service's session ends: its liveliness token disappears

    def holding() -> bool:
        env.host.apply()
        return env.host.last_action(a) is Action.HOLD

    assert wait_until(holding, 10.0), "the host kept flying a command of a service that is gone"
    # at once: well within the command's 5 s TTL
    assert env.harness.clock() - t_loss < 5.0 - 1.0
    env.harness.step()
    p0 = pos(d)
    env.run(0.5)
    assert math.dist(pos(d), p0) <= max(env.harness.pos_tol_m, 0.02)
    assert advance_until(env.harness, lambda: env.host.last_action(a) is Action.LAND, LAND_AFTER_S + 1.0,
                         env.host.apply), "no landing land_after_s after the service went"
    assert advance_until(env.harness, lambda: not d.status().flying, env.harness.settle_s, env.host.apply)


def test_shutdown_holds_and_lands_every_vehicle(host_env: HostEnv) -> None:
    env = host_env
    for a in env.ids:
        env.send(a, vx=SPEED_MPS, ttl_s=5.0)
    env.run(0.5)
    assert all(env.host.last_action(a) is Action.VELOCITY for a in env.ids)
    env.host.shutdown("test")
    assert all(env.host.gate(a).landed and env.host.last_action(a) is Action.LAND for a in env.ids)
    xy = {d.agent_id: pos(d)[:2] for d in env.drivers}
    assert advance_until(env.harness, lambda: not any(d.status().flying for d in env.drivers),
                         env.harness.settle_s, env.host.apply)
    for d in env.drivers:  # it stopped (held) before coming down
        assert pos(d)[:2] == pytest.approx(xy[d.agent_id], abs=0.15)
        assert pos(d)[2] == pytest.approx(0.0, abs=0.05)
    env.host.shutdown("again")  # idempotent
    assert all(env.host.last_action(a) is Action.LAND for a in env.ids)
