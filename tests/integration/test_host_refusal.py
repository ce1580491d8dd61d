"""A velocity the driver refuses is followed by a hold: the previous velocity never stands."""

from __future__ import annotations

import math

import numpy as np

from groundstation.bus import Bus, loopback_pair
from groundstation.core.failsafe import Command
from groundstation.drivers.fleet import fly_now, sitl_fleet
from groundstation.sitl.world import SimVehicle, SimWorld


def test_refused_velocity_is_followed_by_hold() -> None:
    listen, _ = loopback_pair()
    world = SimWorld(0.1, {"a1": SimVehicle("a1", np.array([0.0, 0.0, 0.0]))}, {}, seed=0)
    with Bus(listen, name="host") as bus:
        fleet = sitl_fleet(bus, world, land_after_s=3.0)
        fly_now(fleet, 1.0)
        host = fleet.host
        good = Command("velocity", 1.0, 0.5, 0.0, None, ttl_s=1.0, received_s=world.t_s)
        host.gate("a1").receive(good)
        host.tick()
        np.testing.assert_allclose(world.vehicles["a1"].commanded_mps, [1.0, 0.5, 0.0])
        bad = Command("velocity", math.nan, 0.0, 0.0, None, ttl_s=1.0, received_s=world.t_s)
        host.gate("a1").receive(bad)
        host.tick()
        np.testing.assert_allclose(world.vehicles["a1"].commanded_mps, [0.0, 0.0, 0.0])
        host.shutdown("test over")
        fleet.close()
