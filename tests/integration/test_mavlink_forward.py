"""Forwarding of the vehicles' MAVLink to another ground station (``drivers/mavlink_forward.py``), on loopback.

A raw UDP socket on an ephemeral 127.0.0.1 port plays QGroundControl (which users run on UDP 14550): it
receives the vehicles' frames byte for byte, and what it sends back is dropped (read-only, the default)
or passed on to the vehicles (``forward_writable = true``): an arm from it arms, a mode switch from it
takes the vehicle away from us (lost to a pilot, no silent return). Frames from a third address are dropped.
"""

from __future__ import annotations

import secrets
import socket
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pymavlink")

from pymavlink.dialects.v20 import common as mavlink

from groundstation.core.frames import FrameParams
from groundstation.drivers.base import Authority, LinkContext, VehicleLimits
from groundstation.drivers.mavlink import MavlinkLink, MavlinkLinkOptions, MavlinkVehicle, MavlinkVehicleOptions
from groundstation.drivers.mavlink_forward import parse_endpoint
from groundstation.sitl.mavlink_emulator import EmulatedVehicle, MavlinkEmulator, px4_custom_mode
from groundstation.sitl.world import SimVehicle, SimWorld

from .test_mavlink_driver import Sink, free_udp_port, wait

HOME = FrameParams(origin_m=(0.0, 0.0, 0.0), convention="ned")


class Qgc:
    """The other ground station: a UDP socket the link forwards to; it answers where the frames come from."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        self.frames: list[tuple[bytes, mavlink.MAVLink_message]] = []
        self.link_addr: tuple[str, int] | None = None

    @property
    def endpoint(self) -> str:
        host, port = self.sock.getsockname()
        return f"{host}:{port}"

    def pump(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not pred():
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            self.link_addr = addr
            for m in self.rx.parse_buffer(data) or []:
                self.frames.append((bytes(m.get_msgbuf()), m))
        return pred()

    def types(self, sysid: int) -> set[str]:
        return {m.get_type() for _, m in self.frames if m.get_srcSystem() == sysid}

    def send(self, msg: mavlink.MAVLink_message) -> None:
        assert self.link_addr is not None
        self.sock.sendto(msg.pack(self.mav), self.link_addr)

    def close(self) -> None:
        self.sock.close()


class Rig:
    def __init__(self, writable: bool, signing_key_file: str = "", key: bytes | None = None) -> None:
        self.world = SimWorld(dt_s=0.1, vehicles={f"v{i}": SimVehicle(f"v{i}", np.array([3.0 * i, 0.0, 0.0]))
                                                  for i in range(2)}, targets={}, seed=0)
        self.qgc = Qgc()
        port = free_udp_port()
        opts = MavlinkLinkOptions(forward_to=self.qgc.endpoint, forward_writable=writable,
                                  signing_key_file=signing_key_file)
        self.link = MavlinkLink(f"mavlink+udpin://127.0.0.1:{port}", opts,
                                LinkContext(clock=time.monotonic, sink=Sink(time.monotonic), land_after_s=2.0))
        self.vehicles: list[MavlinkVehicle] = [
            self.link.add_vehicle(f"a{i}", MavlinkVehicleOptions(system_id=i + 1), VehicleLimits()) for i in range(2)]
        self.link.open(2.0)
        natives = [FrameParams(origin_m=(3.0 * i, 0.0, 0.0), convention="ned") for i in range(2)]
        self.emu = MavlinkEmulator(self.world, [EmulatedVehicle(f"v{i}", i + 1, port, native=natives[i],
                                                                signing_key=key) for i in range(2)]).start()
        for v in self.vehicles:
            v.connect(5.0)

    def close(self) -> None:
        self.link.close()
        self.emu.stop()
        self.qgc.close()


def test_parse_endpoint() -> None:
    assert parse_endpoint("127.0.0.1:14550") == ("127.0.0.1", 14550)
    assert parse_endpoint("udp://localhost:14550") == ("localhost", 14550)
    for bad in ("14550", "127.0.0.1:", "127.0.0.1:99999", "host:port"):
        with pytest.raises(ValueError, match="forward_to must be"):
            parse_endpoint(bad)
    with pytest.raises(ValueError, match="forward_to must be"):
        MavlinkLinkOptions(forward_to="127.0.0.1")


def test_read_only_forwards_every_vehicles_frames_and_drops_what_comes_back(tmp_path: Path) -> None:
    key = secrets.token_bytes(32)
    (tmp_path / "k").write_bytes(key)
    r = Rig(writable=False, signing_key_file=str(tmp_path / "k"), key=key)
    try:
        q = r.qgc
        assert q.pump(lambda: {"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE"} <= q.types(1) & q.types(2), 2.0)
        assert not q.types(255)  # only the vehicles' frames, none of ours
        assert all(raw[0] == 0xFD and raw[2] & 0x01 for raw, _ in q.frames)  # byte for byte: still signed
        assert q.link_addr is not None and q.link_addr[0] == "127.0.0.1"
        ap = r.emu.vehicle(1)
        n = len(ap.received)
        q.send(q.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        q.send(q.mav.command_long_encode(0, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 6, 0, 0, 0, 0))  # all: land
        q.send(q.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        fwd = r.link.forwarder
        assert fwd is not None
        assert wait(lambda: fwd.uplink_dropped.get("COMMAND_LONG") == 2 and fwd.uplink_dropped.get("HEARTBEAT") == 1,
                    1.0), fwd.uplink_dropped
        time.sleep(0.2)
        assert not r.world.vehicles["v0"].armed and ap.mode == "auto.loiter"
        assert "COMMAND_LONG" not in ap.received[n:] and fwd.uplink_forwarded == 0
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.1", 0))
        stranger.sendto(q.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(q.mav), q.link_addr)
        assert wait(lambda: fwd.foreign_dropped == 1, 1.0)
        stranger.close()
    finally:
        r.close()


def test_writable_passes_the_other_stations_messages_on_and_its_mode_switch_is_not_fought() -> None:
    r = Rig(writable=True)
    try:
        q = r.qgc
        assert q.pump(lambda: "HEARTBEAT" in q.types(1), 2.0)
        q.pump(lambda: False, 0.3)  # what was queued since connect (its parameter reads)
        q.frames.clear()
        q.send(q.mav.param_request_read_encode(2, 1, b"COM_OF_LOSS_T", -1))  # to vehicle 2 only
        assert q.pump(lambda: any(m.get_type() == "PARAM_VALUE" for _, m in q.frames), 1.0)
        assert {m.get_srcSystem() for _, m in q.frames if m.get_type() == "PARAM_VALUE"} == {2}
        v0 = r.vehicles[0]
        v0.arm(5.0)
        v0.takeoff(1.0, 10.0)
        assert v0.status().authority is Authority.OURS
        q.send(q.mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0))  # AUTO_LOITER
        assert wait(lambda: r.emu.vehicle(1).mode == "auto.loiter", 1.0)
        assert wait(lambda: v0.status().authority is Authority.PILOT, 1.5)  # taken by the operator: not fought
        assert r.link.forwarder is not None and r.link.forwarder.uplink_forwarded >= 2
        time.sleep(0.5)
        assert r.emu.vehicle(1).mode == "auto.loiter"
        loiter = px4_custom_mode("auto", "loiter")  # and the other station sees the mode it chose
        assert q.pump(lambda: any(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and m.custom_mode == loiter
                                  for _, m in q.frames), 1.5)
    finally:
        r.close()
