"""Pre-flight and take-off of Tellos through the driver host (a real Zenoh session on loopback) against the
emulator: a drone that fails a step is reported by name and kept on the ground while the others go on (the
``flight.on_failure = "continue"`` path of ``groundstation fly``; ``"abort"``, the default, lands all); the
Wi-Fi SNR, battery, temperature and link health on ``status``."""

from __future__ import annotations

import time

import numpy as np
from contract.factories_tello import process_ports

from groundstation.bus import Bus, loopback_pair
from groundstation.core.frames import FrameParams, VehicleFrame
from groundstation.drivers.base import LandedState, LinkContext, VehicleLimits
from groundstation.drivers.host import DriverHost
from groundstation.drivers.tello import TelloLink, TelloLinkOptions
from groundstation.sitl.tello_emulator import TelloEmulator, TelloEmulatorOptions, free_udp_port
from groundstation.sitl.world import SimVehicle

LIMITS = VehicleLimits(max_axis_speed_mps=1.0, max_horizontal_speed_mps=1.2, max_vertical_speed_mps=0.5)


def test_a_drone_failing_a_step_is_named_and_kept_on_the_ground_while_the_others_fly() -> None:
    local, state = process_ports()
    port = free_udp_port("127.0.0.2")
    names = ("ok1", "flat", "stuck")
    emu = TelloEmulator({n: (f"127.0.0.{i + 2}", SimVehicle(n, np.array([2.0 * i, 0.0, 0.0])))
                         for i, n in enumerate(names)},
                        TelloEmulatorOptions(command_port=port, state_port=state, takeoff_s=0.5, takeoff_height_m=0.8))
    emu.start()
    emu.drones["flat"].battery_pct = 15.0
    emu.drones["stuck"].set_faults(grounded_takeoff=True)
    emu.drones["ok1"].wifi_snr = 42.0
    listen, _ = loopback_pair()
    with Bus(listen, name="host") as bus:
        host = DriverHost(bus, clock=time.monotonic, land_after_s=3.0)
        link = TelloLink("tello://127.0.0.2", TelloLinkOptions(command_port=port, local_command_port=local,
                                                               state_port=state, wifi_poll_s=1.0),
                         LinkContext(clock=time.monotonic, sink=host, land_after_s=3.0))
        for i, n in enumerate(names):
            host.add(link.add_vehicle(n, {"ip": f"127.0.0.{i + 2}"}, LIMITS), VehicleFrame(FrameParams()))
        try:
            link.open(2.0)
            host.start()
            assert all(r.ok for r in host.connect_all(3.0).values())
            pre = host.preflight_all(3.0)
            assert pre["ok1"].ok and pre["stuck"].ok
            assert not pre["flat"].ok and pre["flat"].detail == "battery: 15 % (min 20 %)", pre["flat"]
            checks = {c.name: c for c in link.vehicles["ok1"].preflight(2.0)}
            assert list(checks) == ["command", "sdk", "state", "battery", "temperature", "wifi"]
            assert checks["sdk"].detail == "SDK 20" and checks["wifi"].detail == "SNR 42.0"
            alive = [a for a in names if pre[a].ok]
            took = host.takeoff_all(1.0, 6.0, alive)
            assert took["ok1"].ok, took["ok1"]
            assert not took["stuck"].ok and "'stuck'" in took["stuck"].detail
            assert "answered ok but it is not airborne" in took["stuck"].detail
            assert "h 0.00 m, tof 0.10 m" in took["stuck"].detail
            assert emu.truth("ok1")[2] > 0.7 and emu.truth("flat")[2] == 0.0 and emu.truth("stuck")[2] == 0.0
            assert "takeoff" not in emu.drones["flat"].received  # kept on the ground: never told to take off
            host.land_all("test", 8.0, ["stuck"])
            assert link.vehicles["stuck"].status().landed_state is LandedState.ON_GROUND
            time.sleep(1.2)  # the poll thread reads wifi? once a second (wifi_poll_s)
            emu.drones["ok1"].wifi_snr = 17.0
            deadline = time.monotonic() + 3.0
            while "wifi SNR 17" not in link.vehicles["ok1"].status().detail and time.monotonic() < deadline:
                time.sleep(0.1)
            st = link.vehicles["ok1"].status()
            assert "wifi SNR 17" in st.detail and "85~88 C" in st.detail and st.battery_pct is not None
            assert st.link_ok and "rc sent" in st.detail
            res = host.land_all("test", 8.0, ["ok1"])
            assert res["ok1"].ok
        finally:
            host.close()
            link.close()
            emu.close()
