"""The other MAVLink link forms (``drivers/mavlink_transport.py``): udpout, tcp and serial, against the emulator.

Loopback only: ``mavlink+udpout://`` sends to an emulated vehicle's UDP port first; ``mavlink+tcp://``
connects to an emulated ArduCopter's TCP server (as ArduPilot SITL's 5760); ``mavlink+serial://`` opens
the slave of a pseudo-terminal whose master is relayed to an emulated vehicle's UDP port (a telemetry
radio's serial line, byte stream and all). Each is flown through pymavlink's mavutil connection classes.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("pymavlink")

from groundstation.core.frames import FrameParams
from groundstation.drivers.ardupilot import ArduPilotVehicle
from groundstation.drivers.ardupilot_params import RECOMMENDED
from groundstation.drivers.base import DriverError, LandedState, LinkContext, VehicleLimits
from groundstation.drivers.mavlink import MavlinkLink, MavlinkVehicle, MavlinkVehicleOptions
from groundstation.drivers.mavlink_transport import Endpoint, parse_uri
from groundstation.drivers.registry import make_link
from groundstation.sitl.mavlink_emulator import EmulatedVehicle, MavlinkEmulator
from groundstation.sitl.world import SimVehicle, SimWorld

from .test_mavlink_driver import Sink, fly, free_udp_port, wait

HOME = FrameParams(origin_m=(0.0, 0.0, 0.0), convention="ned")


def world() -> SimWorld:
    return SimWorld(dt_s=0.1, vehicles={"v0": SimVehicle("v0", np.zeros(3))}, targets={}, seed=0)


def link_for(uri: str) -> tuple[MavlinkLink, MavlinkVehicle]:
    ctx = LinkContext(clock=time.monotonic, sink=Sink(time.monotonic), land_after_s=1.0)
    link = make_link(uri, {}, ctx)
    assert isinstance(link, MavlinkLink)
    return link, link.add_vehicle("a0", MavlinkVehicleOptions(system_id=1), VehicleLimits())


def flight(link: MavlinkLink, v: MavlinkVehicle, w: SimWorld) -> None:
    """Connect, take off, fly north, land: the whole path over this link form (until the vehicle is seen landing)."""
    v.connect(5.0)
    assert link.measured_rates_hz["a0"] >= 25.0
    v.arm(5.0)
    v.takeoff(1.0, 10.0)
    y0 = float(w.vehicles["v0"].position_m[1])
    fly(v, (1.0, 0.0, 0.0), 0.6)
    assert float(w.vehicles["v0"].position_m[1]) - y0 == pytest.approx(0.6, abs=0.2)
    v.land()
    assert wait(lambda: v.status().landed_state is LandedState.LANDING, 1.0)  # (landing itself: other tests)


def test_uri_forms_parse_and_bad_ones_show_the_expected_form() -> None:
    assert parse_uri("mavlink+udpout://127.0.0.1:14550") == Endpoint("mavlink+udpout", "127.0.0.1", 14550)
    assert parse_uri("mavlink+tcp://127.0.0.1:5760") == Endpoint("mavlink+tcp", "127.0.0.1", 5760)
    assert parse_uri("mavlink+serial:///dev/ttyUSB0?baud=921600") == Endpoint("mavlink+serial", device="/dev/ttyUSB0",
                                                                              baud=921600)
    assert parse_uri("mavlink+serial:///dev/ttyACM0").baud == 57600
    for bad, shown in [("mavlink+tcp://127.0.0.1", "mavlink+tcp://<host>:<port>"),
                       ("mavlink+udpout://:14550", "mavlink+udpout://<host>:<port>"),
                       ("mavlink+serial://?baud=57600", "mavlink+serial://<device>?baud=<baud>"),
                       ("mavlink+serial:///dev/ttyUSB0?baud=fast", "whole number"),
                       ("mavlink+serial:///dev/ttyUSB0?speed=57600", "unknown parameter 'speed'")]:
        with pytest.raises(DriverError, match=shown.replace("+", r"\+").replace("?", r"\?")):
            parse_uri(bad)


def test_udpout_sends_first_and_flies() -> None:
    w = world()
    emu = MavlinkEmulator(w, [EmulatedVehicle("v0", 1, free_udp_port(), native=HOME)]).start()  # streams to nobody
    link, v = link_for(f"mavlink+udpout://127.0.0.1:{emu.port_of(1)}")
    try:
        link.open(2.0)
        flight(link, v, w)
    finally:
        link.close()
        emu.stop()


def test_tcp_to_an_ardupilot_tcp_server_flies_and_a_closed_port_fails_open() -> None:
    w = world()
    emu = MavlinkEmulator(w, [EmulatedVehicle("v0", 1, free_udp_port(), native=HOME, autopilot="ardupilot",
                                              params=dict(RECOMMENDED), tcp_server=True)]).start()
    link, v = link_for(f"mavlink+tcp://127.0.0.1:{emu.tcp_port_of(1)}")
    try:
        link.open(2.0)
        flight(link, v, w)
        assert isinstance(v, ArduPilotVehicle) and emu.vehicle(1).tcp_conn is not None
    finally:
        link.close()
        emu.stop()
    closed, _ = link_for(f"mavlink+tcp://127.0.0.1:{free_udp_port()}")
    t0 = time.monotonic()
    with pytest.raises(DriverError, match="cannot connect"):
        closed.open(0.5)
    assert time.monotonic() - t0 < 3.0 and not closed.is_open


@contextlib.contextmanager
def pty_radio(vehicle_port_of: int) -> Iterator[tuple[str, socket.socket]]:
    """A serial line: the slave of a pseudo-terminal for the link, its master relayed to a vehicle's UDP port."""
    master, slave = os.openpty()
    path = os.ttyname(slave)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    stop = threading.Event()

    def relay() -> None:
        while not stop.is_set():
            r, _, _ = select.select([master, udp], [], [], 0.05)
            if master in r:
                with contextlib.suppress(OSError):
                    udp.sendto(os.read(master, 4096), ("127.0.0.1", vehicle_port_of))
            if udp in r:
                data, _ = udp.recvfrom(65535)
                with contextlib.suppress(OSError):
                    os.write(master, data)

    th = threading.Thread(target=relay, daemon=True)
    th.start()
    try:
        yield path, udp
    finally:
        stop.set()
        th.join(1.0)
        udp.close()
        os.close(master)
        os.close(slave)


def test_serial_over_a_pseudo_terminal_connects_and_flies() -> None:
    pytest.importorskip("serial")
    w = world()
    radio_port = free_udp_port()
    emu = MavlinkEmulator(w, [EmulatedVehicle("v0", 1, radio_port, native=HOME)]).start()
    try:
        with pty_radio(emu.port_of(1)) as (path, udp):
            with emu.lock:  # the vehicle streams to the radio's relay
                emu.vehicle(1).remote = udp.getsockname()
            link, v = link_for(f"mavlink+serial://{path}?baud=57600")
            try:
                link.open(2.0)
                flight(link, v, w)
            finally:
                link.close()
    finally:
        emu.stop()
    missing, _ = link_for("mavlink+serial:///dev/nonexistent-tty-for-a-test?baud=57600")
    with pytest.raises(DriverError, match="cannot connect"):
        missing.open(0.5)


def test_the_emulator_survives_a_socket_closed_between_its_list_and_select(monkeypatch: pytest.MonkeyPatch
                                                                           ) -> None:
    """The race the reconnect test below met in a loaded CI run: the TCP client closed by another thread after the
    emulator listed its sockets, before its ``select``, which then raises (a closed socket's fd is -1). The
    emulator's thread ended there, so nothing accepted the reconnection. Forced here: one such ``select``."""
    w = world()
    emu = MavlinkEmulator(w, [EmulatedVehicle("v0", 1, free_udp_port(), native=HOME, tcp_server=True)]).start()
    link, v = link_for(f"mavlink+tcp://127.0.0.1:{emu.tcp_port_of(1)}")
    real_select = select.select
    raised = threading.Event()

    def racing_select(r: list, wl: list, x: list, timeout: float | None = None) -> tuple[list, list, list]:
        if threading.current_thread().name == "mavlink-emulator" and not raised.is_set():
            ap = emu.vehicle(1)
            if ap.tcp_conn is not None and ap.tcp_conn in r:
                with emu.lock:
                    ap.tcp_conn.close()
                    ap.tcp_conn = None
                raised.set()
                return real_select(r, wl, x, timeout)  # (raises: the listed socket is closed)
        return real_select(r, wl, x, timeout)

    try:
        link.open(2.0)
        v.connect(5.0)
        t_drop = time.monotonic()
        monkeypatch.setattr(select, "select", racing_select)
        assert wait(raised.is_set, 3.0)
        monkeypatch.setattr(select, "select", real_select)
        ap = emu.vehicle(1)
        assert wait(lambda: ap.tcp_conn is not None, 3.0)  # the emulator is still there and took the new connection
        assert wait(lambda: v._hb_wall_s is not None and v._hb_wall_s > t_drop + 0.1, 3.0)
        v.arm(3.0)
        assert w.vehicles["v0"].armed
    finally:
        link.close()
        emu.stop()


def test_tcp_reconnects_after_the_server_drops_the_connection() -> None:
    w = world()
    emu = MavlinkEmulator(w, [EmulatedVehicle("v0", 1, free_udp_port(), native=HOME, tcp_server=True)]).start()
    link, v = link_for(f"mavlink+tcp://127.0.0.1:{emu.tcp_port_of(1)}")
    try:
        link.open(2.0)
        v.connect(5.0)
        ap = emu.vehicle(1)
        with emu.lock:  # the vehicle's end goes away (a bridge restarting)
            first = ap.tcp_conn
            assert first is not None
            first.close()
            ap.tcp_conn = None
        t_drop = time.monotonic()
        assert wait(lambda: ap.tcp_conn is not None, 3.0)  # the link connected again
        assert wait(lambda: v._hb_wall_s is not None and v._hb_wall_s > t_drop + 0.1, 3.0)
        assert v.status().link_ok
        v.arm(3.0)  # commands reach it over the new connection
        assert w.vehicles["v0"].armed
    finally:
        link.close()
        emu.stop()
