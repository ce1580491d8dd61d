"""The MAVSDK driver (``drivers/px4_mavsdk.py``, real libmavsdk through ``mavsdk`` 4.x) against the MAVLink
emulator, on UDP loopback only.

PX4-like vehicles on one ``px4+mavsdk://udpin://127.0.0.1:<port>`` link: discovery by system id, the
requested rates arriving, native-NED odometry, pre-flight parameters through MAVSDK's param plugin, the
OFFBOARD entry confirmed from the heartbeat (and refused when PX4 refuses it although ``offboard.start()``
succeeded), velocity tracking, and the dead-man while MAVSDK keeps re-sending the last set-point by itself
(issue 9 part 5: our commands stop, the process lives; the vehicle stops within one deadline and lands
``land_after_s`` later), no silent return to OFFBOARD after a loss, four vehicles at once, duplicate ids.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

pytest.importorskip("mavsdk")
pytest.importorskip("pymavlink")

from groundstation.core.frames import FrameParams, VehicleFrame
from groundstation.drivers.base import (
    Authority,
    DriverError,
    LandedState,
    LinkContext,
    Odometry,
    RangeReading,
    VehicleLimits,
    VehicleStatus,
    VelocityCommand,
)
from groundstation.drivers.px4_mavsdk import Px4MavsdkLink, Px4MavsdkVehicle, mavsdk_url
from groundstation.drivers.registry import make_link
from groundstation.sitl.mavlink_emulator import EmulatedVehicle, MavlinkEmulator
from groundstation.sitl.world import SimVehicle, SimWorld

LAND_AFTER_S = 1.0
SETPOINT = "SET_POSITION_TARGET_LOCAL_NED"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Sink:
    """Records what the link pushes, with the host clock at the push."""

    def __init__(self) -> None:
        self.odom: dict[str, list[tuple[float, Odometry]]] = {}
        self.lock = threading.Lock()

    def odometry(self, agent_id: str, odom: Odometry) -> None:
        with self.lock:
            self.odom.setdefault(agent_id, []).append((time.monotonic(), odom))

    def ranges(self, agent_id: str, readings: list[RangeReading]) -> None:
        pass

    def status(self, agent_id: str, status: VehicleStatus) -> None:
        pass


def home(i: int) -> FrameParams:
    return FrameParams(origin_m=(5.0 + 3 * i, -3.0, 0.0), convention="ned")


class Rig:
    def __init__(self, n: int = 1) -> None:
        self.world = SimWorld(dt_s=0.1, vehicles={f"v{i}": SimVehicle(f"v{i}", np.array([5.0 + 3 * i, -3.0, 0.0]))
                                                  for i in range(n)}, targets={}, seed=0)
        self.port = free_udp_port()
        self.sink = Sink()
        ctx = LinkContext(clock=time.monotonic, sink=self.sink, land_after_s=LAND_AFTER_S)
        self.link = make_link(f"px4+mavsdk://udpin://127.0.0.1:{self.port}", {}, ctx)
        assert isinstance(self.link, Px4MavsdkLink)
        self.vehicles: list[Px4MavsdkVehicle] = [
            self.link.add_vehicle(f"a{i}", {"system_id": i + 1}, VehicleLimits()) for i in range(n)]
        self.link.open(3.0)
        self.emu = MavlinkEmulator(self.world, [EmulatedVehicle(f"v{i}", i + 1, self.port, native=home(i))
                                                for i in range(n)]).start()

    def connect(self) -> None:
        parallel([lambda v=v: v.connect(8.0) for v in self.vehicles])

    def close(self) -> None:
        self.link.close()
        self.emu.stop()

    def up(self, v: Px4MavsdkVehicle, altitude_m: float = 1.0) -> None:
        v.arm(5.0)
        v.takeoff(altitude_m, 10.0)

    def setpoints(self, sysid: int = 1) -> int:
        return self.emu.vehicle(sysid).received.count(SETPOINT)


def parallel(calls: list[Callable[[], None]]) -> None:
    """Run the calls at once, each in its own thread (as the host's lifecycle phases do); re-raise the first error."""
    errors: list[BaseException] = []

    def run(fn: Callable[[], None]) -> None:
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(fn,)) for fn in calls]
    for th in threads:
        th.start()
    for th in threads:
        th.join(30.0)
    if errors:
        raise errors[0]


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    try:
        r.connect()
        yield r
    finally:
        r.close()


def wait(pred: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def fly(v: Px4MavsdkVehicle, vel: tuple[float, float, float], seconds: float, ttl_s: float = 0.3) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        v.command(VelocityCommand(*vel, None, time.monotonic() + ttl_s))
        time.sleep(0.1)


def test_uri_forms_and_the_registry() -> None:
    assert mavsdk_url("px4+mavsdk://udpin://127.0.0.1:14540") == "udpin://127.0.0.1:14540"
    assert mavsdk_url("px4+mavsdk://udpout://10.0.0.2:14550") == "udpout://10.0.0.2:14550"
    assert mavsdk_url("px4+mavsdk://tcpout://127.0.0.1:5760") == "tcpout://127.0.0.1:5760"
    assert mavsdk_url("px4+mavsdk://serial:///dev/ttyACM0:57600") == "serial:///dev/ttyACM0:57600"
    for bad in ("px4+mavsdk://udp://:14540", "px4+mavsdk://udpin://127.0.0.1", "px4+mavsdk://serial://ttyS0",
                "px4+mavsdk://udpin://127.0.0.1:99999", "px4+mavsdk://"):
        with pytest.raises(DriverError, match="px4\\+mavsdk://"):
            mavsdk_url(bad)
    ctx = LinkContext(clock=time.monotonic, sink=Sink())
    link = make_link(f"px4+mavsdk://udpin://127.0.0.1:{free_udp_port()}", {"setpoint_rate_hz": 10.0}, ctx)
    assert isinstance(link, Px4MavsdkLink) and link.options.setpoint_rate_hz == 10.0
    v = link.add_vehicle("ghost", {"system_id": 77}, VehicleLimits())
    with pytest.raises(DriverError, match="already"):
        link.add_vehicle("twin", {"system_id": 77}, VehicleLimits())
    assert v.status().link_ok is False
    with pytest.raises(DriverError, match="not connected"):
        v.arm(1.0)
    link.open(2.0)
    t0 = time.monotonic()
    with pytest.raises(DriverError, match="not found"):
        v.connect(0.5)
    assert time.monotonic() - t0 < 1.0
    link.close()
    link.close()


def test_two_vehicles_rates_native_ned_odometry_and_preflight_parameters() -> None:
    r = Rig(n=2)
    try:
        ap = r.emu.vehicle(1)
        with r.emu.lock:
            ap.params["GF_ACTION"] = (4, ap.params["GF_ACTION"][1])  # terminate on a geofence breach: unsafe
        r.connect()
        for v in r.vehicles:
            assert r.link.measured_rates_hz[v.agent_id] >= 25.0  # 50 Hz requested; the default is 30 Hz
            st = v.status()
            assert st.link_ok and st.landed_state is LandedState.ON_GROUND and not st.armed, st
            assert st.mode == "auto.loiter" and st.battery_pct == 100.0
            _, od = r.sink.odom[v.agent_id][-1]
            assert od.position_m == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)  # NED of the vehicle's own home
            assert od.position_source == "gnss"
        t0 = time.monotonic()
        time.sleep(1.0)
        n = sum(1 for at, _ in r.sink.odom["a1"] if at >= t0)
        assert 40 <= n <= 60, n  # the requested 50 Hz
        pre = {c.name: c for c in r.vehicles[0].preflight(5.0)}
        assert pre["param COM_OF_LOSS_T"].ok and pre["param COM_OF_LOSS_T"].detail == "1 s"
        assert pre["param COM_OBL_RC_ACT"].ok and pre["local position"].ok and pre["unique system id"].ok
        assert not pre["param GF_ACTION"].ok and "falls" in pre["param GF_ACTION"].detail  # INT32 read right
        assert all(c.ok for c in r.vehicles[1].preflight(5.0)), r.vehicles[1].preflight(5.0)
    finally:
        r.close()


def test_takeoff_enters_offboard_from_the_heartbeat_and_velocity_is_flown_in_local_ned(rig: Rig) -> None:
    v = rig.vehicles[0]
    rig.up(v)
    assert rig.emu.vehicle(1).mode == "offboard"
    st = v.status()
    assert st.landed_state is LandedState.IN_AIR and st.armed and st.authority is Authority.OURS, st
    sim = rig.world.vehicles["v0"]
    assert sim.position_m[2] == pytest.approx(1.0, abs=0.05)
    p0 = sim.position_m.copy()
    fly(v, (1.0, 0.0, 0.0), 1.0)  # north
    assert float(sim.position_m[1] - p0[1]) == pytest.approx(1.0, abs=0.2)
    assert abs(float(sim.position_m[0] - p0[0])) < 0.05
    fly(v, (0.0, -0.5, 0.0), 0.5)  # west
    assert float(sim.velocity_mps[0]) == pytest.approx(-0.5)
    _, od = rig.sink.odom["a0"][-1]
    assert VehicleFrame(home(0)).position_to_world(od.position_m) == pytest.approx(tuple(sim.position_m), abs=0.05)
    v.command(VelocityCommand(0.0, 0.0, 0.0, -1.0, time.monotonic() + 0.5))  # heading -1 rad NED
    assert wait(lambda: abs(VehicleFrame(home(0)).yaw_to_vehicle(float(sim.yaw_rad)) + 1.0) < 0.02, 0.5)


def test_a_refused_offboard_switch_is_not_trusted_from_offboard_start(rig: Rig) -> None:
    v = rig.vehicles[0]
    ap = rig.emu.vehicle(1)
    with rig.emu.lock:  # the emulated PX4 loses every set-point: it sees no stream and refuses OFFBOARD
        ap.setpoint = lambda msg, now_s: None  # type: ignore[method-assign]
    v.arm(5.0)
    with pytest.raises(DriverError, match="OFFBOARD not entered") as err:
        v.takeoff(1.0, 4.0)
    assert "offboard.start() succeeded" in str(err.value)  # its first ACK said ACCEPTED; the commander refused
    assert ap.mode == "auto.loiter" and v.status().landed_state is LandedState.IN_AIR
    time.sleep(0.1)  # a set-point MAVSDK's thread sent as the stream stopped may still be on its way (seen once)
    n = rig.setpoints()
    time.sleep(0.3)
    assert ap.received.count(SETPOINT) == n  # MAVSDK's stream was stopped after the failed entry (20 Hz: 6 more)
    fly(v, (1.0, 0.0, 0.0), 0.3)
    assert float(np.linalg.norm(rig.world.vehicles["v0"].velocity_mps)) == 0.0  # not ours: not flown


def test_our_commands_stop_and_mavsdk_keeps_resending_yet_the_vehicle_holds_then_lands(rig: Rig) -> None:
    """Issue 9 part 5: the process lives, our commands stop, MAVSDK re-sends the last set-point at 20 Hz."""
    v = rig.vehicles[0]
    rig.up(v)
    sim = rig.world.vehicles["v0"]
    ttl_s = 0.3
    fly(v, (0.0, 1.0, 0.0), 0.5, ttl_s=ttl_s)  # east at 1 m/s, then silence
    t_last = time.monotonic()
    assert float(sim.velocity_mps[0]) == pytest.approx(1.0)
    assert wait(lambda: float(np.linalg.norm(sim.velocity_mps)) == 0.0, 2 * ttl_s)
    assert time.monotonic() - t_last <= ttl_s + 0.05  # stopped within one deadline (the emulator steps at 5 ms)
    n = rig.setpoints()
    time.sleep(0.5)
    assert rig.setpoints() - n >= 8  # MAVSDK goes on re-sending (a zero set-point now), 20 Hz
    assert rig.emu.vehicle(1).mode == "offboard" and float(np.linalg.norm(sim.velocity_mps)) == 0.0
    assert wait(lambda: rig.emu.vehicle(1).mode == "auto.land", LAND_AFTER_S + 0.5)
    landed_at = time.monotonic() - (t_last + 0.1)  # the last command's deadline was at most 0.1 s after it
    assert landed_at == pytest.approx(ttl_s + LAND_AFTER_S, abs=0.2)
    n = rig.setpoints()
    time.sleep(0.3)
    assert rig.setpoints() == n  # MAVSDK's stream is stopped once landing
    assert wait(lambda: v.status().landed_state is LandedState.ON_GROUND, 5.0)
    v.command(VelocityCommand(1.0, 0.0, 0.0, None, time.monotonic() + 1.0))  # on the ground: not flown
    time.sleep(0.2)
    assert not sim.flying and rig.setpoints() == n


def test_after_an_offboard_loss_a_resumed_link_does_not_take_the_vehicle_back(rig: Rig) -> None:
    v = rig.vehicles[0]
    rig.up(v)
    ap = rig.emu.vehicle(1)
    with rig.emu.lock:  # the offboard-loss action: hold (the default, RTL, would land at once: it is at home)
        ap.params["COM_OBL_RC_ACT"] = (5, ap.params["COM_OBL_RC_ACT"][1])
        real_setpoint = ap.setpoint
        ap.setpoint = lambda msg, now_s: None  # type: ignore[method-assign]  # the uplink drops our set-points
    fly(v, (0.5, 0.0, 0.0), 1.6, ttl_s=5.0)  # the service keeps commanding throughout
    assert ap.mode == "auto.loiter"  # PX4's offboard-loss failsafe fired
    with rig.emu.lock:
        ap.setpoint = real_setpoint  # the uplink is back: PX4 would return to OFFBOARD on the next set-point
    # (the mode comes with PX4's heartbeat, 1 Hz: seen within three of them, also when this machine is loaded)
    assert wait(lambda: v.status().authority is Authority.PILOT, 3.0), v.status()
    assert "left offboard" in v.status().detail
    fly(v, (0.5, 0.0, 0.0), 0.8, ttl_s=5.0)
    assert ap.mode == "auto.loiter" and v.status().authority is Authority.PILOT  # not taken back
    n = rig.setpoints()
    time.sleep(0.3)
    assert rig.setpoints() == n  # nothing streamed
    v.resume_offboard(5.0)  # the explicit decision
    assert ap.mode == "offboard" and v.status().authority is Authority.OURS
    fly(v, (0.5, 0.0, 0.0), 0.3)
    assert float(rig.world.vehicles["v0"].velocity_mps[1]) == pytest.approx(0.5)


def test_a_stall_of_the_link_loop_is_a_loss_even_though_mavsdk_streamed_on(rig: Rig) -> None:
    v = rig.vehicles[0]
    rig.up(v)
    ap = rig.emu.vehicle(1)
    with rig.emu.lock:
        ap.params["COM_OBL_RC_ACT"] = (5, ap.params["COM_OBL_RC_ACT"][1])
    v.command(VelocityCommand(0.3, 0.0, 0.0, None, time.monotonic() + 5.0))
    time.sleep(0.2)
    n = rig.setpoints()
    with rig.link.lock:  # the link's loop stalls for longer than COM_OF_LOSS_T; libmavsdk's own thread does not
        time.sleep(1.2)
        assert rig.setpoints() - n >= 15 and ap.mode == "offboard"
    assert wait(lambda: v.status().authority is Authority.PILOT, 0.5) and "stalled" in v.status().detail
    assert wait(lambda: ap.mode == "auto.loiter", 3.0)  # stream stopped: PX4's own failsafe has the vehicle
    fly(v, (0.5, 0.0, 0.0), 0.5)
    assert ap.mode == "auto.loiter"


def test_four_vehicles_at_once_fly_their_own_commands_and_land_by_the_watchdog() -> None:
    r = Rig(n=4)
    try:
        r.connect()
        parallel([lambda v=v: r.up(v) for v in r.vehicles])
        assert all(r.emu.vehicle(i + 1).mode == "offboard" for i in range(4))
        end = time.monotonic() + 0.8
        while time.monotonic() < end:
            for i, v in enumerate(r.vehicles):
                v.command(VelocityCommand(0.2 * (i + 1), 0.0, 0.0, None, time.monotonic() + 0.3))
            time.sleep(0.1)
        for i in range(4):
            assert float(r.world.vehicles[f"v{i}"].velocity_mps[1]) == pytest.approx(0.2 * (i + 1)), i
        assert wait(lambda: all(r.emu.vehicle(i + 1).mode == "auto.land" for i in range(4)), LAND_AFTER_S + 1.0)
        assert wait(lambda: all(v.status().landed_state is LandedState.ON_GROUND for v in r.vehicles), 5.0)
    finally:
        r.close()


def test_a_second_vehicle_with_the_same_system_id_fails_preflight(rig: Rig) -> None:
    v = rig.vehicles[0]
    assert v.duplicate_seen(time.monotonic()) is None
    twin_world = SimWorld(dt_s=0.1, vehicles={"twin": SimVehicle("twin", np.array([40.0, 40.0, 0.0]))},
                          targets={}, seed=0)
    twin = MavlinkEmulator(twin_world, [EmulatedVehicle("twin", 1, rig.port, native=home(0))]).start()
    try:
        assert wait(lambda: v.duplicate_seen(time.monotonic()) is not None, 3.0)
        pre = {c.name: c for c in v.preflight(5.0)}
        assert not pre["unique system id"].ok and "two vehicles share it" in pre["unique system id"].detail
    finally:
        twin.stop()


def test_emergency_stop_kills_the_motors_and_stops_the_stream(rig: Rig) -> None:
    v = rig.vehicles[0]
    rig.up(v)
    sim = rig.world.vehicles["v0"]
    v.command(VelocityCommand(0.5, 0.0, 0.0, None, time.monotonic() + 5.0))
    time.sleep(0.2)
    v.emergency_stop()  # MAVSDK's action.kill: a forced disarm
    assert wait(lambda: not sim.armed, 1.0)
    time.sleep(0.1)
    n = rig.setpoints()
    time.sleep(0.3)
    assert rig.setpoints() == n  # MAVSDK's stream was stopped too
    v.command(VelocityCommand(0.5, 0.0, 0.0, None, time.monotonic() + 5.0))
    time.sleep(0.2)
    assert rig.setpoints() == n


def test_after_a_frozen_process_mavsdk_retakes_offboard_until_the_driver_stops_it(rig: Rig) -> None:
    """What the real PX4 showed (docs/drivers/px4.md): the whole process frozen past COM_OF_LOSS_T, PX4 falls back;
    when it continues, libmavsdk's thread re-sends the stale set-point before the driver's loop runs and PX4 takes
    OFFBOARD back by itself; the driver then sees its gap, zeroes the set-point and stops the stream, and PX4's
    failsafe has the vehicle for good."""
    v = rig.vehicles[0]
    rig.up(v)
    ap = rig.emu.vehicle(1)
    sim = rig.world.vehicles["v0"]
    with rig.emu.lock:
        ap.params["COM_OBL_RC_ACT"] = (5, ap.params["COM_OBL_RC_ACT"][1])
        real_setpoint = ap.setpoint
    v.command(VelocityCommand(0.5, 0.0, 0.0, None, time.monotonic() + 0.4))  # north; it expires during the freeze
    time.sleep(0.2)
    with rig.link.lock:  # the link's loop is frozen ...
        with rig.emu.lock:  # ... and so is MAVSDK's stream (a frozen process sends nothing)
            ap.setpoint = lambda msg, now_s: None  # type: ignore[method-assign]
        time.sleep(1.3)
        assert ap.mode == "auto.loiter"  # PX4's offboard-loss failsafe
        with rig.emu.lock:  # the process continues: libmavsdk's thread first, with the last set-point it had
            ap.setpoint = real_setpoint
        assert wait(lambda: ap.mode == "offboard", 1.0)  # taken back by PX4 itself
        # flying the stale set-point (from the emulator's next step after the mode change; the driver's loop is
        # still frozen here, so nothing else can change it meanwhile)
        assert wait(lambda: float(sim.velocity_mps[1]) == pytest.approx(0.5), 1.0), sim.velocity_mps
    assert wait(lambda: float(np.linalg.norm(sim.velocity_mps)) == 0.0, 1.0)  # the driver's first tick: zero
    st = v.status()
    assert st.authority is Authority.PILOT and "stalled" in st.detail, st
    assert wait(lambda: ap.mode == "auto.loiter", 3.0)  # the stream stopped: PX4 falls back again, for good
    n = rig.setpoints()
    fly(v, (0.5, 0.0, 0.0), 0.5)
    assert ap.mode == "auto.loiter" and rig.setpoints() == n
