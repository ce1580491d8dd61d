"""A driver host's own failsafes over real Zenoh on loopback: low battery lands that vehicle only."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from groundstation.bus import Bus, loopback_pair
from groundstation.core.failsafe import Command
from groundstation.core.target import TargetParams
from groundstation.drivers.fleet import fly_now, sitl_fleet
from groundstation.sitl.world import SimVehicle, SimWorld
from integration.stack_helpers import wait_until


def test_low_battery_lands_that_vehicle_and_says_so() -> None:
    listen, connect = loopback_pair()
    world = SimWorld(0.1, {a: SimVehicle(a, np.array([2.0 * i, 0.0, 0.0])) for i, a in enumerate(("v1", "v2"))},
                     {"target": TargetParams(jumps_enabled=False)}, seed=0)
    events: list[dict[str, Any]] = []
    lock = threading.Lock()
    with Bus(listen, name="host") as bus, Bus(connect, name="observer") as obs:
        obs.subscribe(obs.keys.event(), lambda kind, ids, msg: (lock.acquire(), events.append(msg), lock.release()))
        fleet = sitl_fleet(bus, world, land_after_s=3.0)
        host = fleet.host
        host.land_below_battery_pct = 15.0
        fly_now(fleet, 1.0)
        assert obs.wait_for_presence(obs.keys.alive_agent("v1"), 10.0)
        for _ in range(5):
            for a in ("v1", "v2"):
                host.gate(a).receive(Command("hold", 0.0, 0.0, 0.0, None, ttl_s=1.0, received_s=world.t_s))
            host.tick(world.t_s)
            world.advance()
        world.vehicles["v1"].battery_pct = 12.0
        for _ in range(10):  # 1 s: two status periods
            for a in ("v1", "v2"):
                host.gate(a).receive(Command("hold", 0.0, 0.0, 0.0, None, ttl_s=1.0, received_s=world.t_s))
            host.tick(world.t_s)
            world.advance()
        assert host.gate("v1").landed and not host.gate("v2").landed
        assert wait_until(lambda: any(e.get("code") == "failsafe_low_battery" for e in list(events)), 5.0)
        ev = next(e for e in events if e.get("code") == "failsafe_low_battery")
        assert ev["agent"] == "v1" and "12 %" in ev["text"]
        host.shutdown("test over")
        fleet.close()
