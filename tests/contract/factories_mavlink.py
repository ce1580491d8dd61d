"""The ``mavlink`` contract factory: the pymavlink driver against the MAVLink emulator, in real time on loopback.

Vehicles ``v0 .. v{n-1}`` (system ids 1..n) of a SITL world stand 3 m apart, each a PX4-like emulated
autopilot (``groundstation.sitl.mavlink_emulator``) with its own UDP socket on 127.0.0.1 streaming to
one ``mavlink+udpin://127.0.0.1:<port>`` link. Each vehicle's local NED frame has its origin (home)
where it stands, north-aligned, as a PX4's; the agent's frame describes it. The harness runs on the
wall clock (``time.monotonic``): a step sleeps ``step_s``. Each vehicle's DISTANCE_SENSOR measures
the horizontal distance to target ``t1`` [cm], 20 Hz (the driver asks for it).

Tolerances (the driver's own windows): the set-point stream runs at 20 Hz and odometry arrives at
50 Hz, so a command or a deadline acts within about 60 ms and odometry trails the truth by up to a
sample (about 20 ms) plus the UDP hop; the take-off waits for PX4's 1 Hz heartbeats (AUTO_LOITER, then
OFFBOARD) besides the climb at 1 m/s.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from contract.factories import LIMITS, TARGETS, Rig
from groundstation.core.frames import FrameParams, VehicleFrame
from groundstation.drivers.base import Link, LinkContext, TelemetrySink, Vehicle
from groundstation.drivers.mavlink import MavlinkLink, MavlinkLinkOptions, MavlinkVehicleOptions
from groundstation.sitl.mavlink_emulator import EmulatedVehicle, MavlinkEmulator
from groundstation.sitl.world import SimVehicle, SimWorld

T = TypeVar("T")
Vec3 = tuple[float, float, float]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class MavlinkHarness:
    """The emulator of ``n`` PX4-like vehicles and the truth about them, on the wall clock."""

    n: int
    port: int
    name: str = "mavlink"
    realtime: bool = True
    target_ids: tuple[str, ...] = ("t1",)
    step_s: float = 0.05
    settle_s: float = 5.0
    response_s: float = 0.1
    turn_s: float = 0.1
    command_latency_s: float = 0.1
    pos_tol_m: float = 0.08
    yaw_tol_rad: float = 0.03
    stamp_tol_s: float = 0.05
    call_s: float = 0.2
    lifecycle_timeout_s: float = 6.0
    frames: dict[str, VehicleFrame] = field(default_factory=dict)

    def __post_init__(self) -> None:
        starts = {f"v{i}": (3.0 * i, 2.0, 0.0) for i in range(self.n)}
        self.world = SimWorld(dt_s=0.1, vehicles={aid: SimVehicle(aid, np.array(p)) for aid, p in starts.items()},
                              targets={"t1": TARGETS["t1"]}, seed=0)
        natives = {aid: FrameParams(origin_m=p, convention="ned") for aid, p in starts.items()}
        self.frames = {aid: VehicleFrame(f) for aid, f in natives.items()}
        self.emulator = MavlinkEmulator(self.world, [EmulatedVehicle(aid, i + 1, self.port, native=natives[aid],
                                                                     range_target="t1")
                                                     for i, aid in enumerate(starts)]).start()

    def clock(self) -> float:
        return time.monotonic()

    def step(self) -> None:
        """Sleep ``step_s``, then until every vehicle has just sent LOCAL_POSITION_NED (and 2 ms for the link to
        push it): the latest odometry is then as old at the end of every step, so that a velocity measured
        between two steps (displacement over the host clock's interval) is not off by a sample period."""
        time.sleep(max(0.0, self.step_s - 0.02))
        aps = list(self.emulator.autopilots.values())
        n0 = [ap.sent_counts.get("LOCAL_POSITION_NED", 0) for ap in aps]
        end = time.monotonic() + 0.1
        while time.monotonic() < end and any(ap.sent_counts.get("LOCAL_POSITION_NED", 0) == n
                                             for ap, n in zip(aps, n0, strict=True)):
            time.sleep(0.001)
        time.sleep(0.002)

    def advance(self, seconds: float, each: Callable[[], None] | None = None) -> None:
        for _ in range(max(1, math.ceil(seconds / self.step_s - 1e-9))):
            if each is not None:
                each()
            self.step()

    def run_blocking(self, fn: Callable[[], T], timeout_s: float, each: Callable[[], None] | None = None) -> T:
        out: list[Any] = []
        err: list[BaseException] = []

        def main() -> None:
            try:
                out.append(fn())
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
                err.append(exc)

        th = threading.Thread(target=main, name="contract-blocking", daemon=True)
        th.start()
        deadline = time.monotonic() + timeout_s + 2.0
        while th.is_alive() and time.monotonic() < deadline:
            if each is not None:
                each()
            th.join(self.step_s)
        if th.is_alive():
            raise TimeoutError(f"{self.name}: a lifecycle call did not return within {timeout_s + 2.0:.1f} s")
        if err:
            raise err[0]
        return out[0]

    def truth_position(self, agent_id: str) -> Vec3 | None:
        p = self.world.vehicles[agent_id].position_m
        return float(p[0]), float(p[1]), float(p[2])

    def truth_yaw(self, agent_id: str) -> float | None:
        return float(self.world.vehicles[agent_id].yaw_rad)

    def truth_range(self, agent_id: str, target_id: str) -> float | None:
        p = self.world.vehicles[agent_id].position_m[:2]
        return float(np.linalg.norm(p - self.world.targets[target_id].position_m))

    def unreachable(self, sink: TelemetrySink, land_after_s: float) -> tuple[Link, Vehicle]:
        ctx = LinkContext(clock=self.clock, sink=sink, land_after_s=land_after_s)
        link = MavlinkLink(f"mavlink+udpin://127.0.0.1:{free_udp_port()}", MavlinkLinkOptions(), ctx)
        return link, link.add_vehicle("ghost", MavlinkVehicleOptions(system_id=99), LIMITS)

    def close(self) -> None:
        self.emulator.stop()


def mavlink_factory(n: int, sink: TelemetrySink, land_after_s: float) -> Rig:
    """``n`` emulated PX4 vehicles on one ``mavlink+udpin://127.0.0.1:<port>`` link (not opened)."""
    port = free_udp_port()
    h = MavlinkHarness(n, port)
    ctx = LinkContext(clock=h.clock, sink=sink, land_after_s=land_after_s)
    link = MavlinkLink(f"mavlink+udpin://127.0.0.1:{port}", MavlinkLinkOptions(), ctx)
    vehicles = [link.add_vehicle(aid, MavlinkVehicleOptions(system_id=i + 1, position_source="simulation",
                                                            range_target="t1"), LIMITS)
                for i, aid in enumerate(h.world.vehicles)]
    return Rig(link, vehicles, h, LIMITS)
