"""The SITL loopback link (``sitl://``): vehicles of an in-process :class:`groundstation.sitl.world.SimWorld`.

It is just another driver: the host publishes what it pushes and feeds it commands
exactly as for hardware (frames, deadlines, hold, land). Its "socket" is the world
object, which whoever runs the world hands over as ``LinkContext.resources["sitl_world"]``;
its range sensor is the world's; its watchdog runs before every physics step.

Options (``[[links]] options``): ``control`` picks how the simulated autopilot is flown:
``velocity`` (native-frame velocity and heading set-points, like PX4 offboard) or
``body_rate`` (body-frame forward/left/up and a yaw rate, like a Tello's ``rc``: the driver
converts with the heading at the instant of sending, on every physics step).
``takeoff_s``: the climb takes this long (0: instant, which lockstep needs).

Vehicle options (``[[agents]] vehicle``): ``native_frame`` says how the simulated
autopilot's own frame sits in the world (it reports and takes set-points in it; the
agent's ``frame`` must describe the same frame for the world odometry to be right).
"""

from __future__ import annotations

import bisect
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from groundstation.core.frames import FrameParams, VehicleFrame, world_to_body, wrap_angle
from groundstation.drivers.base import (
    Authority,
    Capabilities,
    DriverError,
    LandedState,
    Link,
    LinkContext,
    Odometry,
    PreflightCheck,
    RangeReading,
    Vehicle,
    VehicleLimits,
    VehicleStatus,
    VelocityCommand,
    YawControl,
)
from groundstation.drivers.registry import register_link
from groundstation.sitl.world import SimVehicle, SimWorld

log = logging.getLogger("groundstation.drivers.sitl")

YAW_GAIN_PER_S = 4.0
"""Heading controller of a ``body_rate`` vehicle: yaw rate = gain * heading error [1/s]."""
TICK_CHUNK_AGENTS = 256
"""A link with more vehicles pushes a tick in slices of this many, each slice's telemetry batch published as
soon as it is built (:meth:`SitlLink._on_tick_at_once`)."""


@dataclass(frozen=True)
class SitlLinkOptions:
    """``sitl://`` options. control: ``velocity`` or ``body_rate``. takeoff_s: climb time [s] (0: instant)."""

    control: str = "velocity"
    takeoff_s: float = 0.0

    def __post_init__(self) -> None:
        if self.control not in ("velocity", "body_rate"):
            raise ValueError(f"control must be 'velocity' or 'body_rate', got {self.control!r}")
        if not (math.isfinite(self.takeoff_s) and self.takeoff_s >= 0):
            raise ValueError(f"takeoff_s must be >= 0, got {self.takeoff_s!r}")


@dataclass(frozen=True)
class SitlVehicleOptions:
    """A SITL vehicle. name: its id in the world (default: the agent id). native_frame: its autopilot's frame."""

    name: str = ""
    native_frame: FrameParams = field(default_factory=FrameParams)


class SitlVehicle(Vehicle):
    """One simulated vehicle. All state changes happen under the link's lock."""

    def __init__(self, link: SitlLink, agent_id: str, options: SitlVehicleOptions, limits: VehicleLimits) -> None:
        self.agent_id = agent_id
        self.limits = limits
        self._link = link
        self._name = options.name or agent_id
        self._native = VehicleFrame(options.native_frame)
        body = link.options.control == "body_rate"
        self.capabilities = Capabilities(yaw_control=YawControl.RATE if body else YawControl.ANGLE,
                                         altitude_hold=True, position_source="simulation",
                                         velocity_frame="body" if body else "native")
        self._connected = False
        self._cmd: VelocityCommand | None = None
        self._hold_since_s: float | None = None
        self._watchdog_landed = False
        self._yaw_sp_native: float | None = None
        self._sent: tuple[VelocityCommand, Any, float | None] | None = None
        """The command last sent as a set-point, and the set-point's arrays as the vehicle took them."""

    # ----------------------------------------------------------- helpers
    @property
    def _v(self) -> SimVehicle:
        if not self._connected:
            raise DriverError(f"SITL vehicle {self.agent_id!r}: not connected")
        return self._link.world.vehicles[self._name]

    def _clock(self) -> float:
        return self._link.context.clock()

    # ----------------------------------------------------------- lifecycle
    def connect(self, timeout_s: float) -> None:
        world = self._link.world_or_none
        if world is None or self._name not in world.vehicles:
            raise DriverError(f"SITL vehicle {self.agent_id!r}: no vehicle {self._name!r} in the SITL world")
        self._connected = True
        self._link.look_again()

    def preflight(self, timeout_s: float) -> tuple[PreflightCheck, ...]:
        v = self._v
        return (PreflightCheck("battery", v.battery_pct >= 20.0, f"{v.battery_pct:.0f} %"),
                PreflightCheck("position", True, "simulation truth"))

    def arm(self, timeout_s: float) -> None:
        with self._link.lock:
            self._v.armed = True

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        with self._link.lock:
            v = self._v
            if not v.armed:
                raise DriverError(f"SITL vehicle {self.agent_id!r}: take-off refused, not armed")
            if not (math.isfinite(altitude_m) and altitude_m > 0):
                raise DriverError(f"SITL vehicle {self.agent_id!r}: bad take-off altitude {altitude_m!r}")
            v.flying, v.landing = True, False
            v.command((0.0, 0.0, 0.0), None)
            self._cmd, self._hold_since_s, self._watchdog_landed = None, None, False
            takeoff_s = self._link.options.takeoff_s
            z_world = self._native.params.origin_m[2] + altitude_m  # the height is above the native origin
            if takeoff_s == 0.0:  # instant: lockstep runs stay exact
                v.position_m[2] = z_world
                self._hold_since_s = self._clock()  # the watchdog lands it if no command ever comes
                self._link.look_again()
                return
            v.climb_to_m, v.climb_mps = z_world, max(z_world - float(v.position_m[2]), 0.05) / takeoff_s
            self._link.look_again()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._link.lock:
                if not v.taking_off:
                    self._hold_since_s = self._clock()
                    self._link.look_again()
                    return
            time.sleep(0.01)
        raise DriverError(f"SITL vehicle {self.agent_id!r}: take-off did not finish within {timeout_s:.1f} s")

    def land(self) -> None:
        with self._link.lock:
            v = self._v
            self._cmd = None
            if v.flying:
                v.landing = True
                v.climb_to_m = None
            v.command((0.0, 0.0, 0.0), None)
            self._link.look_again()

    def emergency_stop(self) -> None:
        with self._link.lock:
            v = self._v
            v.flying = v.landing = v.armed = False
            v.climb_to_m = None
            v.position_m[2] = 0.0
            self._cmd = None
            self._link.look_again()

    # ----------------------------------------------------------- control
    def command(self, cmd: VelocityCommand) -> None:
        if not all(math.isfinite(c) for c in (cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.valid_until_s)):
            raise DriverError(f"SITL vehicle {self.agent_id!r}: non-finite command {cmd}")
        if cmd.yaw_rad is not None and not math.isfinite(cmd.yaw_rad):
            raise DriverError(f"SITL vehicle {self.agent_id!r}: non-finite yaw {cmd.yaw_rad}")
        vx, vy, vz = self.limits.clamp(cmd.vx_mps, cmd.vy_mps, cmd.vz_mps)
        with self._link.lock:
            v = self._v
            if v.landing or not v.flying:
                return
            self._cmd = VelocityCommand(vx, vy, vz, cmd.yaw_rad, cmd.valid_until_s)
            self._hold_since_s = None
            self._link.due_by(cmd.valid_until_s)
            if cmd.yaw_rad is not None:
                self._yaw_sp_native = cmd.yaw_rad
            self._apply(v)

    def hold(self) -> None:
        with self._link.lock:
            v = self._v
            self._cmd = None
            self._hold_since_s = self._clock() if self._hold_since_s is None else self._hold_since_s
            if not v.landing:
                v.command((0.0, 0.0, 0.0), None)
            self._link.look_again()

    def status(self) -> VehicleStatus:
        if not self._connected:
            return VehicleStatus(LandedState.UNKNOWN, False, False, "disconnected", Authority.NONE)
        with self._link.lock:
            v = self._link.world.vehicles[self._name]
            if v.landing:
                state = LandedState.LANDING
            elif v.taking_off:
                state = LandedState.TAKING_OFF
            elif v.flying:
                state = LandedState.IN_AIR
            else:
                state = LandedState.ON_GROUND
            holding = self._cmd is None
            return VehicleStatus(state, v.armed, True, "hold" if holding and v.flying else str(state),
                                 Authority.OURS if v.armed else Authority.NONE, v.battery_pct)

    # ----------------------------------------------------------- the simulated autopilot side
    def _apply(self, v: SimVehicle) -> None:
        """Send the active set-point to the simulated autopilot (the link's lock is held)."""
        cmd = self._cmd
        if cmd is None:
            return
        # the native frame is the simulated autopilot's; the world integrates world-frame velocities
        vw = self._native.velocity_to_world((cmd.vx_mps, cmd.vy_mps, cmd.vz_mps))
        if self._link.options.control == "velocity":
            yaw_w = None if cmd.yaw_rad is None else self._native.yaw_to_world(cmd.yaw_rad)
            v.command(vw, yaw_w)
            self._sent = (cmd, v.commanded_mps, v.commanded_yaw_rad)
            return
        self._sent = None
        # body_rate: forward/left with the heading of *this* instant, and a yaw rate towards the set-point.
        # Both in the world frame (z up, yaw counter-clockwise): in a NED native frame (n, e) with a clockwise
        # yaw, world_to_body would give "right" for "left" and the yaw error would have the wrong sign.
        forward, left = world_to_body(vw[0], vw[1], v.yaw_rad)
        rate = 0.0
        if self._yaw_sp_native is not None:
            err = wrap_angle(self._native.yaw_to_world(self._yaw_sp_native) - v.yaw_rad)
            rate = max(-self.limits.max_yaw_rate_rad_s, min(self.limits.max_yaw_rate_rad_s, YAW_GAIN_PER_S * err))
        v.command_body(forward, left, vw[2], rate)

    def _before_step(self, now_s: float) -> None:
        """Watchdog and set-point stream, before every physics step (the link's lock is held)."""
        if not self._connected:
            return
        v = self._link.world.vehicles[self._name]
        cmd = self._cmd
        if cmd is not None and now_s >= cmd.valid_until_s:
            log.info("%s: command deadline passed: holding (link watchdog)", self.agent_id)
            self._cmd = None
            self._hold_since_s = cmd.valid_until_s
            v.command((0.0, 0.0, 0.0), None)
        elif cmd is not None:
            self._apply(v)
        elif v.body_mps is not None and not v.landing:
            v.command((0.0, 0.0, 0.0), None)
        land_after = self._link.context.land_after_s
        if (self._hold_since_s is not None and v.flying and not v.landing and not self._watchdog_landed
                and now_s - self._hold_since_s >= land_after):
            log.warning("%s: no command for %.1f s after the last deadline: landing (link watchdog)",
                        self.agent_id, now_s - self._hold_since_s)
            self._watchdog_landed = True
            v.landing = True

    def _resend_changes_nothing(self, now_s: float) -> bool:
        """:meth:`_before_step` at ``now_s`` would only send again the set-point the vehicle holds, the very one
        sent last (the same arrays, not equal ones: nothing was assigned since; the link's lock is held)."""
        sent, cmd = self._sent, self._cmd
        if sent is None or cmd is None or sent[0] is not cmd or self._hold_since_s is not None \
                or now_s >= cmd.valid_until_s or not self._connected:
            return False
        v = self._link.world.vehicles[self._name]
        return (v.commanded_mps is sent[1] and v.commanded_yaw_rad is sent[2] and v.body_mps is None
                and v.yaw_rate_rad_s == 0.0)

    def _due_s(self) -> float:
        """The earliest instant [s, host clock] at which :meth:`_before_step` may do more than send again the
        set-point it sent last (a command's deadline, the land-after-hold timer; the link's lock is held)."""
        if not self._connected:
            return math.inf
        due = math.inf if self._cmd is None else self._cmd.valid_until_s
        if self._hold_since_s is not None and not self._watchdog_landed:
            v = self._link.world.vehicles[self._name]
            if v.flying and not v.landing:  # (a change of these is an assignment: the link looks again then)
                t = self._hold_since_s + self._link.context.land_after_s
                due = min(due, t - 1e-6 * (1.0 + abs(t)))  # before the exact test (now - since >= land_after)
        return due

    def _measure(self) -> tuple[Odometry, list[RangeReading]] | None:
        """This tick's odometry [native frame] and ranges (the link's lock is held)."""
        if not self._connected:
            return None
        w = self._link.world
        v = w.vehicles[self._name]
        t = self._clock()
        p = self._native.position_to_vehicle((float(v.position_m[0]), float(v.position_m[1]),
                                              float(v.position_m[2])))
        vel = self._native.velocity_to_vehicle((float(v.velocity_mps[0]), float(v.velocity_mps[1]),
                                                float(v.velocity_mps[2])))
        odom = Odometry(t_s=t, position_m=p, yaw_rad=self._native.yaw_to_vehicle(float(v.yaw_rad)),
                        velocity_mps=vel, position_sigma_m=0.0, position_source="simulation", tick=w.tick)
        rngs = [RangeReading(t_s=t, target_id=s.target_id, range_m=s.range_m, sigma_m=s.sigma_m, tick=s.tick)
                for s in w.sense(self._name) if s.range_m is not None]
        return odom, rngs


class SitlLink(Link):
    """``sitl://``: vehicles of the SITL world in ``context.resources["sitl_world"]``."""

    scheme = "sitl"
    Options = SitlLinkOptions
    VehicleOptions = SitlVehicleOptions

    def __init__(self, uri: str, options: SitlLinkOptions, context: LinkContext) -> None:
        super().__init__(uri, options, context)
        self.lock = threading.RLock()
        self._open = False
        self._world: SimWorld | None = None
        self._assigned: deque[str] | None = None
        """The world's queue of the vehicles assigned to (:meth:`SimWorld.watch_assignments`)."""
        self._next_due_s = -math.inf
        """No vehicle of this link has a deadline or a timer before this [s, host clock] (it may be earlier)."""
        self._by_name: dict[str, list[SitlVehicle]] = {}
        self._alike: tuple[int, bool] | None = None

    @property
    def world_or_none(self) -> SimWorld | None:
        return self._world

    @property
    def world(self) -> SimWorld:
        if self._world is None:
            raise DriverError(f"{self.uri}: link not open")
        return self._world

    def add_vehicle(self, agent_id: str, options: Any, limits: VehicleLimits) -> SitlVehicle:
        opts = options if isinstance(options, SitlVehicleOptions) else SitlVehicleOptions(**(options or {}))
        veh = SitlVehicle(self, agent_id, opts, limits)
        self.vehicles[agent_id] = veh
        return veh

    def open(self, timeout_s: float) -> None:
        if self._open:
            return
        world = self.context.resources.get("sitl_world")
        if not isinstance(world, SimWorld):
            raise DriverError(f"{self.uri}: no SITL world to attach to (the sitl:// link runs inside a process "
                              "that simulates the world: groundstation fly / --sitl / sim)")
        self._world = world
        self._assigned = world.watch_assignments()
        self._next_due_s = -math.inf
        world.before_substep.append(self._before_substep)
        world.tick_listeners.append(self._on_tick)
        self._open = True

    def close(self) -> None:
        if not self._open or self._world is None:
            return
        for lst, fn in ((self._world.before_substep, self._before_substep),
                        (self._world.tick_listeners, self._on_tick)):
            if fn in lst:
                lst.remove(fn)
        for v in self.vehicles.values():
            v._connected = False
        self._open = False

    def look_again(self) -> None:
        """A vehicle's command, hold or watchdog state changed: every vehicle's step runs before the next physics
        step (the lock is held)."""
        self._next_due_s = -math.inf

    def due_by(self, t_s: float) -> None:
        """A vehicle has a deadline at ``t_s`` [s, host clock] (the lock is held)."""
        self._next_due_s = min(self._next_due_s, t_s)

    def _before_substep(self) -> None:
        """Every vehicle's :meth:`SitlVehicle._before_step`, or (``velocity`` control, in a world that reports
        assignments) only those of the vehicles something was assigned to since, while no deadline or timer is
        due: the others' step would send the very set-point they hold again, which changes nothing."""
        now = self.context.clock()
        with self.lock:
            world, queue = self._world, self._assigned
            if (self.options.control != "velocity" or world is None or queue is None
                    or not world.tracks_assignments or now >= self._next_due_s
                    or len(queue) == queue.maxlen):  # (a full queue may have lost some: look at everyone)
                due = math.inf
                for v in self.vehicles.values():
                    v._before_step(now)
                    due = min(due, v._due_s())
                self._next_due_s = due
                if queue is not None:
                    queue.clear()
                return
            if not queue:
                return
            names = set()
            while queue:
                names.add(queue.popleft())
            if len(self._by_name) != len(self.vehicles):
                self._by_name = {}
                for v in self.vehicles.values():
                    self._by_name.setdefault(v._name, []).append(v)
            due = self._next_due_s
            for name in names:
                for v in self._by_name.get(name, ()):
                    if not v._resend_changes_nothing(now):  # (a command that came since was sent as it came)
                        v._before_step(now)
                    due = min(due, v._due_s())
            self._next_due_s = due
            queue.clear()  # (what the steps just now assigned: what they sent)

    def _on_tick(self) -> None:
        push = getattr(self.context.sink, "telemetry_tick", None)
        if push is not None and self._measures_alike():
            self._on_tick_at_once(push)
            return
        with self.lock:
            measured = [(aid, v._measure()) for aid, v in self.vehicles.items()]
        sink = self.context.sink
        # ranges first: a real-time service steps once every agent's new odometry is in, and by then
        # this tick's ranges must be there too (one subscriber sees one session's samples in order)
        for aid, m in measured:
            if m is not None and m[1]:
                sink.ranges(aid, m[1])
        for aid, m in measured:
            if m is not None:
                sink.odometry(aid, m[0])

    def _measures_alike(self) -> bool:
        """Every vehicle measures as :meth:`SitlVehicle._measure` does (not a subclass that measures otherwise)."""
        n = len(self.vehicles)
        if self._alike is None or self._alike[0] != n:
            self._alike = (n, all(type(v)._measure is SitlVehicle._measure for v in self.vehicles.values()))
        return self._alike[1]

    def _on_tick_at_once(self, push: Any) -> None:
        """:meth:`_on_tick` for the whole link at once: what every vehicle's :meth:`SitlVehicle._measure` gives,
        pushed in one :meth:`DriverHost.telemetry_tick` (ranges first, then odometry, as one by one). One clock
        reading stamps the tick (one by one, each vehicle read the clock: the same instant on the world's clock,
        microseconds apart on a wall clock)."""
        with self.lock:
            w = self.world
            vs = [v for v in self.vehicles.values() if v._connected]
            if not vs:
                return
            names = [v._name for v in vs]
            t = self.context.clock()
            pos, vel, yaw = w.kinematics(names)
            pos_l, vel_l = pos.tolist(), vel.tolist()
            if all(v._native.is_identity for v in vs):  # (the frames' methods give these floats as they are)
                yaw_l = [wrap_angle(float(y)) for y in yaw]
            else:
                yaw_l = [v._native.yaw_to_vehicle(float(y)) for v, y in zip(vs, yaw, strict=True)]
                for j, v in enumerate(vs):
                    if not v._native.is_identity:
                        pos_l[j] = list(v._native.position_to_vehicle(tuple(pos_l[j])))
                        vel_l[j] = list(v._native.velocity_to_vehicle(tuple(vel_l[j])))
            ranges = w.sense_many(names)
            tick, sigma = w.tick, w.range_noise_m
        ids = [v.agent_id for v in vs]
        n = len(ids)
        flush = getattr(self.context.sink, "flush_telemetry", None)
        if n <= TICK_CHUNK_AGENTS or flush is None:
            push(t, ids, pos_l, yaw_l, vel_l, ranges, sigma, tick, 0.0, "simulation")
            return
        # a large link's tick in slices of agents, each slice's batch sent as soon as it is built (its ranges,
        # then its odometry): a receiver in another process decodes and applies the first slices while the
        # rest is built (at 1000 agents the whole tick took ~10 ms to build before its first byte went out)
        who, tids, rngs = ranges
        for a0 in range(0, n, TICK_CHUNK_AGENTS):
            a1 = min(n, a0 + TICK_CHUNK_AGENTS)
            r0, r1 = bisect.bisect_left(who, a0), bisect.bisect_left(who, a1)  # (who: non-decreasing)
            push(t, ids[a0:a1], pos_l[a0:a1], yaw_l[a0:a1], vel_l[a0:a1],
                 ([i - a0 for i in who[r0:r1]], tids[r0:r1], rngs[r0:r1]), sigma, tick, 0.0, "simulation")
            if a1 < n:
                flush()  # (the last slice goes with whatever flushes the tick: the lockstep clock names it)


register_link("sitl")(SitlLink)
