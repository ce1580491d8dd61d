"""The suite's view of a vehicle in the ``world`` frame: what a vehicle pushes, and commands it in world terms.

A vehicle speaks its native frame; :class:`groundstation.drivers.host.DriverHost` maps it to the
world (x east, y north, z up; yaw counter-clockwise from +x [rad]) through the agent's configured
:class:`groundstation.core.frames.VehicleFrame`. The driver-alone part of the suite goes through
:class:`FramedVehicle`, which is the ONE place in the suite where that mapping is written, exactly as
the host writes it (``odometry``: ``position_to_world`` / ``velocity_to_world`` / ``yaw_to_world``;
``_act``: ``velocity_to_vehicle`` / ``yaw_to_vehicle`` and the deadline ``received + ttl``). The host
part of the suite checks that the host publishes, for the same native odometry, exactly what
:meth:`FramedVehicle.world_odometry` gives, so that the two cannot drift apart.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

from groundstation.core.frames import VehicleFrame
from groundstation.drivers.base import (
    Odometry,
    RangeReading,
    TelemetrySink,
    Vehicle,
    VehicleStatus,
    VelocityCommand,
)

Vec3 = tuple[float, float, float]
T = TypeVar("T")


@dataclass(frozen=True)
class Pushed(Generic[T]):
    """One thing a vehicle pushed: the value, the host clock when it was pushed [s], and the pushing thread."""

    value: T
    clock_s: float
    wall_s: float
    thread: str


@dataclass
class Recorder:
    """A :class:`TelemetrySink` that records every push (with the host clock at push), then forwards it.

    ``forward``: the real sink behind it (a DriverHost in the host part of the suite), or None.
    """

    clock: Callable[[], float]
    forward: TelemetrySink | None = None
    odom: dict[str, list[Pushed[Odometry]]] = field(default_factory=dict)
    ranges_: dict[str, list[Pushed[RangeReading]]] = field(default_factory=dict)
    statuses: dict[str, list[Pushed[VehicleStatus]]] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def _stamp(self, value: T) -> Pushed[T]:
        return Pushed(value, self.clock(), time.monotonic(), threading.current_thread().name)

    def odometry(self, agent_id: str, odom: Odometry) -> None:
        with self._lock:
            self.odom.setdefault(agent_id, []).append(self._stamp(odom))
        if self.forward is not None:
            self.forward.odometry(agent_id, odom)

    def ranges(self, agent_id: str, readings: list[RangeReading]) -> None:
        with self._lock:
            self.ranges_.setdefault(agent_id, []).extend(self._stamp(r) for r in list(readings))
        if self.forward is not None:
            self.forward.ranges(agent_id, readings)

    def status(self, agent_id: str, status: VehicleStatus) -> None:
        with self._lock:
            self.statuses.setdefault(agent_id, []).append(self._stamp(status))
        if self.forward is not None:
            self.forward.status(agent_id, status)

    # ------------------------------------------------------------------ reading
    def odometry_of(self, agent_id: str) -> list[Pushed[Odometry]]:
        with self._lock:
            return list(self.odom.get(agent_id, []))

    def ranges_of(self, agent_id: str) -> list[Pushed[RangeReading]]:
        with self._lock:
            return list(self.ranges_.get(agent_id, []))

    def latest_odometry(self, agent_id: str) -> Odometry | None:
        with self._lock:
            got = self.odom.get(agent_id)
            return got[-1].value if got else None


def odometry_to_world(frame: VehicleFrame, od: Odometry) -> Odometry:
    """Native odometry -> world odometry, as DriverHost publishes it (stamp, sigma, source, tick unchanged)."""
    return Odometry(t_s=od.t_s, position_m=frame.position_to_world(od.position_m),
                    yaw_rad=frame.yaw_to_world(od.yaw_rad), velocity_mps=frame.velocity_to_world(od.velocity_mps),
                    position_sigma_m=od.position_sigma_m, position_source=od.position_source, tick=od.tick)


def command_to_vehicle(frame: VehicleFrame, v_world: Vec3, yaw_world: float | None,
                       valid_until_s: float) -> VelocityCommand:
    """A world velocity [m/s] and heading [rad] -> the native command DriverHost sends down."""
    vn = frame.velocity_to_vehicle(v_world)
    yaw = None if yaw_world is None else frame.yaw_to_vehicle(yaw_world)
    return VelocityCommand(vn[0], vn[1], vn[2], yaw, valid_until_s)


class FramedVehicle:
    """A vehicle seen and commanded in the world frame through its configured frame (see the module docstring)."""

    def __init__(self, vehicle: Vehicle, frame: VehicleFrame, recorder: Recorder,
                 clock: Callable[[], float]) -> None:
        self.vehicle = vehicle
        self.frame = frame
        self.recorder = recorder
        self.clock = clock

    @property
    def agent_id(self) -> str:
        return self.vehicle.agent_id

    def world_odometry(self) -> Odometry | None:
        """The latest odometry the vehicle pushed, in the world frame (None before the first)."""
        od = self.recorder.latest_odometry(self.agent_id)
        return None if od is None else odometry_to_world(self.frame, od)

    def position(self) -> Vec3:
        """The latest world position [m] (asserts there is one)."""
        od = self.world_odometry()
        assert od is not None, f"{self.agent_id}: no odometry pushed yet"
        return od.position_m

    def yaw(self) -> float:
        """The latest world yaw [rad, counter-clockwise from east]."""
        od = self.world_odometry()
        assert od is not None, f"{self.agent_id}: no odometry pushed yet"
        return od.yaw_rad

    def command(self, v_world: Vec3, yaw_world: float | None, ttl_s: float) -> VelocityCommand:
        """Send a world velocity [m/s] and heading [rad or None], valid for ``ttl_s`` from now on the host clock."""
        cmd = command_to_vehicle(self.frame, v_world, yaw_world, self.clock() + ttl_s)
        self.vehicle.command(cmd)
        return cmd
