"""The SITL loopback driver: a :class:`groundstation.drivers.base.Driver` whose vehicle is a
:class:`groundstation.sitl.world.SimVehicle` in an in-process :class:`groundstation.sitl.world.SimWorld`.

It is just another driver: the host publishes its odometry and ranges and feeds
it commands exactly as for hardware (expiry, hold, land). Its "link" is the
world object; its range sensor is the world's.
"""

from __future__ import annotations

import math

from groundstation.drivers.base import Driver, DriverError, Odometry, RangeReading, VehicleStatus
from groundstation.sitl.world import SimVehicle, SimWorld


class SitlDriver(Driver):
    """Drives the simulated vehicle ``agent_id`` of ``world``."""

    def __init__(self, agent_id: str, world: SimWorld, max_axis_speed_mps: float = math.inf) -> None:
        self.agent_id = agent_id
        self._world = world
        self._max_axis_speed_mps = max_axis_speed_mps
        self._connected = False
        self._last_sensed_tick: int | None = None

    @property
    def _vehicle(self) -> SimVehicle:
        if not self._connected:
            raise DriverError(f"SITL vehicle {self.agent_id!r}: not connected")
        return self._world.vehicles[self.agent_id]

    def connect(self) -> None:
        if self.agent_id not in self._world.vehicles:
            raise DriverError(f"SITL vehicle {self.agent_id!r} does not exist in the world")
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def arm(self) -> None:
        self._vehicle.armed = True

    def takeoff(self, altitude_m: float) -> None:
        v = self._vehicle
        if not v.armed:
            raise DriverError(f"SITL vehicle {self.agent_id!r}: take-off refused, not armed")
        # Instant climb: the SITL scenario starts at altitude so that lockstep runs are exact.
        v.position_m[2] = altitude_m
        v.flying = True
        v.landing = False
        v.command((0.0, 0.0, 0.0), None)

    def land(self) -> None:
        v = self._vehicle
        if v.flying:
            v.landing = True
        v.command((0.0, 0.0, 0.0), None)

    def hold(self) -> None:
        self._vehicle.command((0.0, 0.0, 0.0), None)

    def send_velocity(self, vx_mps: float, vy_mps: float, vz_mps: float, yaw_rad: float | None) -> None:
        v = self._vehicle
        if not all(math.isfinite(c) for c in (vx_mps, vy_mps, vz_mps)):
            raise DriverError(f"SITL vehicle {self.agent_id!r}: non-finite velocity {(vx_mps, vy_mps, vz_mps)}")
        if yaw_rad is not None and not math.isfinite(yaw_rad):
            raise DriverError(f"SITL vehicle {self.agent_id!r}: non-finite yaw {yaw_rad}")
        lim = self._max_axis_speed_mps
        v.command((max(-lim, min(lim, vx_mps)), max(-lim, min(lim, vy_mps)), max(-lim, min(lim, vz_mps))), yaw_rad)

    def odometry(self) -> Odometry | None:
        v = self._vehicle
        p, vel = v.position_m, v.velocity_mps
        return Odometry(
            t_s=self._world.t_s,
            position_m=(float(p[0]), float(p[1]), float(p[2])),
            yaw_rad=float(v.yaw_rad),
            velocity_mps=(float(vel[0]), float(vel[1]), float(vel[2])),
            tick=self._world.tick,
        )

    def ranges(self) -> list[RangeReading]:
        """One reading per target per tick (none on dropout); the world draws the noise."""
        self._vehicle  # noqa: B018 - raises when not connected
        tick = self._world.tick
        if self._last_sensed_tick == tick:
            return []
        self._last_sensed_tick = tick
        return [
            RangeReading(t_s=s.t_s, target_id=s.target_id, range_m=s.range_m, sigma_m=s.sigma_m, tick=s.tick)
            for s in self._world.sense(self.agent_id)
            if s.range_m is not None
        ]

    def status(self) -> VehicleStatus:
        if not self._connected:
            return VehicleStatus(False, False, None, "disconnected", False)
        v = self._world.vehicles[self.agent_id]
        mode = "landing" if v.landing else ("flying" if v.flying else "landed")
        return VehicleStatus(v.armed, v.flying, v.battery_pct, mode, True)
