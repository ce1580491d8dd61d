"""How the driver host hands commands to its vehicles: a command once (the host's tick does not hand the same
command again: a vehicle flies it until its deadline), a new one at once; a command batch's items each as a
single command would be, one failing item leaving the others flown. Real SITL vehicles behind a real host on a
loopback Zenoh session; the batch comes over the wire from another session."""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np
import pytest

from groundstation.bus import Bus, loopback_pair
from groundstation.core.failsafe import Action, Command
from groundstation.drivers.fleet import Fleet, fly_now, sitl_fleet
from groundstation.sitl.world import SimVehicle, SimWorld
from integration.stack_helpers import wait_until


def _world(n: int) -> SimWorld:
    return SimWorld(0.1, {f"a{i}": SimVehicle(f"a{i}", np.array([2.0 * i, 0.0, 0.0])) for i in range(1, n + 1)},
                    {}, seed=0)


def _count_commands(fleet: Fleet, aid: str) -> list[Any]:
    """Every velocity the real vehicle's ``command`` is called with (it still flies them)."""
    veh = next(s.vehicle for s in fleet.host._slots.values() if s.vehicle.agent_id == aid)
    calls: list[Any] = []
    inner = veh.command

    def command(cmd: Any) -> None:
        calls.append(cmd)
        inner(cmd)

    veh.command = command  # type: ignore[method-assign]
    return calls


def test_a_command_is_handed_to_the_vehicle_once_and_a_new_one_at_once() -> None:
    listen, _ = loopback_pair()
    world = _world(1)
    with Bus(listen, name="host") as bus:
        fleet = sitl_fleet(bus, world, land_after_s=3.0)
        fly_now(fleet, 1.0)
        host = fleet.host
        calls = _count_commands(fleet, "a1")
        first = Command("velocity", 1.0, 0.5, 0.0, None, ttl_s=1.0, received_s=world.t_s)
        host.gate("a1").receive(first)
        for _ in range(3):
            host.tick()
        assert len(calls) == 1
        np.testing.assert_allclose(world.vehicles["a1"].commanded_mps, [1.0, 0.5, 0.0])
        second = Command("velocity", -0.5, 0.0, 0.0, None, ttl_s=1.0, received_s=world.t_s)
        host.gate("a1").receive(second)
        host.tick()
        assert len(calls) == 2 and calls[1].vx_mps == -0.5
        np.testing.assert_allclose(world.vehicles["a1"].commanded_mps, [-0.5, 0.0, 0.0])
        for _ in range(11):  # past its deadline: the host holds the vehicle
            world.advance()
        host.tick()
        assert host.last_action("a1") is Action.HOLD
        np.testing.assert_allclose(world.vehicles["a1"].commanded_mps, [0.0, 0.0, 0.0])
        third = Command("velocity", 0.3, 0.0, 0.0, None, ttl_s=1.0, received_s=world.t_s)
        host.gate("a1").receive(third)  # after a hold, a command is handed over again
        host.tick()
        host.tick()
        assert len(calls) == 3
        np.testing.assert_allclose(world.vehicles["a1"].commanded_mps, [0.3, 0.0, 0.0])
        host.shutdown("test over")
        fleet.close()


def _batch(host_id: str, cmds: dict[str, float], seq0: int) -> bytes:
    items = [{"key": f"agent/{aid}/cmd", "msg": {"v": 1, "t": 1.0, "seq": seq0 + i, "mode": "velocity", "vx": vx,
                                               "vy": 0.0, "vz": 0.0, "yaw": None, "ttl_s": 5.0}}
             for i, (aid, vx) in enumerate(cmds.items())]
    return json.dumps({"v": 1, "t": 1.0, "seq": seq0, "items": items}).encode()


def test_a_command_batch_item_whose_handling_fails_leaves_the_others_flown(caplog: pytest.LogCaptureFixture
                                                                            ) -> None:
    listen, connect = loopback_pair()
    world = _world(3)
    with Bus(listen, name="host") as bus, Bus(connect, name="svc") as svc:
        fleet = sitl_fleet(bus, world, land_after_s=30.0)
        host = fleet.host
        host.batch_telemetry = True  # (as zenoh.batch makes it: it takes command batches on its batch key)
        fly_now(fleet, 1.0)
        taken: list[str] = []
        host.on_command = lambda aid, cmd: taken.append(aid)
        gate = host.gate("a2")

        def broken(cmd: Command) -> None:
            raise RuntimeError("a bug in a2's gate")

        gate.receive = broken  # type: ignore[method-assign]
        time.sleep(0.3)  # (the subscription reaches the other session)
        svc.put_raw(svc.keys.batch_cmd(host.host_id), _batch(host.host_id, {"a1": 0.4, "a2": 0.5, "a3": 0.6}, 0))
        assert wait_until(lambda: len(taken) == 2, 5.0), taken
        assert taken == ["a1", "a3"]
        np.testing.assert_allclose(world.vehicles["a1"].commanded_mps, [0.4, 0.0, 0.0])
        np.testing.assert_allclose(world.vehicles["a3"].commanded_mps, [0.6, 0.0, 0.0])
        np.testing.assert_allclose(world.vehicles["a2"].commanded_mps, [0.0, 0.0, 0.0])
        assert "a2: handling its command (in a batch) failed" in caplog.text
        assert bus.stats.handler_errors == 0  # (caught per item, not by the bus for the whole batch)
        host.shutdown("test over")
        fleet.close()
