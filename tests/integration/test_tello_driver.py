"""The Tello driver (``drivers/tello.py``, djitellopy inside) against the Tello emulator on loopback only."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from contract.factories_tello import process_ports

from groundstation.drivers.base import DriverError, LandedState, LinkContext, VehicleLimits, VelocityCommand
from groundstation.drivers.registry import link_class
from groundstation.drivers.tello import TelloLink, TelloLinkOptions, TelloVehicle
from groundstation.sitl.tello_emulator import TelloEmulator, TelloEmulatorOptions, free_udp_port
from groundstation.sitl.world import SimVehicle

LIMITS = VehicleLimits(max_axis_speed_mps=1.0, max_horizontal_speed_mps=1.2, max_vertical_speed_mps=0.5)


class Sink:
    def __init__(self) -> None:
        self.odom: dict[str, list] = {}
        self.rng: dict[str, list] = {}

    def odometry(self, agent_id: str, odom: object) -> None:
        self.odom.setdefault(agent_id, []).append(odom)

    def ranges(self, agent_id: str, readings: list) -> None:
        self.rng.setdefault(agent_id, []).extend(readings)

    def status(self, agent_id: str, status: object) -> None:
        pass


Rig = tuple[TelloEmulator, TelloLink, list[TelloVehicle], Sink]


def rig(n: int, extra_ips: tuple[str, ...] = (), **emu: object) -> Rig:
    local, state = process_ports()
    port = free_udp_port("127.0.0.2")
    drones = {f"d{i}": (f"127.0.0.{i + 2}", SimVehicle(f"d{i}", np.array([2.0 * i, 0.0, 0.0]), yaw_rad=0.3 * i))
              for i in range(n)}
    e = TelloEmulator(drones, TelloEmulatorOptions(command_port=port, state_port=state, takeoff_s=0.5,
                                                   takeoff_height_m=1.0, **emu))  # type: ignore[arg-type]
    e.start()
    sink = Sink()
    link = TelloLink("tello://127.0.0.2", TelloLinkOptions(command_port=port, local_command_port=local,
                                                           state_port=state),
                     LinkContext(clock=time.monotonic, sink=sink, land_after_s=2.0))
    vs = [link.add_vehicle(name, {"ip": ip}, LIMITS) for name, (ip, _) in drones.items()]
    vs += [link.add_vehicle(f"ghost{i}", {"ip": ip}, LIMITS) for i, ip in enumerate(extra_ips)]
    return e, link, vs, sink  # type: ignore[return-value]


@pytest.fixture
def four() -> Iterator[Rig]:
    r = rig(4)
    try:
        yield r
    finally:
        r[1].close()
        r[0].close()


def test_the_scheme_is_registered() -> None:
    assert link_class("tello://192.168.10.1") is TelloLink  # looked up only: nothing is sent anywhere
    with pytest.raises(ValueError, match="rc_rate_hz"):
        TelloLinkOptions(rc_rate_hz=5.0)
    with pytest.raises(ValueError, match="position_source must be one of"):
        TelloLinkOptions(position_source="gnss")


def test_four_drones_in_one_process_connect_take_off_fly_and_land(four: Rig) -> None:
    emu, link, vs, sink = four
    link.open(2.0)
    for v in vs:
        v.connect(3.0)
    assert all(v.preflight(3.0)[0].ok for v in vs)
    t0 = time.monotonic()
    ths = [threading.Thread(target=v.takeoff, args=(1.2, 8.0)) for v in vs]
    for th in ths:
        th.start()
    for th in ths:
        th.join()
    assert time.monotonic() - t0 < 4.0, "take-offs ran one after another"
    assert all(v.status().landed_state is LandedState.IN_AIR for v in vs)
    starts = {n: emu.truth(n) for n in emu.drones}
    # each flies +x of its own take-off frame (its heading at connect) at 0.4 m/s
    rc0 = [v.rc_sent for v in vs]
    t_end = time.monotonic() + 1.5
    while time.monotonic() < t_end:
        for v in vs:
            v.command(VelocityCommand(0.4, 0.0, 0.0, None, time.monotonic() + 0.3))
        time.sleep(0.1)
    rate = [(v.rc_sent - r) / 1.5 for v, r in zip(vs, rc0, strict=True)]
    assert all(r >= 20.0 for r in rate), rate  # the 20 Hz stream plus one at each command call
    for i, name in enumerate(emu.drones):
        x0, y0, _, _ = starts[name]
        x, y, _, _ = emu.truth(name)
        heading = 0.3 * i
        along = (x - x0) * math.cos(heading) + (y - y0) * math.sin(heading)
        across = -(x - x0) * math.sin(heading) + (y - y0) * math.cos(heading)
        assert 0.4 <= along <= 0.75 and abs(across) < 0.05, (name, along, across)
        od = sink.odom[vs[i].agent_id][-1]
        assert od.position_source == "dead_reckoning"
        assert od.position_m[0] == pytest.approx(along, abs=0.1) and abs(od.position_m[1]) < 0.1
    for v in vs:
        v.land()
    assert all(v.status().landed_state in (LandedState.LANDING, LandedState.ON_GROUND) for v in vs)
    time.sleep(3.0)
    assert all(v.status().landed_state is LandedState.ON_GROUND for v in vs)
    assert all(not d.flying for d in emu.drones.values())


def test_a_command_past_its_deadline_stops_the_drone_within_one_rc_period() -> None:
    emu, link, vs, _ = rig(1)
    try:
        v = vs[0]
        link.open(2.0)
        v.connect(3.0)
        v.takeoff(1.0, 6.0)
        deadline = time.monotonic() + 0.6
        v.command(VelocityCommand(0.5, 0.0, 0.0, None, deadline))
        d = emu.drones["d0"]
        while time.monotonic() < deadline + 0.2:
            time.sleep(0.002)
            if d.received and d.received[-1] == "rc 0 0 0 0" and time.monotonic() >= deadline:
                break
        stopped_after = time.monotonic() - deadline
        assert d.received[-1] == "rc 0 0 0 0" and stopped_after <= 0.05, stopped_after
        time.sleep(2.3)  # land_after_s = 2 s after the deadline: the watchdog lands it
        assert "land" in d.received and v.status().landed_state in (LandedState.LANDING, LandedState.ON_GROUND)
    finally:
        link.close()
        emu.close()


def test_a_drone_that_never_answers_fails_by_name_while_the_others_fly() -> None:
    emu, link, vs, _ = rig(1, extra_ips=("127.0.0.77",))
    try:
        good, ghost = vs
        link.open(2.0)
        good.connect(3.0)
        t0 = time.monotonic()
        with pytest.raises(DriverError, match=r"Tello 'ghost0' \(127\.0\.0\.77\).*'command'"):
            ghost.connect(1.0)
        assert time.monotonic() - t0 < 2.0
        good.takeoff(1.0, 6.0)
        assert good.status().landed_state is LandedState.IN_AIR
        with pytest.raises(DriverError, match="not connected"):
            ghost.command(VelocityCommand(0.1, 0, 0, None, time.monotonic() + 1))
    finally:
        link.close()
        emu.close()


def test_packet_loss_and_a_drone_gone_silent_show_in_status() -> None:
    emu, link, vs, _ = rig(1)
    try:
        v = vs[0]
        link.open(2.0)
        v.connect(3.0)
        emu.drones["d0"].set_faults(loss=0.3)
        time.sleep(0.5)
        assert v.status().link_ok  # 30 % loss: state still arrives often enough
        emu.drones["d0"].set_faults(loss=0.0, silent=True)
        time.sleep(0.8)
        st = v.status()
        assert not st.link_ok and "no state" in st.detail
    finally:
        link.close()
        emu.close()
