"""MAVLink 2 signing of the pymavlink link (``drivers/mavlink_signing.py``), from bytes, on UDP loopback.

Keys are made at test time (``secrets.token_bytes``), never committed. A raw UDP socket plays the vehicle:
its frames are packed by pymavlink with or without the key, or written by hand, and the link's answers are
checked byte by byte (the signature recomputed with hashlib, as the MAVLink 2 spec defines it). Then the
emulator signs (or not, or with another key, or speaks MAVLink 1) and the driver connects or refuses.
"""

from __future__ import annotations

import hashlib
import logging
import os
import secrets
import socket
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pymavlink")

from pymavlink.dialects.v20 import common as mavlink

from groundstation.drivers.base import DriverError, LinkContext, VehicleLimits
from groundstation.drivers.mavlink import MavlinkLink, MavlinkLinkOptions, MavlinkVehicleOptions
from groundstation.drivers.mavlink_signing import LinkSigning, classify, load_key, timestamp_now
from groundstation.sitl.mavlink_emulator import EmulatedVehicle, MavlinkEmulator
from groundstation.sitl.world import SimVehicle, SimWorld


class NullSink:
    def odometry(self, agent_id: str, odom: object) -> None:
        pass

    def ranges(self, agent_id: str, readings: object) -> None:
        pass

    def status(self, agent_id: str, status: object) -> None:
        pass


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def key_file(tmp_path: Path, key: bytes, name: str = "mavlink.key") -> Path:
    p = tmp_path / name
    p.write_bytes(key)
    p.chmod(0o600)
    return p


def signer(key: bytes | None, sysid: int = 1) -> mavlink.MAVLink:
    """A vehicle's pymavlink packer: signing with ``key`` (None: unsigned)."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.timestamp = timestamp_now()
    return mav


def heartbeat(mav: mavlink.MAVLink, mavlink1: bool = False) -> bytes:
    msg = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0)
    return msg.pack(mav, force_mavlink1=mavlink1)


class Bench:
    """A signing link with one vehicle (system 1) and a raw UDP socket that plays it."""

    def __init__(self, tmp_path: Path) -> None:
        self.key = secrets.token_bytes(32)
        self.port = free_udp_port()
        opts = MavlinkLinkOptions(signing_key_file=str(key_file(tmp_path, self.key)))
        self.link = MavlinkLink(f"mavlink+udpin://127.0.0.1:{self.port}", opts,
                                LinkContext(clock=time.monotonic, sink=NullSink()))
        self.veh = self.link.add_vehicle("a1", MavlinkVehicleOptions(system_id=1), VehicleLimits())
        self.link.open(1.0)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.port))

    def settle(self) -> None:
        time.sleep(0.1)

    def close(self) -> None:
        self.link.close()
        self.sock.close()


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[Bench]:
    b = Bench(tmp_path)
    try:
        yield b
    finally:
        b.close()


def test_key_files_raw_or_hex_and_bad_ones_name_the_file(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    key = secrets.token_bytes(32)
    assert load_key(key_file(tmp_path, key, "raw.key")) == key
    assert load_key(key_file(tmp_path, (key.hex() + "\n").encode(), "hex.key")) == key
    short = key_file(tmp_path, key[:16], "short.key")
    with pytest.raises(DriverError, match=r"short\.key.*32 raw bytes or 64 hex digits"):
        load_key(short)
    with pytest.raises(DriverError, match=r"missing\.key.*cannot read"):
        load_key(tmp_path / "missing.key")
    open_key = key_file(tmp_path, key, "open.key")
    os.chmod(open_key, 0o644)
    with caplog.at_level(logging.WARNING, logger="groundstation.drivers.mavlink_signing"):
        load_key(open_key)
    assert "readable by other users" in caplog.text
    link = MavlinkLink(f"mavlink+udpin://127.0.0.1:{free_udp_port()}",
                       MavlinkLinkOptions(signing_key_file=str(short)), LinkContext(clock=time.monotonic,
                                                                                     sink=NullSink()))
    with pytest.raises(DriverError, match=r"short\.key"):
        link.open(1.0)  # the key is read at open: a bad file fails there, naming it
    assert not link.is_open


def test_signed_frames_are_accepted_and_the_links_frames_are_signed_with_the_key(bench: Bench) -> None:
    bench.send(heartbeat(signer(bench.key)))
    bench.settle()
    assert bench.veh._hb_count == 1 and bench.link.signing is not None
    assert bench.link.signing.refused_counts == {"mavlink1": 0, "unsigned": 0, "bad signature": 0}
    frame, _ = bench.sock.recvfrom(65535)  # the link's GCS heartbeat, now that it knows the vehicle's address
    assert frame[0] == 0xFD and frame[2] & 0x01  # MAVLink 2, incompat flag SIGNED
    payload_len = frame[1]
    assert len(frame) == 10 + payload_len + 2 + 13  # header, payload, CRC, signature block
    assert frame[5] == 255 and int.from_bytes(frame[7:10], "little") == mavlink.MAVLINK_MSG_ID_HEARTBEAT
    link_id = frame[-13]
    stamp = int.from_bytes(frame[-12:-6], "little")
    assert link_id == 0 and abs(stamp - timestamp_now()) < 10 * 100_000  # 10 us units since 2015, within 10 s
    assert frame[-6:] == hashlib.sha256(bench.key + frame[:-6]).digest()[:6]
    assert frame[-6:] != hashlib.sha256(secrets.token_bytes(32) + frame[:-6]).digest()[:6]


def test_unsigned_wrong_key_mavlink1_and_replayed_frames_are_refused_and_counted(
        bench: Bench, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="groundstation.drivers.mavlink_signing"):
        bench.send(heartbeat(signer(None)))                          # unsigned MAVLink 2
        bench.send(heartbeat(signer(secrets.token_bytes(32))))       # another key
        bench.send(heartbeat(signer(None), mavlink1=True))           # MAVLink 1
        bench.send(heartbeat(signer(bench.key), mavlink1=True))      # MAVLink 1 even from a keyed packer
        bench.settle()
    assert bench.veh._hb_count == 0 and bench.veh._peer is None  # none of them was taken
    assert bench.link.signing is not None
    assert bench.link.signing.refused_counts == {"mavlink1": 2, "unsigned": 1, "bad signature": 1}
    assert "unsigned MAVLink 2 frame" in caplog.text and "MAVLink 1 frame" in caplog.text
    assert "signed with another key" in caplog.text
    good = heartbeat(signer(bench.key))
    bench.send(good)
    bench.settle()
    assert bench.veh._hb_count == 1
    bench.send(good)  # the same bytes again: its timestamp is not newer than its stream's
    bench.settle()
    assert bench.veh._hb_count == 1 and bench.link.signing.refused_counts["bad signature"] == 2
    # a signed frame with a byte of its payload changed: the CRC is recomputed, the signature cannot be
    forged = bytearray(heartbeat(signer(bench.key)))
    forged[10] ^= 0x01  # custom_mode's first byte
    crc = mavlink.x25crc(forged[1:10 + forged[1]])
    crc.accumulate(struct.pack("B", mavlink.MAVLink_heartbeat_message.crc_extra))
    forged[10 + forged[1]:12 + forged[1]] = struct.pack("<H", crc.crc)
    bench.send(bytes(forged))
    bench.settle()
    assert bench.veh._hb_count == 1 and bench.link.signing.refused_counts["bad signature"] == 3


def test_classify_from_bytes() -> None:
    key = secrets.token_bytes(32)
    assert classify(heartbeat(signer(None), mavlink1=True)) == "mavlink1"
    assert classify(heartbeat(signer(None))) == "unsigned"
    assert classify(heartbeat(signer(key))) == "bad signature"
    with pytest.raises(DriverError, match="32 bytes"):
        LinkSigning(b"short")


@pytest.mark.parametrize(("vehicle_key", "mavlink1", "refused_as"), [
    ("same", False, None), (None, False, "unsigned"), ("other", False, "bad signature"), (None, True, "mavlink1")])
def test_the_driver_against_a_signing_emulator(tmp_path: Path, vehicle_key: str | None, mavlink1: bool,
                                               refused_as: str | None) -> None:
    key = secrets.token_bytes(32)
    port = free_udp_port()
    link = MavlinkLink(f"mavlink+udpin://127.0.0.1:{port}",
                       MavlinkLinkOptions(signing_key_file=str(key_file(tmp_path, key))),
                       LinkContext(clock=time.monotonic, sink=NullSink()))
    veh = link.add_vehicle("a1", MavlinkVehicleOptions(system_id=1), VehicleLimits())
    world = SimWorld(dt_s=0.1, vehicles={"v0": SimVehicle("v0", np.zeros(3))}, targets={}, seed=0)
    emu_key = {"same": key, "other": secrets.token_bytes(32), None: None}[vehicle_key]
    emu = MavlinkEmulator(world, [EmulatedVehicle("v0", 1, port, signing_key=emu_key, mavlink1=mavlink1)])
    link.open(1.0)
    emu.start()
    try:
        if refused_as is None:
            veh.connect(5.0)
            assert all(c.ok for c in veh.preflight(5.0))
            veh.arm(5.0)
            assert world.vehicles["v0"].armed
            assert link.signing is not None and sum(link.signing.refused_counts.values()) == 0
            assert "BAD_DATA" not in emu.vehicle(1).received  # the emulator took every frame of ours
        else:
            with pytest.raises(DriverError, match="no heartbeat"):
                veh.connect(1.0)
            assert link.signing is not None and link.signing.refused_counts[refused_as] >= 1
            assert sum(n for r, n in link.signing.refused_counts.items() if r != refused_as) == 0
    finally:
        link.close()
        emu.stop()
