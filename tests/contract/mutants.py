"""Deliberately wrong drivers: the contract suite must catch every one (``test_mutants_are_caught.py``).

Each mutant is the SITL driver (``drivers/sitl.py``) wrong in exactly one way, the way a real driver
goes wrong: a sign, a unit, a stale heading, the wrong clock, a missing clamp, a missing watchdog,
a state reported from what was asked rather than from what happened. Each is built on the shipped
SITL factory (``factories.SITL_SHAPES``) whose configuration can show the fault (a body-frame fault on
a ``body_rate`` link, a frame fault on the NED one, an early take-off return on a link whose climb
takes time), and names the contract tests that must catch it (``Mutant.caught_by``).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, replace
from typing import Any

from contract.factories import Factory, sitl_factory
from groundstation.core.frames import IDENTITY, world_to_body, wrap_angle
from groundstation.drivers.base import (
    DriverError,
    LandedState,
    Odometry,
    RangeReading,
    VehicleLimits,
    VehicleStatus,
    VelocityCommand,
)
from groundstation.drivers.sitl import YAW_GAIN_PER_S, SitlLink, SitlVehicle, SitlVehicleOptions
from groundstation.sitl.world import SimVehicle

Measured = tuple[Odometry, list[RangeReading]] | None


def link_of(vehicle_cls: type[SitlVehicle], base: type[SitlLink] = SitlLink) -> type[SitlLink]:
    """A ``sitl://`` link class whose vehicles are ``vehicle_cls``."""

    class MutantLink(base):  # type: ignore[valid-type, misc]
        def add_vehicle(self, agent_id: str, options: Any, limits: VehicleLimits) -> SitlVehicle:
            opts = options if isinstance(options, SitlVehicleOptions) else SitlVehicleOptions(**(options or {}))
            veh = vehicle_cls(self, agent_id, opts, limits)
            self.vehicles[agent_id] = veh
            return veh

    MutantLink.__name__ = f"LinkOf{vehicle_cls.__name__}"
    return MutantLink


# --------------------------------------------------------------------------- frames and units


class YawClockwise(SitlVehicle):
    """Yaw clockwise: reports the heading negated and takes heading set-points negated (consistent with itself)."""

    def command(self, cmd: VelocityCommand) -> None:
        super().command(cmd if cmd.yaw_rad is None else replace(cmd, yaw_rad=-cmd.yaw_rad))

    def _measure(self) -> Measured:
        m = super()._measure()
        return None if m is None else (replace(m[0], yaw_rad=-m[0].yaw_rad), m[1])


class YawDegrees(SitlVehicle):
    """Yaw in degrees: reports degrees and reads set-points as degrees."""

    def command(self, cmd: VelocityCommand) -> None:
        super().command(cmd if cmd.yaw_rad is None else replace(cmd, yaw_rad=math.radians(cmd.yaw_rad)))

    def _measure(self) -> Measured:
        m = super()._measure()
        return None if m is None else (replace(m[0], yaw_rad=math.degrees(m[0].yaw_rad)), m[1])


class YawIgnored(SitlVehicle):
    """Heading set-points are dropped: the vehicle never turns."""

    def command(self, cmd: VelocityCommand) -> None:
        super().command(replace(cmd, yaw_rad=None))


class TakeoffHeadingBody(SitlVehicle):
    """Body-frame conversion with the heading at take-off instead of the current one (on a ``body_rate`` link)."""

    _takeoff_yaw: float = math.pi / 2

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        with self._link.lock:
            self._takeoff_yaw = float(self._v.yaw_rad)
        super().takeoff(altitude_m, timeout_s)

    def _apply(self, v: SimVehicle) -> None:
        cmd = self._cmd
        if cmd is None:
            return
        vw = self._native.velocity_to_world((cmd.vx_mps, cmd.vy_mps, cmd.vz_mps))
        forward, left = world_to_body(vw[0], vw[1], self._takeoff_yaw)  # the bug: a stale heading
        rate = 0.0
        if self._yaw_sp_native is not None:
            err = wrap_angle(self._native.yaw_to_world(self._yaw_sp_native) - v.yaw_rad)
            rate = max(-self.limits.max_yaw_rate_rad_s, min(self.limits.max_yaw_rate_rad_s, YAW_GAIN_PER_S * err))
        v.command_body(forward, left, vw[2], rate)


class NedReportedAsEnu(SitlVehicle):
    """Native NED, but odometry reported without the conversion (world ENU numbers, as if native were ENU)."""

    def _measure(self) -> Measured:
        native, self._native = self._native, IDENTITY
        try:
            return super()._measure()
        finally:
            self._native = native


class NedCommandsAsEnu(SitlVehicle):
    """Native NED odometry is right, but set-points are flown as if they were ENU (no conversion on the way in)."""

    def _apply(self, v: SimVehicle) -> None:
        native, self._native = self._native, IDENTITY
        try:
            super()._apply(v)
        finally:
            self._native = native


# --------------------------------------------------------------------------- telemetry


class WallClockStamps(SitlVehicle):
    """Odometry stamped with ``time.time()`` instead of the host clock."""

    def _measure(self) -> Measured:
        m = super()._measure()
        return None if m is None else (replace(m[0], t_s=time.time()), m[1])


class OdometryOneTickLate(SitlVehicle):
    """Pushes the previous tick's pose stamped as measured now (a stamp taken on receipt, not at measurement)."""

    _prev: Odometry | None = None

    def _measure(self) -> Measured:
        m = super()._measure()
        if m is None:
            return None
        prev, self._prev = self._prev, m[0]
        late = m[0] if prev is None else replace(prev, t_s=m[0].t_s, tick=m[0].tick)
        return late, m[1]


class OdometryVelocityZero(SitlVehicle):
    """Odometry carries no velocity (zeros) even while the vehicle moves."""

    def _measure(self) -> Measured:
        m = super()._measure()
        return None if m is None else (replace(m[0], velocity_mps=(0.0, 0.0, 0.0)), m[1])


class FirstVehicleOdometryLink(SitlLink):
    """Every vehicle of the link reports the first vehicle's odometry (a demultiplexing bug)."""

    def _on_tick(self) -> None:
        with self.lock:
            measured = [(aid, v._measure()) for aid, v in self.vehicles.items()]  # type: ignore[attr-defined]
        first = next((m[0] for _, m in measured if m is not None), None)
        for aid, m in measured:
            if m is not None and first is not None:
                self.context.sink.odometry(aid, first)
                if m[1]:
                    self.context.sink.ranges(aid, m[1])


class RangesInCentimetres(SitlVehicle):
    """Ranges in centimetres."""

    def _measure(self) -> Measured:
        m = super()._measure()
        if m is None:
            return None
        return m[0], [replace(r, range_m=100.0 * r.range_m, sigma_m=100.0 * r.sigma_m) for r in m[1]]


class RangesToTheWrongTarget(SitlVehicle):
    """Each range is labelled with another target's id."""

    def _measure(self) -> Measured:
        m = super()._measure()
        if m is None:
            return None
        ids = sorted({r.target_id for r in m[1]})
        other = {a: ids[(i + 1) % len(ids)] for i, a in enumerate(ids)}
        return m[0], [replace(r, target_id=other[r.target_id]) for r in m[1]]


# --------------------------------------------------------------------------- control


class NoSpeedClamp(SitlVehicle):
    """Refuses non-finite input but never clamps to its limits."""

    def command(self, cmd: VelocityCommand) -> None:
        if not all(math.isfinite(c) for c in (cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.valid_until_s)):
            raise DriverError(f"{self.agent_id}: non-finite command {cmd}")
        if cmd.yaw_rad is not None and not math.isfinite(cmd.yaw_rad):
            raise DriverError(f"{self.agent_id}: non-finite yaw {cmd.yaw_rad}")
        with self._link.lock:
            v = self._v
            if v.landing or not v.flying:
                return
            self._cmd, self._hold_since_s = cmd, None
            if cmd.yaw_rad is not None:
                self._yaw_sp_native = cmd.yaw_rad
            self._apply(v)


class AcceptsNonFinite(SitlVehicle):
    """Passes NaN and infinity through to the autopilot instead of refusing them."""

    def command(self, cmd: VelocityCommand) -> None:
        if all(math.isfinite(c) for c in (cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.valid_until_s)) and (
                cmd.yaw_rad is None or math.isfinite(cmd.yaw_rad)):
            super().command(cmd)
            return
        with self._link.lock:
            v = self._v
            if v.flying and not v.landing:
                self._cmd, self._hold_since_s = cmd, None
                self._apply(v)


class HoldIgnored(SitlVehicle):
    """``hold`` does nothing: the last command is flown until its deadline."""

    def hold(self) -> None:
        self._v  # noqa: B018 - still raises before connect


class NoWatchdog(SitlVehicle):
    """Ignores the command deadline: a command is flown until the next one (no hold, no landing)."""

    def _before_step(self, now_s: float) -> None:
        if self._connected and self._cmd is not None:
            self._apply(self._link.world.vehicles[self._name])


class WatchdogNeverLands(SitlVehicle):
    """Holds at the deadline, but never lands however long no command comes."""

    def _before_step(self, now_s: float) -> None:
        self._watchdog_landed = True  # "already landed it": the landing is never started
        super()._before_step(now_s)


class WatchdogLandsAtOnce(SitlVehicle):
    """Lands at the deadline instead of holding for ``land_after_s`` first."""

    def _before_step(self, now_s: float) -> None:
        cmd = self._cmd
        super()._before_step(now_s)
        if cmd is not None and self._cmd is None and self._connected:
            v = self._link.world.vehicles[self._name]
            if v.flying and not v.landing:
                v.landing = True
                self._watchdog_landed = True


class CommandCancelsLanding(SitlVehicle):
    """A velocity command during a landing cancels the landing and flies it."""

    def command(self, cmd: VelocityCommand) -> None:
        with self._link.lock:
            v = self._v
            if v.landing:
                v.landing = False
        super().command(cmd)


# --------------------------------------------------------------------------- lifecycle and status


class TakeoffReturnsEarly(SitlVehicle):
    """``takeoff`` starts the climb and returns at once, before the vehicle is in the air at the altitude."""

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        try:
            super().takeoff(altitude_m, 0.0)
        except DriverError as exc:
            if "did not finish" not in str(exc):
                raise
            with self._link.lock:
                self._hold_since_s = self._clock()  # (its watchdog timer starts, as after a finished take-off)


class TakeoffToWorldAltitude(SitlVehicle):
    """Climbs to ``altitude_m`` as a world z, not as a height above its native frame's origin (on a link whose
    native origin is off the ground)."""

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        super().takeoff(altitude_m - self._native.params.origin_m[2], timeout_s)


class WatchdogNeedsAFirstCommand(SitlVehicle):
    """The watchdog only runs once a command came: a vehicle never commanded after take-off hovers forever."""

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        super().takeoff(altitude_m, timeout_s)
        with self._link.lock:
            self._hold_since_s = None


class TakeoffOneAtATime(SitlVehicle):
    """Take-offs on one link go one after the other (the link serializes its lifecycle requests)."""

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        lock = self._link.__dict__.setdefault("_takeoff_lock", threading.Lock())
        with lock:
            super().takeoff(altitude_m, timeout_s)


class InAirAfterLanding(SitlVehicle):
    """Reports ``in_air`` once on the ground again after a flight (a state that only take-off updates)."""

    _flown = False

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        super().takeoff(altitude_m, timeout_s)
        self._flown = True

    def status(self) -> VehicleStatus:
        st = super().status()
        if self._flown and st.landed_state is LandedState.ON_GROUND:
            return replace(st, landed_state=LandedState.IN_AIR)
        return st


class OnGroundWhileLanding(SitlVehicle):
    """Reports ``on_ground`` as soon as it is told to land, while it is still coming down."""

    def status(self) -> VehicleStatus:
        st = super().status()
        return replace(st, landed_state=LandedState.ON_GROUND) if st.landed_state is LandedState.LANDING else st


class LandNotIdempotent(SitlVehicle):
    """A second ``land`` (landing already, or on the ground) raises."""

    def land(self) -> None:
        v = self._v
        if v.landing or not v.flying:
            raise DriverError(f"{self.agent_id}: already landing / landed")
        super().land()


class LandBlocks(SitlVehicle):
    """``land`` waits for the vehicle to come down (up to 0.3 s of wall time) instead of returning at once."""

    def land(self) -> None:
        super().land()
        deadline = time.monotonic() + 0.3
        while time.monotonic() < deadline:
            with self._link.lock:
                if not self._v.flying:
                    return
            time.sleep(0.01)


class CloseNotIdempotentLink(SitlLink):
    """Closing the link twice raises."""

    _closed_once = False

    def close(self) -> None:
        if self._closed_once:
            raise DriverError(f"{self.uri}: already closed")
        self._closed_once = True
        super().close()


# --------------------------------------------------------------------------- the registry


@dataclass(frozen=True)
class Mutant:
    """A wrong driver: its factory and what is wrong with it."""

    factory: Factory
    what: str
    caught_by: tuple[str, ...] = ()
    """Contract tests (function names) that must fail for it (the meta-test checks them)."""


def _m(base: str, cls: type[SitlVehicle] | type[SitlLink], *caught_by: str) -> Mutant:
    """The mutant ``cls`` (a vehicle or a link class) on a link shaped as the shipped factory ``base``."""
    link_cls = cls if issubclass(cls, SitlLink) else link_of(cls)
    what = " ".join((cls.__doc__ or cls.__name__).split("\n\n")[0].split())
    return Mutant(sitl_factory(base, link_cls), f"{what} [{base}]", tuple(f"test_{t}" for t in caught_by))


# the test names below leave out their "test_" prefix
MUTANTS: dict[str, Mutant] = {f"mutant_{name}": m for name, m in {
    # the list: each passed all of the v1 suite
    "yaw_clockwise": _m("sitl", YawClockwise, "a_yaw_set_point_is_reached_and_none_keeps_the_heading",
                        "each_vehicle_reports_its_own_world_pose"),
    "yaw_degrees": _m("sitl", YawDegrees, "a_yaw_set_point_is_reached_and_none_keeps_the_heading",
                      "each_vehicle_reports_its_own_world_pose"),
    "body_takeoff_heading": _m("sitl_body", TakeoffHeadingBody, "the_direction_is_right_at_any_heading",
                               "the_direction_is_right_while_turning"),
    "wall_clock_stamps": _m("sitl", WallClockStamps, "telemetry_is_stamped_with_the_host_clock_at_measurement"),
    "no_speed_clamp": _m("sitl", NoSpeedClamp, "the_speed_is_clamped_to_the_vehicles_limits"),
    "first_vehicle_odometry": _m("sitl", FirstVehicleOdometryLink, "each_vehicle_reports_its_own_world_pose",
                                 "velocity_moves_each_vehicle_in_its_commanded_world_direction",
                                 "the_host_publishes_what_the_vehicles_push_in_the_world_frame"),
    "ned_unconverted": _m("sitl_ned", NedReportedAsEnu, "each_vehicle_reports_its_own_world_pose",
                          "the_host_publishes_what_the_vehicles_push_in_the_world_frame"),
    # added
    "ned_commands_unconverted": _m("sitl_ned", NedCommandsAsEnu,
                                   "velocity_moves_each_vehicle_in_its_commanded_world_direction",
                                   "a_yaw_set_point_is_reached_and_none_keeps_the_heading"),
    "yaw_ignored": _m("sitl_body", YawIgnored, "a_yaw_set_point_is_reached_and_none_keeps_the_heading"),
    "odometry_one_tick_late": _m("sitl", OdometryOneTickLate,
                                 "velocity_moves_each_vehicle_in_its_commanded_world_direction"),
    "odometry_velocity_zero": _m("sitl_lagged", OdometryVelocityZero,
                                 "velocity_moves_each_vehicle_in_its_commanded_world_direction"),
    "ranges_centimetres": _m("sitl", RangesInCentimetres, "ranges_are_the_true_distances_to_the_targets_they_name"),
    "ranges_wrong_target": _m("sitl", RangesToTheWrongTarget, "ranges_are_the_true_distances_to_the_targets_they_name"),
    "accepts_non_finite": _m("sitl", AcceptsNonFinite, "a_non_finite_command_raises_driver_error_and_changes_nothing"),
    "hold_ignored": _m("sitl_lagged", HoldIgnored, "hold_stops_the_vehicle_at_once_and_it_hovers",
                       "losing_the_service_holds_at_once_then_lands"),
    "no_watchdog": _m("sitl", NoWatchdog, "a_command_stops_at_its_deadline_with_no_further_call",
                      "a_command_stops_at_its_deadline_even_if_the_host_loop_does_not_run",
                      "a_stalled_host_cannot_keep_a_vehicle_flying",
                      "the_watchdog_lands_land_after_s_after_the_deadline"),
    "watchdog_never_lands": _m("sitl", WatchdogNeverLands, "the_watchdog_lands_land_after_s_after_the_deadline"),
    "watchdog_needs_a_first_command": _m("sitl_lagged", WatchdogNeedsAFirstCommand,
                                         "the_watchdog_lands_land_after_s_after_take_off_if_no_command_comes"),
    "watchdog_lands_at_once": _m("sitl", WatchdogLandsAtOnce, "the_watchdog_lands_land_after_s_after_the_deadline",
                                 "a_command_stops_at_its_deadline_with_no_further_call"),
    "command_cancels_landing": _m("sitl", CommandCancelsLanding, "a_command_during_landing_does_not_stop_the_landing"),
    "takeoff_returns_early": _m("sitl_lagged", TakeoffReturnsEarly, "takeoff_returns_in_the_air_at_the_altitude",
                                "takeoff_all_and_land_all_run_every_vehicle_at_once"),
    "takeoff_to_world_altitude": _m("sitl_ned", TakeoffToWorldAltitude, "takeoff_returns_in_the_air_at_the_altitude",
                                    "takeoff_all_and_land_all_run_every_vehicle_at_once"),
    "takeoff_one_at_a_time": _m("sitl_body", TakeoffOneAtATime, "takeoff_all_and_land_all_run_every_vehicle_at_once"),
    "in_air_after_landing": _m("sitl", InAirAfterLanding, "land_returns_at_once_is_idempotent_and_lands_where_it_is",
                               "takeoff_all_and_land_all_run_every_vehicle_at_once"),
    "on_ground_while_landing": _m("sitl", OnGroundWhileLanding,
                                  "land_returns_at_once_is_idempotent_and_lands_where_it_is",
                                  "shutdown_with_wait_returns_once_every_vehicle_is_down"),
    "land_not_idempotent": _m("sitl", LandNotIdempotent, "land_returns_at_once_is_idempotent_and_lands_where_it_is"),
    "land_blocks": _m("sitl", LandBlocks, "land_returns_at_once_is_idempotent_and_lands_where_it_is"),
    "close_not_idempotent": _m("sitl", CloseNotIdempotentLink, "link_close_is_idempotent_and_ends_the_vehicles"),
}.items()}
"""Every wrong driver, by factory name (``mutant_<what>``)."""
