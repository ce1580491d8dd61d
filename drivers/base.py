"""The contract every vehicle driver implements.

A driver owns one vehicle link. It reports SI-unit odometry in the swarm's
common ``world`` frame (x east, y north, z up; yaw counter-clockwise from +x,
radians), produces range readings from whatever sensor the vehicle has, and
executes velocity commands. It never computes the encirclement, and it does not
talk to the bus: :class:`groundstation.drivers.host.DriverHost` does that, and applies the
command expiry and the hold-then-land failsafe that are the same for every
driver.

Rules (after Skybrush's driver hooks): every method returns on success and
raises :class:`DriverError` on failure; none returns an error string. No method
blocks for longer than a short link round trip, except ``connect``, ``takeoff``
and ``land``, which may wait for the vehicle. Constructors do no I/O:
``connect`` does.

One process may drive several vehicles: a host takes a list of drivers.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass


class DriverError(RuntimeError):
    """A driver operation failed. The message says which vehicle and what."""


@dataclass(frozen=True)
class Odometry:
    """Pose and velocity of a vehicle.

    t_s: time of the measurement [s, the host's clock].
    position_m: (x, y, z) [m, world frame].
    yaw_rad: heading [rad, counter-clockwise from +x].
    velocity_mps: (vx, vy, vz) [m/s, world frame].
    tick: the SITL tick of the measurement (SITL only).
    """

    t_s: float
    position_m: tuple[float, float, float]
    yaw_rad: float
    velocity_mps: tuple[float, float, float]
    tick: int | None = None


@dataclass(frozen=True)
class RangeReading:
    """One range measurement to a target.

    t_s: time of the measurement [s]. range_m: distance [m]. sigma_m: 1-sigma noise [m].
    """

    t_s: float
    target_id: str
    range_m: float
    sigma_m: float
    tick: int | None = None


@dataclass(frozen=True)
class VehicleStatus:
    """Link and flight state of a vehicle."""

    armed: bool
    flying: bool
    battery_pct: float | None
    mode: str
    link_ok: bool
    detail: str = ""


class Driver(ABC):
    """One vehicle link. See the module docstring for the rules."""

    agent_id: str

    @abstractmethod
    def connect(self) -> None:
        """Open the link and check the vehicle answers. Raises DriverError."""

    @abstractmethod
    def close(self) -> None:
        """Release the link. Idempotent; never raises."""

    @abstractmethod
    def arm(self) -> None:
        """Arm the motors (a no-op for vehicles that arm on take-off)."""

    @abstractmethod
    def takeoff(self, altitude_m: float) -> None:
        """Take off and climb to ``altitude_m`` [m, world z]."""

    @abstractmethod
    def land(self) -> None:
        """Land where the vehicle is. Idempotent."""

    @abstractmethod
    def hold(self) -> None:
        """Stop and hover in place (zero velocity)."""

    @abstractmethod
    def send_velocity(self, vx_mps: float, vy_mps: float, vz_mps: float, yaw_rad: float | None) -> None:
        """Fly at this velocity [m/s, world frame], turning to ``yaw_rad`` if given.

        The driver applies its own last-line clamp to the vehicle's limits. It must be
        called again within the command TTL; the host guarantees that.
        """

    @abstractmethod
    def odometry(self) -> Odometry | None:
        """The latest odometry, or None before the first one."""

    @abstractmethod
    def ranges(self) -> list[RangeReading]:
        """Range readings produced since the previous call (possibly none)."""

    @abstractmethod
    def status(self) -> VehicleStatus:
        """The current link and flight state."""
