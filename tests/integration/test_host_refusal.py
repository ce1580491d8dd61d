"""A velocity the driver refuses is followed by a hold: the previous velocity never stands."""

from __future__ import annotations

import math

import numpy as np
from groundstation.drivers.host import DriverHost
from groundstation.drivers.sitl import SitlDriver
from groundstation.sitl.world import SimVehicle, SimWorld

from groundstation.bus import Bus, loopback_pair
from groundstation.core.failsafe import Command


def test_refused_velocity_is_followed_by_hold() -> None:
    listen, _ = loopback_pair()
    world = SimWorld(0.1, {"a1": SimVehicle("a1", np.array([0.0, 0.0, 0.0]))}, {}, seed=0)
    with Bus(listen, name="host") as bus:
        host = DriverHost(bus, [SitlDriver("a1", world)], clock=lambda: world.t_s, land_after_s=3.0)
        host.start()
        host.takeoff_all(1.0)
        good = Command("velocity", 1.0, 0.5, 0.0, None, ttl_s=1.0, received_s=world.t_s)
        host.gate("a1").receive(good)
        host.apply()
        np.testing.assert_allclose(world.vehicles["a1"].commanded_mps, [1.0, 0.5, 0.0])
        bad = Command("velocity", math.nan, 0.0, 0.0, None, ttl_s=1.0, received_s=world.t_s)
        host.gate("a1").receive(bad)
        host.apply()
        np.testing.assert_allclose(world.vehicles["a1"].commanded_mps, [0.0, 0.0, 0.0])
        host.shutdown("test over")
        host.close()
