"""The MAVLink vehicle emulator (``sitl/mavlink_emulator.py``) spoken to with plain pymavlink over loopback.

The client is a UDP socket on 127.0.0.1 and pymavlink's generated MAVLink 2 ``common`` class, packing and
parsing bytes; it checks the PX4 behaviours the emulator reproduces: the heartbeat's PX4 custom mode, the
double ACK of DO_SET_MODE, OFFBOARD and arming refused without a set-point stream, the offboard-loss
fallback and the automatic return to OFFBOARD, requested message rates, the parameter protocol (no reply
for an unknown parameter), velocity set-points in the local NED frame, several vehicles at once.
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable

import numpy as np
import pytest

pytest.importorskip("pymavlink")

from pymavlink.dialects.v20 import common as mavlink

from groundstation.core.frames import FrameParams
from groundstation.sitl.mavlink_emulator import (
    PX4_MAIN,
    EmulatedVehicle,
    MavlinkEmulator,
    param_from_wire,
    px4_custom_mode,
    px4_mode_name,
)
from groundstation.sitl.world import SimVehicle, SimWorld


class Client:
    """A GCS on 127.0.0.1: its own UDP port (the emulator streams to it), pymavlink for the bytes."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER)
        self.msgs: list[tuple[float, mavlink.MAVLink_message]] = []
        self.peer: dict[int, tuple[str, int]] = {}

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            for m in self.mav.parse_buffer(data) or []:
                self.peer[m.get_srcSystem()] = addr
                self.msgs.append((time.monotonic(), m))

    def send(self, sysid: int, msg: mavlink.MAVLink_message) -> None:
        self.sock.sendto(msg.pack(self.mav), self.peer[sysid])

    def of(self, sysid: int, kind: str, since: float = 0.0) -> list[mavlink.MAVLink_message]:
        return [m for t, m in self.msgs if t >= since and m.get_srcSystem() == sysid and m.get_type() == kind]

    def wait(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if pred():
                return True
            self.pump(0.01)
        return pred()

    def command(self, sysid: int, cmd: int, *params: float) -> float:
        p = list(params) + [0.0] * (7 - len(params))
        t = time.monotonic()
        self.send(sysid, self.mav.command_long_encode(sysid, 1, cmd, 0, *p))
        return t

    def acks(self, sysid: int, cmd: int, since: float) -> list[int]:
        return [m.result for m in self.of(sysid, "COMMAND_ACK", since) if m.command == cmd]

    def setpoint(self, sysid: int, vn: float = 0.0, ve: float = 0.0, vd: float = 0.0) -> None:
        mask = 0b111 | (0b111 << 6) | (1 << 10) | (1 << 11)  # velocity only
        self.send(sysid, self.mav.set_position_target_local_ned_encode(
            0, sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0))

    def stream(self, sysid: int, seconds: float, hz: float = 20.0, **v: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.setpoint(sysid, **v)
            self.pump(1.0 / hz)

    def mode(self, sysid: int) -> str:
        hb = self.of(sysid, "HEARTBEAT")
        return px4_mode_name(hb[-1].custom_mode) if hb else "none"

    def close(self) -> None:
        self.sock.close()


HOME = FrameParams(origin_m=(5.0, -3.0, 0.0), yaw_rad=0.0, convention="ned")


@pytest.fixture
def rig() -> tuple[MavlinkEmulator, Client]:
    world = SimWorld(dt_s=0.1, vehicles={f"v{i}": SimVehicle(f"v{i}", np.array([5.0 + 3 * i, -3.0, 0.0]))
                                         for i in range(2)}, targets={}, seed=0)
    client = Client()
    emu = MavlinkEmulator(world, [EmulatedVehicle("v0", 1, client.port, native=HOME),
                                  EmulatedVehicle("v1", 2, client.port, native=HOME)]).start()
    assert client.wait(lambda: bool(client.of(1, "HEARTBEAT")) and bool(client.of(2, "HEARTBEAT")), 3.0)
    yield emu, client
    emu.stop()
    client.close()


def take_off(client: Client, sysid: int) -> None:
    t = client.command(sysid, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert client.wait(lambda: client.acks(sysid, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, t), 1.0)
    assert client.acks(sysid, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, t) == [mavlink.MAV_RESULT_ACCEPTED]
    client.send(sysid, client.mav.param_set_encode(sysid, 1, b"MIS_TAKEOFF_ALT", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    client.pump(0.05)
    client.command(sysid, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
    t = time.monotonic()
    assert client.wait(lambda: any(m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
                                   for m in client.of(sysid, "EXTENDED_SYS_STATE", t))
                       and any(px4_mode_name(m.custom_mode) == "auto.loiter" for m in client.of(sysid, "HEARTBEAT", t)),
                       4.0), client.mode(sysid)


def test_heartbeat_is_px4_with_its_custom_mode_and_each_vehicle_has_its_id(rig: tuple[MavlinkEmulator, Client]) -> None:
    _, client = rig
    for sysid in (1, 2):
        hb = client.of(sysid, "HEARTBEAT")[-1]
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavlink.MAV_TYPE_QUADROTOR
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert px4_mode_name(hb.custom_mode) == "auto.loiter"  # as the real PX4 SITL on the ground without RC
    assert client.peer[1] != client.peer[2]  # one UDP port each, as PX4 SITL instances
    assert px4_custom_mode("auto", "loiter") == (4 << 16) | (3 << 24)


def test_local_position_ned_is_in_the_vehicles_own_frame_and_streams_at_30_hz(
        rig: tuple[MavlinkEmulator, Client]) -> None:
    _, client = rig
    t0 = time.monotonic()
    client.pump(1.0)
    lp = client.of(2, "LOCAL_POSITION_NED", t0)
    assert 25 <= len(lp) <= 35, len(lp)
    assert (lp[-1].x, lp[-1].y, lp[-1].z) == pytest.approx((0.0, 3.0, 0.0))  # 3 m east of home: NED (0, 3, 0)
    assert client.of(1, "EXTENDED_SYS_STATE", t0)[-1].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert client.of(1, "SYS_STATUS", t0)[-1].battery_remaining == 100


def test_set_message_interval_changes_the_rate(rig: tuple[MavlinkEmulator, Client]) -> None:
    _, client = rig
    t = client.command(1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / 100)
    client.pump(0.1)
    assert client.acks(1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, t) == [mavlink.MAV_RESULT_ACCEPTED]
    t0 = time.monotonic()
    client.pump(1.0)
    n = len(client.of(1, "LOCAL_POSITION_NED", t0))
    assert 80 <= n <= 110, n
    assert 25 <= len(client.of(2, "LOCAL_POSITION_NED", t0)) <= 35  # the other vehicle keeps its rate
    client.command(1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / 1000)
    client.pump(0.1)
    t0 = time.monotonic()
    client.pump(1.0)
    assert 100 <= len(client.of(1, "LOCAL_POSITION_NED", t0)) <= 130  # capped at about 120 Hz, like PX4
    t = client.command(1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1e6 / 5)
    client.pump(0.1)
    assert client.acks(1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, t) == [mavlink.MAV_RESULT_FAILED]  # as the real PX4


def test_offboard_without_a_stream_is_accepted_then_rejected_and_arming_in_offboard_is_refused(
        rig: tuple[MavlinkEmulator, Client]) -> None:
    _, client = rig
    t = client.command(1, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN["offboard"])
    assert client.wait(lambda: len(client.acks(1, mavlink.MAV_CMD_DO_SET_MODE, t)) >= 2, 1.0)
    assert client.acks(1, mavlink.MAV_CMD_DO_SET_MODE, t) == [mavlink.MAV_RESULT_ACCEPTED,
                                                               mavlink.MAV_RESULT_TEMPORARILY_REJECTED]
    client.pump(1.1)
    assert client.mode(1) == "auto.loiter"
    # with a stream: OFFBOARD (the double ACK, both ACCEPTED); then arming without a stream is refused
    client.stream(1, 0.5)
    t = client.command(1, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN["offboard"])
    client.stream(1, 0.2)
    assert client.acks(1, mavlink.MAV_CMD_DO_SET_MODE, t) == [mavlink.MAV_RESULT_ACCEPTED] * 2
    client.pump(1.2)  # the stream stops: arming in OFFBOARD is refused
    t = client.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.pump(0.1)
    assert client.acks(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, t) == [mavlink.MAV_RESULT_DENIED]
    client.stream(1, 0.3)
    t = client.command(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.stream(1, 0.1)
    assert client.acks(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, t) == [mavlink.MAV_RESULT_ACCEPTED]


def test_velocity_set_points_fly_in_local_ned_then_loss_falls_back_and_resuming_returns_to_offboard(
        rig: tuple[MavlinkEmulator, Client]) -> None:
    emu, client = rig
    take_off(client, 1)
    assert emu.world.vehicles["v0"].position_m[2] == pytest.approx(1.0, abs=0.02)
    client.stream(1, 0.3, vn=1.0)
    t = client.command(1, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN["offboard"])
    client.stream(1, 0.2, vn=1.0)
    assert client.acks(1, mavlink.MAV_CMD_DO_SET_MODE, t)[-1] == mavlink.MAV_RESULT_ACCEPTED
    y0, t0 = float(emu.world.vehicles["v0"].position_m[1]), time.monotonic()
    client.stream(1, 1.0, vn=1.0)  # north in NED = world +y
    moved, took = float(emu.world.vehicles["v0"].position_m[1]) - y0, time.monotonic() - t0
    assert moved == pytest.approx(took * 1.0, abs=0.15), (moved, took)
    assert client.mode(1) == "offboard"
    t_loss = time.monotonic()
    client.pump(0.9)  # no set-points for more than COM_OF_LOSS_T: the fallback (no RC: RTL; home is 1 m away,
    assert client.wait(lambda: emu.vehicle(1).mode != "offboard", 1.0)  # so RTL soon becomes its landing)
    assert emu.vehicle(1).mode in ("auto.rtl", "auto.land")
    assert client.wait(lambda: any(px4_mode_name(m.custom_mode) != "offboard"  # the 1 Hz heartbeat says so
                                   for m in client.of(1, "HEARTBEAT", t_loss + 1.0)), 1.5)
    t = time.monotonic()
    client.setpoint(1, 0.0)  # a single set-point: PX4 goes back to OFFBOARD by itself (within about 25 ms)
    assert client.wait(lambda: emu.vehicle(1).mode == "offboard", 0.2)
    end = time.monotonic() + 1.5  # keep streaming (else it falls back again) until the heartbeat says so

    def seen() -> bool:
        return any(px4_mode_name(m.custom_mode) == "offboard" for m in client.of(1, "HEARTBEAT", t))

    while time.monotonic() < end and not seen():
        client.setpoint(1, 0.0)
        client.pump(0.05)
    assert seen() and emu.vehicle(1).mode == "offboard"


def test_a_mode_commanded_after_the_loss_stops_the_automatic_return(rig: tuple[MavlinkEmulator, Client]) -> None:
    emu, client = rig
    take_off(client, 2)
    client.stream(2, 0.3)
    client.command(2, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN["offboard"])
    client.stream(2, 0.3)
    assert emu.vehicle(2).mode == "offboard"
    client.pump(1.2)
    assert emu.vehicle(2).mode == "auto.rtl"
    client.command(2, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN["auto"], 3)
    client.pump(0.1)
    client.stream(2, 0.3)
    assert emu.vehicle(2).mode == "auto.loiter"


def test_land_descends_and_disarms(rig: tuple[MavlinkEmulator, Client]) -> None:
    emu, client = rig
    take_off(client, 1)
    client.command(1, mavlink.MAV_CMD_NAV_LAND)
    assert client.wait(lambda: client.of(1, "EXTENDED_SYS_STATE")[-1].landed_state == mavlink.MAV_LANDED_STATE_LANDING,
                       1.0)
    assert client.wait(lambda: not (client.of(1, "HEARTBEAT")[-1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
                       4.0)
    assert emu.world.vehicles["v0"].position_m[2] == 0.0


def test_parameters_read_set_and_unknown_gets_no_reply(rig: tuple[MavlinkEmulator, Client]) -> None:
    _, client = rig
    t = time.monotonic()
    for name in (b"COM_OF_LOSS_T", b"COM_OBL_RC_ACT", b"NAV_DLL_ACT", b"NO_SUCH_PARAM"):
        client.send(1, client.mav.param_request_read_encode(1, 1, name, -1))
    client.send(1, client.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", struct_int(4), mavlink.MAV_PARAM_TYPE_INT32))
    client.pump(0.3)
    vals = [(m.param_id, param_from_wire(m.param_value, m.param_type)) for m in client.of(1, "PARAM_VALUE", t)]
    assert vals == [("COM_OF_LOSS_T", 1.0), ("COM_OBL_RC_ACT", 0.0), ("NAV_DLL_ACT", 0.0), ("COM_OBL_RC_ACT", 4.0)]


def struct_int(v: int) -> float:
    import struct
    return struct.unpack("<f", struct.pack("<i", v))[0]
