"""ArduPilot vehicles on the pymavlink link (``drivers/ardupilot.py``) against the emulator's ArduPilot personality.

UDP loopback only. The emulator's ArduCopter (``sitl/ardupilot_emulator.py``) is written from ArduPilot's
documentation: no real ArduPilot runs here. Covered: the autopilot chosen from the heartbeat (a PX4 and an
ArduPilot on one link), the vehicle option that insists on one, ArduPilot's parameter encoding and the
pre-flight judgement of FS_GCS_ENABLE / GUID_TIMEOUT / FENCE_ENABLE, GUIDED entry confirmed from the
heartbeat, velocity and yaw flown, the watchdog's hold then land, a stall of our stream (held, then landed;
never silently flown again), a mode switch and the GCS failsafe taking the vehicle away, ``resume_offboard``,
and the personality itself (GUID_TIMEOUT stops a velocity target, a position target never times out).
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

pytest.importorskip("pymavlink")

from pymavlink.dialects.v20 import common as mavlink

from groundstation.core.frames import FrameParams
from groundstation.drivers.ardupilot import ArduPilotVehicle
from groundstation.drivers.ardupilot_params import RECOMMENDED
from groundstation.drivers.base import Authority, DriverError, LandedState, LinkContext, VehicleLimits, VelocityCommand
from groundstation.drivers.mavlink import MavlinkLink, MavlinkLinkOptions, MavlinkVehicle, MavlinkVehicleOptions
from groundstation.sitl.ardupilot_emulator import COPTER_MODES
from groundstation.sitl.mavlink_emulator import EmulatedVehicle, MavlinkEmulator
from groundstation.sitl.world import SimVehicle, SimWorld

from .test_mavlink_driver import Sink, fly, free_udp_port, wait

HOME = FrameParams(origin_m=(5.0, -3.0, 0.0), convention="ned")


class Rig:
    """``autopilots[i]`` is vehicle i's emulated personality (system id i + 1), all on one udpin link."""

    def __init__(self, autopilots: tuple[str, ...] = ("ardupilot",), params: dict[str, float] | None = None,
                 land_after_s: float = 1.0, insist: tuple[str, ...] | None = None) -> None:
        n = len(autopilots)
        self.world = SimWorld(dt_s=0.1, vehicles={f"v{i}": SimVehicle(f"v{i}", np.array([5.0 + 3 * i, -3.0, 0.0]))
                                                  for i in range(n)}, targets={}, seed=0)
        self.port = free_udp_port()
        self.sink = Sink(time.monotonic)
        ctx = LinkContext(clock=time.monotonic, sink=self.sink, land_after_s=land_after_s)
        self.link = MavlinkLink(f"mavlink+udpin://127.0.0.1:{self.port}", MavlinkLinkOptions(), ctx)
        self.vehicles: list[MavlinkVehicle] = [
            self.link.add_vehicle(f"a{i}", MavlinkVehicleOptions(system_id=i + 1,
                                                                 autopilot=(insist or ("auto",) * n)[i]),
                                  VehicleLimits()) for i in range(n)]
        self.link.open(2.0)
        ap_params = dict(RECOMMENDED) if params is None else params
        self.emu = MavlinkEmulator(self.world, [
            EmulatedVehicle(f"v{i}", i + 1, self.port, native=HOME, autopilot=a,
                            params=ap_params if a == "ardupilot" else {}) for i, a in enumerate(autopilots)]).start()

    def close(self) -> None:
        self.link.close()
        self.emu.stop()

    def up(self, v: MavlinkVehicle, altitude_m: float = 1.0) -> None:
        v.connect(5.0)
        v.arm(5.0)
        v.takeoff(altitude_m, 10.0)


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    try:
        yield r
    finally:
        r.close()


def test_the_heartbeat_chooses_the_autopilot_and_preflight_judges_ardupilots_parameters() -> None:
    r = Rig(("px4", "ardupilot"), params={})  # ArduPilot's own defaults: GCS failsafe and fence off
    try:
        px4, ap = r.vehicles
        for v in r.vehicles:
            v.connect(5.0)
        assert type(px4) is MavlinkVehicle and isinstance(ap, ArduPilotVehicle)
        assert px4.status().mode == "auto.loiter" and ap.status().mode == "stabilize"
        assert ap._of_loss_t_s == 3.0  # GUID_TIMEOUT, read at connect
        # ArduPilot's parameter encoding: an INT32 is the value cast to float, not PX4's byte-wise int
        assert ap._param("LOG_BITMASK", 1.0) == 176126.0
        pre = {c.name: c for c in ap.preflight(5.0)}
        assert not pre["param FS_GCS_ENABLE"].ok and "disabled" in pre["param FS_GCS_ENABLE"].detail
        assert "allow_unsafe_params" in pre["param FS_GCS_ENABLE"].detail
        assert not pre["param FENCE_ENABLE"].ok and pre["param GUID_TIMEOUT"].ok
        assert pre["param GUID_TIMEOUT"].detail == "3 s" and "param COM_OF_LOSS_T" not in pre
        assert {c.name for c in px4.preflight(5.0)} >= {"param COM_OF_LOSS_T", "param GF_ACTION"}
        emu_ap = r.emu.vehicle(2)
        with r.emu.lock:
            emu_ap.params["FS_GCS_ENABLE"] = (5.0, emu_ap.params["FS_GCS_ENABLE"][1])
            emu_ap.params["FENCE_ENABLE"] = (1.0, emu_ap.params["FENCE_ENABLE"][1])
            emu_ap.params["GUID_TIMEOUT"] = (4.5, emu_ap.params["GUID_TIMEOUT"][1])
        pre = {c.name: c for c in ap.preflight(5.0)}
        assert pre["param FS_GCS_ENABLE"].ok and pre["param FS_GCS_ENABLE"].detail == "5 (land)"
        assert pre["param FENCE_ENABLE"].ok and not pre["param GUID_TIMEOUT"].ok
        ap.options = MavlinkVehicleOptions(system_id=2, allow_unsafe_params=True)
        pre = {c.name: c for c in ap.preflight(5.0)}
        assert all(c.ok for c in pre.values()) and "flown anyway" in pre["param GUID_TIMEOUT"].detail
    finally:
        r.close()


@pytest.mark.parametrize(("emulated", "insisted", "said"), [("ardupilot", "px4", "ArduPilot"),
                                                            ("px4", "ardupilot", "PX4")])
def test_the_autopilot_option_refuses_the_other_autopilot(emulated: str, insisted: str, said: str) -> None:
    r = Rig((emulated,), insist=(insisted,))
    try:
        with pytest.raises(DriverError, match=f"no heartbeat.*says {said}.*autopilot is '{insisted}'"):
            r.vehicles[0].connect(1.5)
    finally:
        r.close()


def test_guided_takeoff_velocity_and_yaw_then_the_watchdog_holds_and_lands(rig: Rig) -> None:
    v = rig.vehicles[0]
    emu_v = rig.emu.vehicle(1)
    sim = rig.world.vehicles["v0"]
    v.connect(5.0)
    assert all(c.ok for c in v.preflight(5.0))  # the recommended values
    v.arm(5.0)
    assert emu_v.mode == "guided" and sim.armed  # arm switched to GUIDED first
    v.takeoff(1.2, 10.0)
    st = v.status()
    assert st.mode == "guided (hold)" and st.authority is Authority.OURS and st.landed_state is LandedState.IN_AIR, st
    assert float(sim.position_m[2]) == pytest.approx(1.2, abs=0.02)
    x0 = float(sim.position_m[0])
    fly(v, (0.0, 1.0, 0.0), 1.0)  # east in NED
    assert float(sim.position_m[0]) - x0 == pytest.approx(1.0, abs=0.2)
    v.command(VelocityCommand(0.0, 0.0, 0.0, 0.3, time.monotonic() + 0.5))  # yaw 0.3 rad clockwise from north
    assert wait(lambda: math.isclose(float(sim.yaw_rad), math.pi / 2 - 0.3, abs_tol=1e-6), 0.5)
    v.command(VelocityCommand(1.0, 0.0, 0.0, None, time.monotonic() + 0.3))
    t_deadline = time.monotonic() + 0.3
    assert wait(lambda: sim.velocity_mps[1] > 0.9, 0.3)
    assert wait(lambda: float(np.linalg.norm(sim.velocity_mps)) == 0.0, 0.6)
    assert time.monotonic() - t_deadline < 0.12  # held within about one stream period
    assert wait(lambda: emu_v.mode == "land", 1.5)
    assert time.monotonic() - t_deadline == pytest.approx(1.0, abs=0.15)  # land_after_s
    assert wait(lambda: v.status().landed_state is LandedState.ON_GROUND and not v.status().armed, 6.0)
    assert emu_v.velocity_timeouts == 0  # the link's stream never let GUID_TIMEOUT expire


def test_a_stall_of_our_stream_holds_then_lands_and_is_never_flown_again_silently() -> None:
    r = Rig(params={**RECOMMENDED, "GUID_TIMEOUT": 1.0}, land_after_s=2.0)
    try:
        v = r.vehicles[0]
        emu_v = r.emu.vehicle(1)
        sim = r.world.vehicles["v0"]
        r.up(v)
        v.command(VelocityCommand(1.0, 0.0, 0.0, None, time.monotonic() + 10.0))  # a long deadline
        time.sleep(0.3)
        with r.link.lock:  # this process stalls longer than GUID_TIMEOUT: ArduPilot stops by itself
            time.sleep(1.2)
        t_stall = time.monotonic() - 1.2
        assert emu_v.velocity_timeouts == 1
        assert wait(lambda: v.status().authority is Authority.PILOT, 0.3)
        assert "stalled" in v.status().detail and emu_v.mode == "guided"
        n = len(emu_v.received)
        fly(v, (1.0, 0.0, 0.0), 0.4)  # still-valid commands are not flown after the stall
        assert float(np.linalg.norm(sim.velocity_mps)) == 0.0 and sim.flying
        assert emu_v.received[n:].count("SET_POSITION_TARGET_LOCAL_NED") >= 5  # zero-velocity holds
        assert wait(lambda: emu_v.mode == "land", 2.0)
        assert time.monotonic() - t_stall == pytest.approx(2.0, abs=0.2)  # land_after_s after the stall began
        assert wait(lambda: not sim.flying, 5.0)
    finally:
        r.close()


def test_a_mode_switch_loses_the_vehicle_and_only_resume_offboard_takes_it_back(rig: Rig) -> None:
    v = rig.vehicles[0]
    emu_v = rig.emu.vehicle(1)
    rig.up(v)
    with rig.emu.lock:
        emu_v.set_copter_mode("loiter")  # a pilot's switch
    assert wait(lambda: v.status().authority is Authority.PILOT, 1.5)
    assert "left GUIDED (mode loiter)" in v.status().detail
    n = emu_v.received.count("SET_POSITION_TARGET_LOCAL_NED")
    fly(v, (1.0, 0.0, 0.0), 0.4)
    assert emu_v.received.count("SET_POSITION_TARGET_LOCAL_NED") <= n + 1 and emu_v.mode == "loiter"
    v.resume_offboard(5.0)  # the explicit decision
    assert emu_v.mode == "guided" and v.status().authority is Authority.OURS
    v.land()
    assert wait(lambda: emu_v.mode == "land", 1.0)


def test_the_gcs_failsafe_lands_a_vehicle_whose_ground_station_went_silent() -> None:
    # FS_GCS_TIMEOUT 2 s (ArduCopter's smallest; our heartbeat is 1 Hz); land_after_s long: the failsafe, not our
    # watchdog, lands it
    r = Rig(params={**RECOMMENDED, "FS_GCS_ENABLE": 5, "FS_GCS_TIMEOUT": 2.0}, land_after_s=10.0)
    try:
        v = r.vehicles[0]
        emu_v = r.emu.vehicle(1)
        r.up(v)
        assert emu_v.mode == "guided" and not emu_v.gcs_failsafe
        with r.link.lock:  # no GCS heartbeat (nor set-point) for 2.2 s: under the stall rule's 0.8 * GUID_TIMEOUT
            time.sleep(2.2)
        assert wait(lambda: emu_v.mode == "land", 0.5)
        assert wait(lambda: v.status().authority is Authority.PILOT and "mode land" in v.status().detail, 1.5)
        assert wait(lambda: not r.world.vehicles["v0"].flying, 5.0)
    finally:
        r.close()


def test_the_personality_guid_timeout_stops_velocity_targets_but_not_position_targets() -> None:
    """Plain pymavlink against the emulated ArduCopter: modes, one ACK, take-off in GUIDED, GUID_TIMEOUT."""
    world = SimWorld(dt_s=0.1, vehicles={"v0": SimVehicle("v0", np.array([0.0, 0.0, 0.0]))}, targets={}, seed=0)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.05)
    emu = MavlinkEmulator(world, [EmulatedVehicle("v0", 1, gcs.getsockname()[1], autopilot="ardupilot",
                                                  params={"GUID_TIMEOUT": 0.5})]).start()
    mav = mavlink.MAVLink(None, 255, 190)
    rx = mavlink.MAVLink(None, 255, 190)
    peer = ("127.0.0.1", emu.port_of(1))
    got: list[mavlink.MAVLink_message] = []

    def send(msg: mavlink.MAVLink_message) -> None:
        gcs.sendto(msg.pack(mav), peer)

    def pump(pred: Callable[[], bool], timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not pred():
            try:
                got.extend(rx.parse_buffer(gcs.recv(65535)) or [])
            except TimeoutError:
                pass
        return pred()

    def command(cmd: int, *p: float) -> list[int]:
        got.clear()
        send(mav.command_long_encode(1, 1, cmd, 0, *(list(p) + [0.0] * (7 - len(p)))))
        pump(lambda: False, 0.15)
        return [m.result for m in got if m.get_type() == "COMMAND_ACK" and m.command == cmd]

    sim = world.vehicles["v0"]
    try:
        assert pump(lambda: any(m.get_type() == "HEARTBEAT" for m in got), 2.0)
        hb = next(m for m in got if m.get_type() == "HEARTBEAT")
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == COPTER_MODES["stabilize"]
        assert command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == [0]
        caps = next(m.capabilities for m in got if m.get_type() == "AUTOPILOT_VERSION")
        assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        assert not caps & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        takeoff = mavlink.MAV_CMD_NAV_TAKEOFF
        assert command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == [mavlink.MAV_RESULT_ACCEPTED]
        assert command(takeoff, 0, 0, 0, math.nan, 0, 0, 1.0) == [mavlink.MAV_RESULT_FAILED]  # not GUIDED
        assert command(mavlink.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES["guided"]) == [mavlink.MAV_RESULT_ACCEPTED]
        assert command(takeoff, 0, 0, 0, math.nan, 0, 0, 1.0) == [mavlink.MAV_RESULT_ACCEPTED]
        assert pump(lambda: not sim.taking_off, 3.0) and float(sim.position_m[2]) == pytest.approx(1.0)
        vel_mask, pos_mask = 0b110111000111, 0b110111111000  # ignore position (velocity), acceleration, yaw
        send(mav.set_position_target_local_ned_encode(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, vel_mask,
                                                      0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0))
        assert pump(lambda: sim.velocity_mps[1] == pytest.approx(1.0), 0.2)  # north
        assert pump(lambda: float(np.linalg.norm(sim.velocity_mps)) == 0.0, 0.8)  # GUID_TIMEOUT 0.5 s: stopped
        assert emu.vehicle(1).velocity_timeouts == 1 and emu.vehicle(1).mode == "guided"
        send(mav.set_position_target_local_ned_encode(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, pos_mask,
                                                      4.0, 0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0))  # 4 m north
        assert pump(lambda: float(sim.position_m[1]) == pytest.approx(4.0, abs=0.01), 2.5)  # > GUID_TIMEOUT
        assert command(mavlink.MAV_CMD_DO_SET_MODE, 1, 8) == [mavlink.MAV_RESULT_FAILED]  # no mode 8 in Copter
        assert command(mavlink.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES["land"]) == [mavlink.MAV_RESULT_ACCEPTED]
        assert pump(lambda: not sim.flying and not sim.armed, 6.0)
    finally:
        emu.stop()
        gcs.close()


def test_a_mode_chosen_during_the_take_off_is_never_switched_back(rig: Rig) -> None:
    v = rig.vehicles[0]
    emu_v = rig.emu.vehicle(1)
    sim = rig.world.vehicles["v0"]
    v.connect(5.0)
    v.arm(5.0)

    commands_then: list[int] = []

    def pilot() -> None:  # a failsafe or a pilot picks LAND while it climbs
        assert wait(lambda: sim.taking_off, 3.0)
        with rig.emu.lock:
            emu_v.set_copter_mode("land")
            commands_then.append(emu_v.received.count("COMMAND_LONG"))

    th = threading.Thread(target=pilot)
    th.start()
    with pytest.raises(DriverError, match=r"take-off did not finish|left GUIDED during the take-off"):
        v.takeoff(3.0, 1.5)
    th.join()
    assert emu_v.received.count("COMMAND_LONG") == commands_then[0]  # no DO_SET_MODE GUIDED after it
    assert wait(lambda: not sim.flying, 5.0) and emu_v.mode == "land"
