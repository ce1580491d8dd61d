"""The driver contract, version 2: links and the vehicles they serve.

A **link** owns what is shared on one connection: sockets, demultiplexing, heartbeats,
background streams and the watchdog. It is made from a URI by scheme (``sitl://``,
``tello://<ip>``, ``mavlink+udpin://0.0.0.0:14540``, ...; see :mod:`groundstation.drivers.registry`)
and serves one or more **vehicles** (several MAVLink system ids on one UDP port, several
Tellos on djitellopy's shared state socket).

A vehicle speaks its **native frame** (a PX4 local NED frame, a Tello's take-off pose,
the SITL world). :class:`groundstation.drivers.host.DriverHost` maps it to and from the
swarm's common ``world`` frame (x east, y north, z up; yaw counter-clockwise from +x,
radians) through the agent's configured frame, in one place; body-frame conversion
(a Tello's ``rc``) is the vehicle's, with its heading at the instant of sending.

Rules (after Skybrush's driver hooks):

- every call returns on success and raises :class:`DriverError` on failure, never an error
  string; constructors and :meth:`Link.add_vehicle` do no I/O, :meth:`Link.open` does;
- telemetry is **pushed**: a vehicle calls its :class:`TelemetrySink` whenever it has new
  odometry, ranges or status, each stamped with the time it was *measured* on the host's
  clock (``LinkContext.clock``), never ``time.time()`` or the vehicle's own clock;
- control calls (:meth:`Vehicle.command`, :meth:`Vehicle.hold`, :meth:`Vehicle.status`) never
  block on the vehicle; lifecycle calls (connect, preflight, arm, takeoff, land) may, up to
  the ``timeout_s`` they are given, and the host runs them for all vehicles at once;
- a velocity command carries its deadline (``valid_until_s``, host clock) down to the link,
  whose own watchdog holds the vehicle when the deadline passes and lands it
  ``LinkContext.land_after_s`` later (or that long after take-off if no command ever came),
  whatever the host's loop does;
- a vehicle clamps every command to its own ``VehicleLimits`` (the last line behind the
  service's safety filter) and refuses non-finite input.
"""

from __future__ import annotations

import enum
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol


class DriverError(RuntimeError):
    """A driver operation failed. The message says which vehicle and what."""


class LandedState(enum.StrEnum):
    """Where a vehicle is in its flight, as the vehicle itself reports it."""

    ON_GROUND = "on_ground"
    TAKING_OFF = "taking_off"
    IN_AIR = "in_air"
    LANDING = "landing"
    UNKNOWN = "unknown"


class Authority(enum.StrEnum):
    """Who is in control: this ground station, a pilot (RC / a mode switch), or nobody (disarmed, link down)."""

    OURS = "ours"
    PILOT = "pilot"
    NONE = "none"


class YawControl(enum.StrEnum):
    """How the vehicle takes yaw: an absolute heading set-point, a yaw rate, or not at all."""

    ANGLE = "angle"
    RATE = "rate"
    NONE = "none"


@dataclass(frozen=True)
class Capabilities:
    """What a vehicle can do.

    yaw_control: how it takes yaw. altitude_hold: it holds its height by itself when told zero vz.
    position_source: where its position comes from (``simulation``, ``gnss``, ``mocap``, ``vio``,
        ``dead_reckoning``, ``none``). velocity_frame: ``native`` (it takes velocities in its native
        frame) or ``body`` (forward/left/up, converted by the driver with the current heading).
    """

    yaw_control: YawControl = YawControl.ANGLE
    altitude_hold: bool = True
    position_source: str = "simulation"
    velocity_frame: str = "native"


@dataclass(frozen=True)
class VehicleLimits:
    """A vehicle's last-line limits [m/s], applied by the driver to every command it sends.

    max_axis_speed_mps: per-axis clamp of vx, vy. max_horizontal_speed_mps: norm clamp of (vx, vy).
    max_vertical_speed_mps: clamp of |vz|. max_yaw_rate_rad_s: for yaw-rate vehicles [rad/s].
    """

    max_axis_speed_mps: float = 5.0
    max_horizontal_speed_mps: float = 7.5
    max_vertical_speed_mps: float = 1.0
    max_yaw_rate_rad_s: float = math.radians(90.0)

    def clamp(self, vx: float, vy: float, vz: float) -> tuple[float, float, float]:
        """The velocity [m/s] clamped per axis, then in horizontal norm, then vertically. Raises on non-finite."""
        if not all(math.isfinite(c) for c in (vx, vy, vz)):
            raise DriverError(f"non-finite velocity {(vx, vy, vz)}")
        a = self.max_axis_speed_mps
        vx, vy = max(-a, min(a, vx)), max(-a, min(a, vy))
        n = math.hypot(vx, vy)
        if n > self.max_horizontal_speed_mps:
            vx, vy = vx * self.max_horizontal_speed_mps / n, vy * self.max_horizontal_speed_mps / n
        w = self.max_vertical_speed_mps
        return vx, vy, max(-w, min(w, vz))


@dataclass(frozen=True)
class Odometry:
    """Pose and velocity of a vehicle in the frame it is given in (native from a vehicle, world on the bus).

    t_s: time of the measurement [s, the host's clock]. position_m: (x, y, z) [m].
    yaw_rad: heading [rad, counter-clockwise from +x of that frame]. velocity_mps: (vx, vy, vz) [m/s].
    position_sigma_m: 1-sigma position uncertainty [m], None if unknown. position_source: see Capabilities.
    tick: the SITL tick of the measurement (SITL only).
    """

    t_s: float
    position_m: tuple[float, float, float]
    yaw_rad: float
    velocity_mps: tuple[float, float, float]
    position_sigma_m: float | None = None
    position_source: str = ""
    tick: int | None = None


@dataclass(frozen=True)
class RangeReading:
    """One range measurement to a target. t_s: when it was measured [s, host clock]; range_m, sigma_m [m]."""

    t_s: float
    target_id: str
    range_m: float
    sigma_m: float
    tick: int | None = None


@dataclass(frozen=True)
class PreflightCheck:
    """One pre-flight check: its name, whether it passed, and why not."""

    name: str
    ok: bool
    detail: str = ""


@dataclass(frozen=True)
class VehicleStatus:
    """Link and flight state of a vehicle, as the vehicle reports it."""

    landed_state: LandedState
    armed: bool
    link_ok: bool
    mode: str
    authority: Authority = Authority.OURS
    battery_pct: float | None = None
    preflight: tuple[PreflightCheck, ...] = ()
    detail: str = ""

    @property
    def flying(self) -> bool:
        """Off the ground (taking off, in the air or landing)."""
        return self.landed_state in (LandedState.TAKING_OFF, LandedState.IN_AIR, LandedState.LANDING)


@dataclass(frozen=True)
class VelocityCommand:
    """A velocity set-point [m/s, the vehicle's native frame], a heading [rad, native] or None to keep it,
    and the deadline after which it must no longer be flown [s, host clock]."""

    vx_mps: float
    vy_mps: float
    vz_mps: float
    yaw_rad: float | None
    valid_until_s: float


class TelemetrySink(Protocol):
    """Where a vehicle pushes what it measures (the host implements it; any thread may call it)."""

    def odometry(self, agent_id: str, odom: Odometry) -> None: ...

    def ranges(self, agent_id: str, readings: list[RangeReading]) -> None: ...

    def status(self, agent_id: str, status: VehicleStatus) -> None: ...


@dataclass
class LinkContext:
    """What a link is given by whoever runs it.

    clock: the host clock [s] every timestamp and deadline is on (wall or simulated).
    sink: where vehicles push telemetry. land_after_s: the watchdog lands a vehicle this long
    after its last command's deadline. resources: shared objects a link may need by name
    (the SITL world under ``"sitl_world"``).
    """

    clock: Callable[[], float]
    sink: TelemetrySink
    land_after_s: float = 3.0
    resources: dict[str, Any] = field(default_factory=dict)


class Vehicle(ABC):
    """One vehicle on a link. See the module docstring for the rules."""

    agent_id: str
    capabilities: Capabilities
    limits: VehicleLimits

    # ----------------------------------------------------------- lifecycle (may block up to timeout_s)
    @abstractmethod
    def connect(self, timeout_s: float) -> None:
        """Check the vehicle answers on the open link; start its telemetry. Raises DriverError."""

    @abstractmethod
    def preflight(self, timeout_s: float) -> tuple[PreflightCheck, ...]:
        """Run the pre-flight checks the vehicle allows (battery, estimator, failsafes); never raises for a
        failed check (that is in the result), raises DriverError if the checks could not run."""

    @abstractmethod
    def arm(self, timeout_s: float) -> None:
        """Arm the motors (a no-op for vehicles that arm on take-off)."""

    @abstractmethod
    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        """Take off and climb to ``altitude_m`` [m above the native frame's origin, up]; returns once in the
        air there. From then on, the watchdog lands the vehicle ``land_after_s`` after take-off if no command
        comes, as it does after a command's deadline."""

    @abstractmethod
    def land(self) -> None:
        """Start landing where the vehicle is; returns at once (watch ``status().landed_state``). Idempotent."""

    @abstractmethod
    def emergency_stop(self) -> None:
        """Cut the motors now (the vehicle falls). For an operator's kill switch only."""

    # ----------------------------------------------------------- control (never blocks)
    @abstractmethod
    def command(self, cmd: VelocityCommand) -> None:
        """Fly this velocity [native frame] until ``cmd.valid_until_s``, clamped to :attr:`limits`."""

    @abstractmethod
    def hold(self) -> None:
        """Stop and hover where the vehicle is (zero velocity) now."""

    @abstractmethod
    def status(self) -> VehicleStatus:
        """The current state (cached from telemetry; never waits on the vehicle)."""


class Link(ABC):
    """One connection and the vehicles it serves. Made by :func:`groundstation.drivers.registry.make_link`.

    Subclasses set ``scheme``, ``Options`` (a dataclass of the link's typed options) and
    ``VehicleOptions`` (a dataclass of each vehicle's options on it).
    """

    scheme: ClassVar[str]
    Options: ClassVar[type]
    VehicleOptions: ClassVar[type]

    def __init__(self, uri: str, options: Any, context: LinkContext) -> None:
        self.uri = uri
        self.options = options
        self.context = context
        self.vehicles: dict[str, Vehicle] = {}

    @abstractmethod
    def add_vehicle(self, agent_id: str, options: Any, limits: VehicleLimits) -> Vehicle:
        """Declare a vehicle served by this link (before :meth:`open`; no I/O)."""

    @abstractmethod
    def open(self, timeout_s: float) -> None:
        """Open sockets, start background streams and the watchdog. Raises DriverError."""

    @abstractmethod
    def close(self) -> None:
        """Stop everything the link started and release its sockets. Idempotent; never raises."""
