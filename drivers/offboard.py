"""The set-point half that both MAVLink drivers share: PX4 offboard / ArduPilot GUIDED velocity commands.

``drivers/mavlink.py`` (pymavlink) and ``drivers/px4_mavsdk.py`` (MAVSDK) differ in how they talk to the
autopilot, not in what a command, a hold or the reported status mean. The state machine of a vehicle's
set-points, :class:`OffboardState`, and the three contract calls that only read and write it live here:

- :meth:`OffboardSetpointVehicle.command`: a finite velocity (native frame, m/s) and yaw (rad), clamped to the
  vehicle's limits, flown only while the vehicle is ``ACTIVE`` (ours, in offboard or GUIDED); it is stored
  for the link's set-point stream, which re-sends it until its deadline and then holds (the link's watchdog);
- :meth:`~OffboardSetpointVehicle.hold`: a zero-velocity set-point from now on (its start time kept for the
  watchdog's landing);
- :meth:`~OffboardSetpointVehicle.status`: landed state, armed, link health (telemetry seen within
  :attr:`~OffboardSetpointVehicle.telemetry_lost_s`), mode (``" (hold)"`` appended while held) and authority
  (``PILOT`` once the vehicle was lost to us, ``NONE`` when disarmed or silent).

A driver's vehicle class subclasses :class:`OffboardSetpointVehicle` and provides the attributes listed on it;
everything runs under the link's lock (``_link.lock``), and ``_link.kick()`` wakes the link's stream thread.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from groundstation.drivers.base import (
    Authority,
    DriverError,
    LandedState,
    Vehicle,
    VehicleLimits,
    VehicleStatus,
    VelocityCommand,
)


class OffboardState:
    """A vehicle's set-point state: not ours yet, entering, flown by us, landing, or lost to us (until resumed)."""

    IDLE, ENTERING, ACTIVE, LANDING, LOST = "idle", "entering", "active", "landing", "lost"


class OffboardSetpointVehicle(Vehicle):
    """``command``, ``hold`` and ``status`` of a vehicle flown by a streamed velocity set-point.

    The subclass provides: ``_link`` (with ``lock``, ``kick()``, ``is_open`` and ``context.clock``),
    ``limits``, ``_state`` (an :class:`OffboardState` value), ``_cmd``, ``_hold_since_s``, ``_yaw_sp``,
    ``_landed``, ``_battery_pct``, ``_detail``, ``_connected``, the ``mode`` and ``armed`` properties,
    ``_need()``, ``_name()`` and :meth:`_telemetry_wall_s_last` (when the autopilot was last heard from, on
    the wall clock ``time.monotonic``).
    """

    telemetry_lost_s: float = 3.0
    """No telemetry for this long [s]: ``link_ok`` is false and the authority ``NONE``."""

    _link: Any
    limits: VehicleLimits
    _state: str
    _cmd: VelocityCommand | None
    _hold_since_s: float | None
    _yaw_sp: float | None
    _landed: LandedState
    _battery_pct: float | None
    _detail: Any
    _connected: bool
    _z_ned: float

    def _need(self) -> None:  # pragma: no cover - every subclass has its own
        raise NotImplementedError

    def _name(self) -> str:  # pragma: no cover - every subclass has its own
        raise NotImplementedError

    def _telemetry_wall_s_last(self) -> float | None:
        """When the autopilot was last heard from [s, ``time.monotonic``], or None."""
        raise NotImplementedError  # pragma: no cover - every subclass has its own

    @property
    def mode(self) -> str:  # pragma: no cover - every subclass has its own
        raise NotImplementedError

    @property
    def armed(self) -> bool:  # pragma: no cover - every subclass has its own
        raise NotImplementedError

    def _takeoff_done(self, altitude_m: float, commanded_wall_s: float) -> Callable[[], bool]:
        """The test that a PX4 take-off commanded at ``commanded_wall_s`` [s, ``time.monotonic``] is done: in the
        air (not landing) at ``altitude_m`` less 0.1 m of local height, or loitering after AUTO_TAKEOFF above half of
        it. PX4 climbs to MIS_TAKEOFF_ALT above home, but SIH's local z = 0 sits off the ground by a different amount
        each boot (-0.66 to +0.55 m measured over 28 boots), so a vehicle hovering done can read under the altitude."""
        seen_takeoff = [False]

        def done() -> bool:
            if self.mode == "auto.takeoff":
                seen_takeoff[0] = True
            if self._landed is not LandedState.IN_AIR or self.mode == "auto.land":
                return False
            up = -self._z_ned
            return up >= altitude_m - 0.1 or (up >= 0.5 * altitude_m and self.mode == "auto.loiter"
                                              and (seen_takeoff[0] or time.monotonic() - commanded_wall_s > 3.0))

        return done

    def command(self, cmd: VelocityCommand) -> None:
        self._need()
        if not all(math.isfinite(c) for c in (cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.valid_until_s)):
            raise DriverError(f"{self._name()}: non-finite command {cmd}")
        if cmd.yaw_rad is not None and not math.isfinite(cmd.yaw_rad):
            raise DriverError(f"{self._name()}: non-finite yaw {cmd.yaw_rad}")
        vx, vy, vz = self.limits.clamp(cmd.vx_mps, cmd.vy_mps, cmd.vz_mps)
        with self._link.lock:
            if self._state != OffboardState.ACTIVE:
                return  # landing, on the ground, or lost to us: not flown
            self._cmd = VelocityCommand(vx, vy, vz, cmd.yaw_rad, cmd.valid_until_s)
            self._hold_since_s = None
            if cmd.yaw_rad is not None:
                self._yaw_sp = cmd.yaw_rad
            self._link.kick()

    def hold(self) -> None:
        self._need()
        with self._link.lock:
            self._cmd = None
            if self._state == OffboardState.ACTIVE:
                if self._hold_since_s is None:
                    self._hold_since_s = self._link.context.clock()
                self._link.kick()

    def status(self) -> VehicleStatus:
        if not self._connected or not self._link.is_open:
            return VehicleStatus(LandedState.UNKNOWN, False, False, "disconnected", Authority.NONE)
        with self._link.lock:
            seen = self._telemetry_wall_s_last()
            ok = seen is not None and time.monotonic() - seen < self.telemetry_lost_s
            armed = self.armed
            if not ok or not armed:
                auth = Authority.NONE
            elif self._state == OffboardState.LOST:
                auth = Authority.PILOT
            else:
                auth = Authority.OURS
            mode = self.mode
            landed = self._landed
            if self._state == OffboardState.LANDING and landed in (LandedState.IN_AIR, LandedState.TAKING_OFF):
                landed = LandedState.LANDING  # we commanded it; the autopilot's landed state follows within a sample
            if self._state == OffboardState.ACTIVE and self._cmd is None:
                mode = f"{mode} (hold)"
            return VehicleStatus(landed, armed, ok, mode, auth, self._battery_pct, (), self._detail)


RATE_CHECK_WINDOWS_S = (0.3, 1.0)
"""The windows of :func:`measured_rate_hz` [s]: a quick look, then, only when it falls short, a longer one."""


def measured_rate_hz(count: Callable[[], int], want_hz: float, deadline_s: float,
                     clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> float:
    """The rate [Hz] at which a telemetry counter (``count()``, read under the caller's lock) grows: over
    :data:`RATE_CHECK_WINDOWS_S`'s first window (at least 0.1 s, cut to ``deadline_s`` on ``clock``), and when
    that falls short of ``want_hz``, over the second one too (if the deadline leaves room) and that figure. A link
    at its rate passes in the first window; one whose first window caught a burst of late callbacks (a busy
    machine, Python's GIL behind another thread) is judged over a second, not failed on 0.3 s of jitter."""
    hz = 0.0
    for i, window_s in enumerate(RATE_CHECK_WINDOWS_S):
        left_s = deadline_s - clock()
        if i and left_s < window_s:
            break
        n0, t0 = count(), clock()
        sleep(min(window_s, max(0.1, left_s)))
        hz = (count() - n0) / max(clock() - t0, 1e-9)
        if hz >= want_hz:
            break
    return hz
