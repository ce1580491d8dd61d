"""The Tello driver's position sources against the emulator on loopback: EDU mission pads (absolute fixes from
the state string's ``mid x y z mpry``) and an external pose on the bus (``<prefix>/mocap/<agent>/odom``).

Each test gives the agent a deliberately wrong frame (its take-off pose guessed 0.3 m and 0.2-0.3 rad off, as a
hand-measured config would be): dead reckoning inherits that error; an absolute source removes it, in position
and in heading (so a world-frame command is flown in the right direction).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from contract.factories_tello import process_ports

from groundstation.bus import Bus, loopback_pair
from groundstation.core.frames import FrameParams, VehicleFrame
from groundstation.drivers.base import DriverError, LinkContext, Odometry, VehicleLimits, VelocityCommand
from groundstation.drivers.tello import TelloLink, TelloLinkOptions, TelloVehicle, external_pose_key
from groundstation.sitl.tello_emulator import TelloEmulator, TelloEmulatorOptions, free_udp_port
from groundstation.sitl.world import SimVehicle
from groundstation.wire.tello import PadPose

LIMITS = VehicleLimits(max_axis_speed_mps=1.0, max_horizontal_speed_mps=1.2, max_vertical_speed_mps=0.5)
TRUE_YAW = math.pi / 2  # the drone faces world north


class Sink:
    def __init__(self) -> None:
        self.odom: list[Odometry] = []

    def odometry(self, agent_id: str, odom: Odometry) -> None:
        self.odom.append(odom)

    def ranges(self, agent_id: str, readings: list) -> None:
        pass

    def status(self, agent_id: str, status: object) -> None:
        pass


def _rig(frame: VehicleFrame, pads: tuple[PadPose, ...] = (), source: str = "dead_reckoning",
         bus: Bus | None = None) -> tuple[TelloEmulator, TelloLink, TelloVehicle, Sink]:
    local, state = process_ports()
    port = free_udp_port("127.0.0.2")
    emu = TelloEmulator({"d0": ("127.0.0.2", SimVehicle("d0", np.array([0.0, 0.0, 0.0]), yaw_rad=TRUE_YAW))},
                        TelloEmulatorOptions(command_port=port, state_port=state, takeoff_s=0.5,
                                             takeoff_height_m=0.8, mission_pads=pads))
    emu.start()
    sink = Sink()
    res: dict = {"frames": {"a1": frame}}
    if bus is not None:
        res["bus"] = bus
    link = TelloLink("tello://127.0.0.2",
                     TelloLinkOptions(command_port=port, local_command_port=local, state_port=state,
                                      mission_pads=pads, position_source=source, wifi_poll_s=0),
                     LinkContext(clock=time.monotonic, sink=sink, land_after_s=2.0, resources=res))
    v = link.add_vehicle("a1", {"ip": "127.0.0.2"}, LIMITS)
    assert isinstance(v, TelloVehicle)
    return emu, link, v, sink


WRONG_FRAME = VehicleFrame(FrameParams(origin_m=(0.3, -0.2, 0.0), yaw_rad=TRUE_YAW + 0.25))


def _fly_world(v: TelloVehicle, frame: VehicleFrame, vel: tuple[float, float, float], seconds: float) -> None:
    """Fly a world-frame velocity for ``seconds``, mapped to native by the agent's frame as the host does."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        n = frame.velocity_to_vehicle(vel)
        v.command(VelocityCommand(n[0], n[1], n[2], None, time.monotonic() + 0.3))
        time.sleep(0.05)


def _world(frame: VehicleFrame, od: Odometry) -> tuple[float, float, float, float]:
    x, y, z = frame.position_to_world(od.position_m)
    return x, y, z, frame.yaw_to_world(od.yaw_rad)


def test_mission_pads_give_absolute_fixes_and_fix_the_heading() -> None:
    pads = (PadPose(1, (0.0, 0.0, 0.0), 0.0), PadPose(2, (1.2, 0.0, 0.0), math.pi / 2))  # pad 2 turned 90 deg
    emu, link, v, sink = _rig(WRONG_FRAME, pads, "mission_pad")
    try:
        link.open(2.0)
        v.connect(3.0)
        assert emu.drones["d0"].received[:3] == ["command", "mon", "mdirection 0"]
        v.takeoff(0.8, 6.0)
        time.sleep(0.3)
        od = sink.odom[-1]
        assert od.position_source == "mission_pad" and od.position_sigma_m == pytest.approx(0.05)
        x, y, z, yaw = _world(WRONG_FRAME, od)
        assert math.hypot(x, y) < 0.03 and z == pytest.approx(0.8, abs=0.03)  # the frame alone said (0.3, -0.2)
        assert abs(math.remainder(yaw - TRUE_YAW, math.tau)) < math.radians(1.5)
        # world +x at 0.6 m/s: it leaves pad 1 (dead reckoning between pads) and reaches pad 2
        _fly_world(v, WRONG_FRAME, (0.6, 0.0, 0.0), 1.0)
        assert sink.odom[-1].position_source == "dead_reckoning", sink.odom[-1]
        _fly_world(v, WRONG_FRAME, (0.6, 0.0, 0.0), 1.0)
        v.hold()
        time.sleep(0.4)
        tx, ty, _, tyaw = emu.truth("d0")
        assert tx == pytest.approx(1.2, abs=0.25) and abs(ty) < 0.06, (tx, ty)  # flown along world x: heading fixed
        od = sink.odom[-1]
        assert od.position_source == "mission_pad", od
        x, y, z, yaw = _world(WRONG_FRAME, od)
        assert math.hypot(x - tx, y - ty) < 0.03 and abs(math.remainder(yaw - tyaw, math.tau)) < math.radians(1.5)
        assert v.pad_fixes > 10
    finally:
        link.close()
        emu.close()


def test_mission_pad_source_needs_pads_and_the_agents_frame() -> None:
    with pytest.raises(ValueError, match="position_source must be one of"):
        TelloLinkOptions(position_source="gps")
    with pytest.raises(ValueError, match="pad_id must be a mission pad number"):
        PadPose(9)
    with pytest.raises(ValueError, match="a pad id twice"):
        TelloLinkOptions(mission_pads=(PadPose(1), PadPose(1)))
    link = TelloLink("tello://127.0.0.2", TelloLinkOptions(), LinkContext(clock=time.monotonic, sink=Sink()))
    with pytest.raises(DriverError, match="no mission_pads"):
        link.add_vehicle("a1", {"position_source": "mission_pad"}, LIMITS)
    link2 = TelloLink("tello://127.0.0.2", TelloLinkOptions(mission_pads=(PadPose(1),)),
                      LinkContext(clock=time.monotonic, sink=Sink()))
    link2.add_vehicle("a1", {"position_source": "mission_pad"}, LIMITS)
    with pytest.raises(DriverError, match=r"'a1'.*needs its agent's frame"):
        link2.open(1.0)  # nothing is sent: it fails before any socket


@pytest.fixture
def two_buses() -> Iterator[tuple[Bus, Bus]]:
    listen, connect = loopback_pair()
    # the connecting side listens nowhere (loopback_pair leaves it the default 7447, which may be taken)
    a, b = Bus(listen, name="drivers").open(), Bus(dataclasses.replace(connect, listen=()), name="mocap").open()
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def test_an_external_pose_on_the_bus_is_the_odometry_and_fixes_the_heading(two_buses: tuple[Bus, Bus]) -> None:
    drv_bus, mocap = two_buses
    emu, link, v, sink = _rig(WRONG_FRAME, source="external", bus=drv_bus)
    stop = threading.Event()
    key = external_pose_key(mocap.keys.prefix, "a1")
    assert key == "gs/mocap/a1/odom"

    def bridge() -> None:  # a motion-capture bridge: the truth at 50 Hz, world frame, the odom schema
        seq = 0
        while not stop.wait(0.02):
            x, y, z, yaw = emu.truth("d0")
            mocap.publish("odom", key, {"v": 1, "t": time.monotonic(), "seq": seq, "x": x, "y": y, "z": z,
                                        "yaw": yaw, "vx": 0.0, "vy": 0.0, "vz": 0.0, "pos_sigma_m": 0.002})
            seq += 1

    th = threading.Thread(target=bridge, daemon=True)
    try:
        link.open(2.0)
        th.start()
        v.connect(3.0)
        v.takeoff(0.8, 6.0)
        _fly_world(v, WRONG_FRAME, (0.4, 0.0, 0.0), 1.5)
        v.hold()
        time.sleep(0.3)
        tx, ty, _, tyaw = emu.truth("d0")
        assert tx == pytest.approx(0.6, abs=0.2) and abs(ty) < 0.06, (tx, ty)  # dead reckoning: 0.15 across
        mine = [o for o in sink.odom if o.t_s > time.monotonic() - 0.5 and o.position_source == "mocap"]
        assert len(mine) >= 15 and sink.odom[-1].position_source == "mocap"  # at the bridge's 50 Hz
        x, y, _, yaw = _world(WRONG_FRAME, mine[-1])
        assert math.hypot(x - tx, y - ty) < 0.03 and abs(math.remainder(yaw - tyaw, math.tau)) < 0.02
        assert mine[-1].position_sigma_m == pytest.approx(0.002)
        stop.set()  # the bridge dies: dead reckoning from its last pose, after external_timeout_s
        th.join()
        deadline = time.monotonic() + 2.0
        while sink.odom[-1].position_source != "dead_reckoning" and time.monotonic() < deadline:
            time.sleep(0.05)
        od = sink.odom[-1]
        assert od.position_source == "dead_reckoning"
        assert od.t_s - mine[-1].t_s >= 0.3  # only once the last pose is external_timeout_s old
        x, y, _, _ = _world(WRONG_FRAME, od)
        assert math.hypot(x - tx, y - ty) < 0.05
    finally:
        stop.set()
        link.close()
        emu.close()
