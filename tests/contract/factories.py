"""Driver factories for the contract suite (``test_driver_contract.py``; fixtures in ``conftest.py``).

Every driver must pass the same suite. A factory builds ``n`` *unconnected* drivers and a
:class:`Harness` that owns whatever stands in for the vehicles (the SITL world now; later a
Tello or MAVLink protocol emulator on loopback) and can advance it in time.

To add a driver, write ``def my_factory(n: int) -> tuple[list[Driver], Harness]`` (its
harness starting the emulator on ``127.0.0.1`` only, and stopping it in ``close``) and add
it to :data:`DRIVER_FACTORIES`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
from groundstation.drivers.base import Driver
from groundstation.drivers.sitl import SitlDriver
from groundstation.sitl.world import SimVehicle, SimWorld

from groundstation.core.target import TargetParams


class Harness(Protocol):
    """What the suite needs from a driver's test environment."""

    name: str
    target_ids: tuple[str, ...]
    """The targets its range sensors see."""
    step_s: float
    """The time one :meth:`step` advances [s]."""
    pos_tol_m: float
    """How closely odometry and truth (or a commanded displacement) must agree [m]."""
    settle_s: float
    """The longest a take-off or a landing may take [s]."""

    def clock(self) -> float:
        """The vehicles' time [s] (the clock a DriverHost uses for them)."""

    def step(self) -> None:
        """Advance the vehicles by ``step_s`` (simulated time, or real time for an emulator)."""

    def truth_position(self, agent_id: str) -> tuple[float, float, float] | None:
        """Where the vehicle really is [m, world frame], if the harness knows."""

    def truth_range(self, agent_id: str, target_id: str) -> float | None:
        """The true distance from the vehicle to the target [m], if the harness knows."""

    def unreachable_driver(self) -> Driver:
        """A driver for a vehicle that does not exist (``connect`` must fail with DriverError)."""

    def close(self) -> None:
        """Stop whatever the harness started."""


class SitlHarness:
    """The SITL world: vehicles ``v0 .. v{n-1}`` on the ground 3 m apart, one target (no jumps)."""

    def __init__(self, n: int, response_lag_s: float = 0.0, name: str = "sitl") -> None:
        self.name = name
        self.target_ids = ("target",)
        self.world = SimWorld(
            dt_s=0.1,
            vehicles={f"v{i}": SimVehicle(f"v{i}", np.array([3.0 * i, 2.0, 0.0]), response_lag_s=response_lag_s)
                      for i in range(n)},
            targets={"target": TargetParams(initial_m=(1.0, -1.0), jumps_enabled=False)},
            seed=0, substeps=10)
        self.step_s = self.world.dt_s
        self.pos_tol_m = 1e-6 if response_lag_s == 0 else 0.05
        self.settle_s = 10.0

    def clock(self) -> float:
        return self.world.t_s

    def step(self) -> None:
        self.world.advance()

    def truth_position(self, agent_id: str) -> tuple[float, float, float] | None:
        p = self.world.vehicles[agent_id].position_m
        return float(p[0]), float(p[1]), float(p[2])

    def truth_range(self, agent_id: str, target_id: str) -> float | None:
        p = self.world.vehicles[agent_id].position_m[:2]
        return float(np.linalg.norm(p - self.world.targets[target_id].position_m))

    def unreachable_driver(self) -> Driver:
        return SitlDriver("no-such-vehicle", self.world)

    def close(self) -> None:
        pass


def sitl_factory(n: int) -> tuple[list[Driver], Harness]:
    h = SitlHarness(n)
    return [SitlDriver(aid, h.world) for aid in h.world.vehicles], h


def sitl_lagged_factory(n: int) -> tuple[list[Driver], Harness]:
    """The SITL driver on vehicles with a 0.2 s velocity lag: the suite must not assume an ideal vehicle."""
    h = SitlHarness(n, response_lag_s=0.2, name="sitl_lagged")
    return [SitlDriver(aid, h.world) for aid in h.world.vehicles], h


DRIVER_FACTORIES: dict[str, Callable[[int], tuple[list[Driver], Harness]]] = {
    "sitl": sitl_factory,
    "sitl_lagged": sitl_lagged_factory,
    # "tello": tello_emulator_factory,      (later: a Tello SDK emulator on 127.0.0.1)
    # "mavlink": mavlink_emulator_factory,  (later: a MAVLink vehicle emulator on 127.0.0.1)
}


def wait_until(pred: Callable[[], bool], timeout_s: float = 10.0, period_s: float = 0.005) -> bool:
    """Poll ``pred`` until it holds (True) or ``timeout_s`` of wall time passes (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        if period_s > 0:
            time.sleep(period_s)
    return bool(pred())
