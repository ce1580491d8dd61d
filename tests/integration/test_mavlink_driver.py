"""The pymavlink driver (``drivers/mavlink.py``) against the MAVLink emulator, on UDP loopback only.

Two PX4-like vehicles (system ids 1 and 2) on one ``mavlink+udpin://127.0.0.1:<port>`` link: discovery by
system id, requested rates checked to arrive, native-NED odometry on the host clock, offboard entry at
take-off, velocity tracking, the watchdog (hold at the deadline, land ``land_after_s`` later), no silent
return to offboard after a loss of our stream or a mode switch (only ``resume_offboard`` takes it back),
the set-point stream's rate, land, and the registry's scheme.
"""

from __future__ import annotations

import dataclasses
import socket
import statistics
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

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
from groundstation.drivers.mavlink import MavlinkLink, MavlinkLinkOptions, MavlinkVehicle, MavlinkVehicleOptions
from groundstation.drivers.registry import make_link
from groundstation.sitl.mavlink_emulator import EmulatedVehicle, MavlinkEmulator
from groundstation.sitl.world import SimVehicle, SimWorld

HOME = FrameParams(origin_m=(5.0, -3.0, 0.0), convention="ned")
LAND_AFTER_S = 1.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Sink:
    """Records what the link pushes, with the host clock at the push."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.odom: dict[str, list[tuple[float, Odometry]]] = {}
        self.lock = threading.Lock()

    def odometry(self, agent_id: str, odom: Odometry) -> None:
        with self.lock:
            self.odom.setdefault(agent_id, []).append((self.clock(), odom))

    def ranges(self, agent_id: str, readings: list[RangeReading]) -> None:
        pass

    def status(self, agent_id: str, status: VehicleStatus) -> None:
        pass


class Rig:
    def __init__(self, n: int = 2) -> None:
        self.world = SimWorld(dt_s=0.1, vehicles={f"v{i}": SimVehicle(f"v{i}", np.array([5.0 + 3 * i, -3.0, 0.0]))
                                                  for i in range(n)}, targets={}, seed=0)
        port = self.port = free_udp_port()
        self.sink = Sink(time.monotonic)
        ctx = LinkContext(clock=time.monotonic, sink=self.sink, land_after_s=LAND_AFTER_S)
        self.link = MavlinkLink(f"mavlink+udpin://127.0.0.1:{port}", MavlinkLinkOptions(), ctx)
        self.vehicles: list[MavlinkVehicle] = [
            self.link.add_vehicle(f"a{i}", MavlinkVehicleOptions(system_id=i + 1), VehicleLimits()) for i in range(n)]
        self.link.open(2.0)
        self.emu = MavlinkEmulator(self.world, [EmulatedVehicle(f"v{i}", i + 1, port, native=HOME)
                                                for i in range(n)]).start()

    def close(self) -> None:
        self.link.close()
        self.emu.stop()

    def up(self, v: MavlinkVehicle, altitude_m: float = 1.0) -> None:
        v.arm(5.0)
        v.takeoff(altitude_m, 10.0)


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    try:
        for v in r.vehicles:
            v.connect(5.0)
        yield r
    finally:
        r.close()


def wait(pred: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def fly(v: MavlinkVehicle, vel: tuple[float, float, float], seconds: float, ttl_s: float = 0.3) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        v.command(VelocityCommand(*vel, None, time.monotonic() + ttl_s))
        time.sleep(0.1)


def test_two_vehicles_by_system_id_rates_arrive_and_odometry_is_native_ned_on_the_host_clock(rig: Rig) -> None:
    for i, v in enumerate(rig.vehicles):
        assert rig.link.measured_rates_hz[v.agent_id] >= 25.0  # 50 Hz requested; the default is 30 Hz
        st = v.status()
        assert st.link_ok and st.landed_state is LandedState.ON_GROUND and not st.armed, st
        assert st.mode == "auto.loiter" and st.battery_pct == 100.0
        samples = rig.sink.odom[v.agent_id][-20:]
        _, od = samples[-1]
        assert od.position_m == pytest.approx((0.0, 3.0 * i, 0.0), abs=1e-6)  # NED of the vehicle's own home
        assert all(od.t_s <= at + 1e-9 and at - od.t_s < 0.02 for at, od in samples), samples[:3]
    t0 = time.monotonic()
    time.sleep(1.0)
    n = sum(1 for at, _ in rig.sink.odom["a0"] if at >= t0)
    assert 40 <= n <= 60, n  # the requested 50 Hz
    pre = {c.name: c for c in rig.vehicles[0].preflight(3.0)}
    assert pre["param COM_OF_LOSS_T"].ok and pre["param COM_OF_LOSS_T"].detail == "1 s"
    assert pre["param GF_ACTION"].ok and pre["unique system id"].ok


def test_takeoff_enters_offboard_and_velocity_is_flown_in_local_ned(rig: Rig) -> None:
    v0 = rig.vehicles[0]
    rig.up(v0)
    assert rig.emu.vehicle(1).mode == "offboard" and rig.emu.vehicle(2).mode == "auto.loiter"
    st = v0.status()
    assert st.landed_state is LandedState.IN_AIR and st.armed and st.authority is Authority.OURS, st
    assert rig.world.vehicles["v0"].position_m[2] == pytest.approx(1.0, abs=0.02)
    y0 = float(rig.world.vehicles["v0"].position_m[1])
    fly(v0, (1.0, 0.0, 0.0), 1.0)  # north
    assert float(rig.world.vehicles["v0"].position_m[1]) - y0 == pytest.approx(1.0, abs=0.2)
    frame = VehicleFrame(HOME)
    _, od = rig.sink.odom["a0"][-1]
    assert frame.position_to_world(od.position_m) == pytest.approx(tuple(rig.world.vehicles["v0"].position_m),
                                                                   abs=0.05)
    periods = rig.link.sent_setpoint_periods_s[-40:]
    assert statistics.median(periods) == pytest.approx(0.05, abs=0.005)  # 20 Hz
    # What PX4 needs is a stream above 2 Hz (a gap under COM_OF_LOSS_T / 2 = 0.5 s, with room): one period
    # stretched by the scheduler on a loaded 2-core machine (0.158 s was seen) is not a fault, a stall is.
    assert max(periods) < 0.25


def test_the_watchdog_holds_at_the_deadline_and_lands_land_after_s_later(rig: Rig) -> None:
    v0 = rig.vehicles[0]
    rig.up(v0)
    sim = rig.world.vehicles["v0"]
    v0.command(VelocityCommand(0.0, 1.0, 0.0, None, time.monotonic() + 0.5))
    time.sleep(0.3)
    assert sim.velocity_mps[0] == pytest.approx(1.0)  # east
    t_deadline = time.monotonic() + 0.2
    assert wait(lambda: float(np.linalg.norm(sim.velocity_mps)) == 0.0, 0.5)
    assert time.monotonic() - t_deadline < 0.12  # held within about one stream period
    assert wait(lambda: rig.emu.vehicle(1).mode == "auto.land", LAND_AFTER_S + 0.5)
    assert time.monotonic() - t_deadline == pytest.approx(LAND_AFTER_S, abs=0.15)
    assert wait(lambda: v0.status().landed_state is LandedState.ON_GROUND and not v0.status().armed, 5.0)
    v0.command(VelocityCommand(1.0, 0.0, 0.0, None, time.monotonic() + 1.0))  # on the ground: not flown
    time.sleep(0.2)
    assert not sim.flying


def test_a_stall_of_our_stream_does_not_silently_take_the_vehicle_back(rig: Rig) -> None:
    v0 = rig.vehicles[0]
    rig.up(v0)
    emu_v = rig.emu.vehicle(1)
    with rig.emu.lock:  # the offboard-loss action: hold (the default, RTL, would land at once: it is at home)
        emu_v.params["COM_OBL_RC_ACT"] = (5, emu_v.params["COM_OBL_RC_ACT"][1])
    with rig.link.lock:  # the stream thread stalls for longer than COM_OF_LOSS_T
        time.sleep(1.3)
    assert wait(lambda: emu_v.mode == "auto.loiter", 0.5)
    time.sleep(0.3)
    st = v0.status()
    # whichever thread gets the lock first after the stall sees the loss: the stream (its gap) or the reader
    # (a queued heartbeat out of OFFBOARD)
    assert st.authority is Authority.PILOT and ("stalled" in st.detail or "left offboard" in st.detail), st
    n = emu_v.received.count("SET_POSITION_TARGET_LOCAL_NED")
    fly(v0, (1.0, 0.0, 0.0), 0.5)  # the service keeps sending: not flown, not streamed
    assert emu_v.received.count("SET_POSITION_TARGET_LOCAL_NED") == n
    assert emu_v.mode == "auto.loiter"
    v0.resume_offboard(5.0)  # the explicit decision
    assert emu_v.mode == "offboard" and v0.status().authority is Authority.OURS


def test_a_mode_switch_away_from_offboard_is_not_undone(rig: Rig) -> None:
    v0 = rig.vehicles[0]
    rig.up(v0)
    emu_v = rig.emu.vehicle(1)
    fly(v0, (0.5, 0.0, 0.0), 0.3, ttl_s=5.0)
    with rig.emu.lock:
        emu_v.set_mode("auto", "loiter")  # a pilot's switch (RC or another GCS)
    assert wait(lambda: v0.status().authority is Authority.PILOT, 3.0)  # (the mode comes with the 1 Hz heartbeat)
    n = emu_v.received.count("SET_POSITION_TARGET_LOCAL_NED")
    time.sleep(0.5)
    assert emu_v.received.count("SET_POSITION_TARGET_LOCAL_NED") <= n + 1
    assert emu_v.mode == "auto.loiter"


def test_land_and_calls_before_connect_and_duplicate_ids() -> None:
    r = Rig(n=1)
    try:
        v = r.vehicles[0]
        assert v.status().link_ok is False
        with pytest.raises(DriverError):
            v.arm(1.0)
        with pytest.raises(DriverError):
            r.link.add_vehicle("dup", MavlinkVehicleOptions(system_id=1), VehicleLimits())
        v.connect(5.0)
        r.up(v)
        v.land()
        v.land()
        assert wait(lambda: v.status().landed_state is LandedState.LANDING, 1.0)
        assert wait(lambda: v.status().landed_state is LandedState.ON_GROUND, 5.0)
    finally:
        r.close()
        r.close()


def test_an_absent_system_id_fails_connect_within_its_timeout() -> None:
    ctx = LinkContext(clock=time.monotonic, sink=Sink(time.monotonic))
    link = make_link(f"mavlink+udpin://127.0.0.1:{free_udp_port()}", {"setpoint_rate_hz": 10.0}, ctx)
    assert isinstance(link, MavlinkLink) and link.options.setpoint_rate_hz == 10.0
    v = link.add_vehicle("ghost", MavlinkVehicleOptions(system_id=77), VehicleLimits())
    link.open(1.0)
    t0 = time.monotonic()
    with pytest.raises(DriverError, match="no heartbeat"):
        v.connect(0.5)
    assert time.monotonic() - t0 < 1.0
    link.close()


def test_a_refused_offboard_switch_is_not_trusted_from_its_first_ack(rig: Rig) -> None:
    v0 = rig.vehicles[0]
    emu_v = rig.emu.vehicle(1)
    v0.arm(5.0)
    with rig.emu.lock:  # the emulated PX4 now loses every set-point: it sees no stream and refuses OFFBOARD
        emu_v.setpoint = lambda msg, now_s: None  # type: ignore[method-assign]
    with pytest.raises(DriverError, match="OFFBOARD not entered"):
        v0.takeoff(1.0, 4.0)
    acks = [r for _, c, r in v0._acks if c == 176]  # MAV_CMD_DO_SET_MODE
    assert acks[:2] == [0, 1], acks  # ACCEPTED (the MAVLink module), then TEMPORARILY_REJECTED (the commander)
    assert emu_v.mode == "auto.loiter" and v0.status().landed_state is LandedState.IN_AIR


def test_unsafe_failsafe_parameters_fail_preflight_unless_allowed() -> None:
    r = Rig(n=1)
    try:
        v = r.vehicles[0]
        v.connect(5.0)
        ap = r.emu.vehicle(1)
        with r.emu.lock:
            ap.params["COM_OBL_RC_ACT"] = (7, ap.params["COM_OBL_RC_ACT"][1])  # disarm on an offboard loss
            ap.params["COM_OF_LOSS_T"] = (10.0, ap.params["COM_OF_LOSS_T"][1])
        pre = {c.name: c for c in v.preflight(5.0)}
        assert not pre["param COM_OBL_RC_ACT"].ok and "falls" in pre["param COM_OBL_RC_ACT"].detail
        assert "allow_unsafe_params" in pre["param COM_OBL_RC_ACT"].detail
        assert not pre["param COM_OF_LOSS_T"].ok and "10 s" in pre["param COM_OF_LOSS_T"].detail
        v.options = dataclasses.replace(v.options, allow_unsafe_params=True)
        pre = {c.name: c for c in v.preflight(5.0)}
        assert pre["param COM_OBL_RC_ACT"].ok and "flown anyway" in pre["param COM_OBL_RC_ACT"].detail
    finally:
        r.close()


def test_a_second_vehicle_with_the_same_system_id_is_detected_and_ignored() -> None:
    r = Rig(n=1)
    twin_world = SimWorld(dt_s=0.1, vehicles={"twin": SimVehicle("twin", np.array([40.0, 40.0, 0.0]))},
                          targets={}, seed=0)
    twin = MavlinkEmulator(twin_world, [EmulatedVehicle("twin", 1, r.port, native=HOME)])
    try:
        v = r.vehicles[0]
        v.connect(5.0)
        twin.start()
        assert wait(lambda: v._duplicate_seen(time.monotonic()) is not None, 5.0)
        pre = {c.name: c for c in v.preflight(5.0)}
        assert not pre["unique system id"].ok and "two vehicles share it" in pre["unique system id"].detail
        # the twin's telemetry never becomes ours: every odometry is of the first vehicle (near its home)
        with r.sink.lock:
            r.sink.odom.clear()
        time.sleep(0.5)
        with r.sink.lock:
            got = list(r.sink.odom.get("a0", []))
        assert got and all(abs(o.position_m[0]) < 1.0 for _, o in got)  # the twin is 35 m away in its NED
    finally:
        twin.stop()
        r.close()
