"""The Tello driver's heading loop against the Tello emulator on loopback (real UDP, djitellopy inside).

The service turns a circling agent's yaw set-point at the formation's rate (about 75 deg/s on the default
scenario) in 10 Hz steps; before the feed-forward the driver's P loop (gain 4/s) trailed such a set-point by
rate / gain plus half a step (about 25 deg at 75 deg/s, more than half the camera's +-35 deg field of view).
Here a set-point turning at 75 deg/s (the default scenario's formation) is followed to within a few degrees of the
emulator's true heading (the P loop alone: 17 deg behind at 60 deg/s), and a hold stops the turn where the set-point
was (the feed-forward does not carry it on).
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np
from contract.factories_tello import process_ports

from groundstation.core.frames import wrap_angle
from groundstation.drivers.base import LinkContext, VehicleLimits, VelocityCommand
from groundstation.drivers.tello import TelloLink, TelloLinkOptions
from groundstation.sitl.tello_emulator import TelloEmulator, TelloEmulatorOptions, free_udp_port
from groundstation.sitl.world import SimVehicle

LIMITS = VehicleLimits(max_axis_speed_mps=1.0, max_horizontal_speed_mps=1.2, max_vertical_speed_mps=0.5)
RATE_RAD_S = math.radians(75.0)


class _Sink:
    def odometry(self, agent_id: str, odom: object) -> None:
        pass

    def ranges(self, agent_id: str, readings: list) -> None:
        pass

    def status(self, agent_id: str, status: object) -> None:
        pass


def test_a_turning_yaw_setpoint_is_tracked_and_a_hold_stops_the_turn() -> None:
    local, state = process_ports()
    port = free_udp_port("127.0.0.2")
    emu = TelloEmulator({"d0": ("127.0.0.2", SimVehicle("d0", np.array([0.0, 0.0, 0.0]), yaw_rad=0.0))},
                        TelloEmulatorOptions(command_port=port, state_port=state, takeoff_s=0.5, takeoff_height_m=1.0))
    emu.start()
    link = TelloLink("tello://127.0.0.2", TelloLinkOptions(command_port=port, local_command_port=local,
                                                           state_port=state),
                     LinkContext(clock=time.monotonic, sink=_Sink(), land_after_s=2.0))
    v = link.add_vehicle("d0", {"ip": "127.0.0.2"}, LIMITS)
    try:
        link.open(2.0)
        v.connect(3.0)
        v.takeoff(1.0, 6.0)
        yaw0 = emu.truth("d0")[3]  # the take-off frame's heading (native yaw 0)
        t0 = time.monotonic()
        errs: list[float] = []
        sp = 0.0
        while (now := time.monotonic()) - t0 < 4.0:
            sp = wrap_angle(RATE_RAD_S * (now - t0))
            v.command(VelocityCommand(0.0, 0.0, 0.0, sp, now + 0.25))  # 10 Hz, like the service
            if now - t0 > 2.0:  # settled
                errs.append(math.degrees(wrap_angle(sp - (emu.truth("d0")[3] - yaw0))))
            time.sleep(0.1)
        # measured at the command's instant: the set-point it carries is the newest, so the heading is at most
        # one rc period (50 ms, 3 deg) behind plus the state's and the loop's lags
        assert len(errs) >= 12, errs
        assert abs(statistics.median(errs)) <= 3.0, errs  # measured 0.1 deg at load 13
        assert max(abs(e) for e in errs) <= 8.0, errs  # measured 0.7 deg
        v.hold()
        time.sleep(0.6)
        y1 = emu.truth("d0")[3]
        time.sleep(0.5)
        y2 = emu.truth("d0")[3]
        assert abs(math.degrees(wrap_angle(y2 - y1))) <= 1.0, "still turning after a hold"
        assert abs(math.degrees(wrap_angle(sp - (y2 - yaw0)))) <= 10.0, "the hold did not stop at the set-point"
    finally:
        link.close()
        emu.close()
