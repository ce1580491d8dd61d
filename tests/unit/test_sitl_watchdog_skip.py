"""The ``sitl://`` link's watchdog steps only the vehicles something was assigned to, while no deadline or timer
is due (``SitlLink._before_substep``). Flown against a world that reports no assignments (``fast=False``: the
link then steps every vehicle before every substep, as it always did), the same commands, holds, expiring
deadlines, land-after-hold, landings and an emergency stop give the same vehicles to the last bit, in both
control modes, and the same telemetry."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from groundstation.core.frames import FrameParams
from groundstation.drivers.base import LinkContext, VehicleLimits, VelocityCommand
from groundstation.drivers.sitl import SitlLink, SitlLinkOptions, SitlVehicleOptions
from groundstation.sitl.world import SimVehicle, SimWorld


class _Sink:
    def __init__(self) -> None:
        self.got: list[tuple[str, str, Any]] = []

    def odometry(self, agent_id: str, odom: Any) -> None:
        self.got.append(("odom", agent_id, odom))

    def ranges(self, agent_id: str, readings: list[Any]) -> None:
        self.got.append(("ranges", agent_id, readings))

    def status(self, agent_id: str, status: Any) -> None:
        self.got.append(("status", agent_id, status))


def _rig(fast: bool, control: str) -> tuple[SimWorld, SitlLink, _Sink]:
    vehicles = {f"v{i}": SimVehicle(f"v{i}", np.array([2.0 * i, 1.0, 0.0]), response_lag_s=0.2 if i == 2 else 0.0)
                for i in range(5)}
    world = SimWorld(dt_s=0.1, vehicles=vehicles, targets={}, seed=1, substeps=10, fast=fast)
    sink = _Sink()
    link = SitlLink("sitl://test", SitlLinkOptions(control=control),
                    LinkContext(clock=lambda: world.t_s, sink=sink, land_after_s=1.0,
                                resources={"sitl_world": world}))
    native = FrameParams(origin_m=(2.0, 1.0, 0.0), convention="ned")
    for i in range(5):
        link.add_vehicle(f"v{i}", SitlVehicleOptions(native_frame=native if i == 3 else FrameParams()),
                         VehicleLimits())
    link.open(1.0)
    for v in link.vehicles.values():
        v.connect(1.0)
        v.arm(1.0)
        v.takeoff(1.5, 1.0)
    return world, link, sink


def _state(world: SimWorld) -> list[Any]:
    return [(k, v.position_m.tobytes(), v.velocity_mps.tobytes(), float(v.yaw_rad).hex(), v.flying, v.landing,
             v.commanded_mps.tobytes(), v.commanded_yaw_rad) for k, v in world.vehicles.items()]


@pytest.mark.parametrize("control", ["velocity", "body_rate"])
def test_stepping_only_the_changed_vehicles_is_stepping_them_all(control: str) -> None:
    rigs = [_rig(True, control), _rig(False, control)]
    assert rigs[0][0].tracks_assignments and not rigs[1][0].tracks_assignments
    for k in range(90):
        for world, link, _sink in rigs:
            vs = list(link.vehicles.values())
            t = world.t_s
            for i, v in enumerate(vs):
                if i == 0 and k < 40:  # commanded every tick
                    v.command(VelocityCommand(0.5, -0.2 * math.sin(0.1 * k), 0.0, 0.3, t + 0.5))
                elif i == 1 and k % 7 == 0 and k < 30:  # short deadlines that pass mid-tick, then nothing
                    v.command(VelocityCommand(-0.4, 0.3, 0.1, None, t + 0.035))
                elif i == 2 and k in (3, 9, 20):  # lagged; held between, then left to land after its hold
                    v.command(VelocityCommand(0.8, 0.0, 0.0, 1.0, t + 0.3))
                elif i == 2 and k == 12:
                    v.hold()
                elif i == 3 and k < 50:  # a NED vehicle, until it is landed
                    v.command(VelocityCommand(0.2, 0.2, 0.0, 0.0, t + 0.25))
                elif i == 3 and k == 50:
                    v.land()
                elif i == 4 and k == 25:
                    v.emergency_stop()
            for _ in range(10):
                world.substep()
            world.notify_tick()
        assert _state(rigs[0][0]) == _state(rigs[1][0]), f"tick {k}"
    fast, ref = rigs[0][2].got, rigs[1][2].got
    assert [(kind, a, repr(m)) for kind, a, m in fast] == [(kind, a, repr(m)) for kind, a, m in ref]
    w = rigs[0][0].vehicles
    assert not w["v1"].flying and not w["v3"].flying and not w["v4"].flying, "the scenario lands too little"
