"""The MAVSDK link (``px4+mavsdk://<MAVSDK connection URL>``): PX4 vehicles through MAVSDK-Python 4.x.

``mavsdk`` 4.x is libmavsdk in-process (ctypes; no ``mavsdk_server``). Its asyncio API
(``mavsdk.asyncio``) runs here on an event loop of the link's own thread (:meth:`Px4MavsdkLink.open`
starts it, :meth:`Px4MavsdkLink.close` stops it); the host's threads never wait on it, except in
the lifecycle calls, up to the ``timeout_s`` they are given.

URI forms (the part after ``px4+mavsdk://`` is handed to MAVSDK's ``add_any_connection`` as is):

- ``px4+mavsdk://udpin://<host>:<port>``: listen on UDP ``<host>:<port>`` (PX4 SITL instance ``i``
  sends its offboard/API link to ``127.0.0.1:14540+i``); several vehicles sending there are told
  apart by system id;
- ``px4+mavsdk://udpout://<host>:<port>``: send to a vehicle listening there;
- ``px4+mavsdk://tcpout://<host>:<port>`` (connect to it), ``px4+mavsdk://tcpin://<host>:<port>`` (listen);
- ``px4+mavsdk://serial://<device>:<baud>`` (e.g. ``serial:///dev/ttyACM0:57600``) and
  ``serial_flowcontrol://<device>:<baud>``.

One link is one MAVSDK instance (our identity: ``gcs_system_id`` / ``gcs_component_id``) with one
connection, serving every vehicle (``[[agents]] vehicle.system_id``) MAVSDK discovers on it.

Telemetry (MAVSDK's telemetry plugin, rates asked with its ``set_rate_*``): odometry from
``position_velocity_ned`` (LOCAL_POSITION_NED: the vehicle's local NED frame) with the yaw of
``attitude_euler`` (clockwise from north, radians), as :mod:`groundstation.drivers.mavlink` gives
them; the host maps native -> world through the agent's ``frame`` (``convention = "ned"``,
``origin_m`` the vehicle's home in the world). MAVSDK drops LOCAL_POSITION_NED's ``time_boot_ms``,
so odometry is stamped with the host clock when it reaches the link's loop (a few ms after the
vehicle measured it on loopback). Status from ``flight_mode`` (the heartbeat), ``armed``,
``landed_state``, ``battery`` and ``health``.

Control: offboard velocity and yaw (``offboard.set_velocity_ned``). MAVSDK **re-sends the last
set-point at 20 Hz by itself**, so PX4's own offboard-loss failsafe never fires while this process
lives, whatever the service does. The link's watchdog (a task on its loop, woken at every command's
deadline and every ``1 / setpoint_rate_hz`` s) therefore owns the dead-man:

- the instant a command's deadline passes it sets a zero-velocity set-point (hold), which MAVSDK
  then re-sends;
- ``land_after_s`` after that deadline (or after take-off, or after a ``hold()`` with no deadline
  pending) it stops MAVSDK's set-point stream and commands a landing (``action.land``, re-sent
  until the vehicle is seen landing).

The stream is stopped by releasing MAVSDK's Offboard plugin (its destructor ends the 20 Hz
re-sending; measured here): ``offboard.stop()`` would also command HOLD, which would cancel a
landing or override a pilot's mode.

Offboard entry (``takeoff``, ``resume_offboard``): a zero set-point streamed first for
``offboard_prestream_s`` (``offboard.start()`` refuses without one, and PX4 refuses OFFBOARD without
a stream), then ``offboard.start()``, whose success only means a first COMMAND_ACK came (PX4 sends
ACCEPTED at once and the commander's real answer later): the entry counts only once the heartbeat's
flight mode (``telemetry.flight_mode``) reads OFFBOARD.

**No silent return to offboard.** PX4 goes back to OFFBOARD by itself when set-points resume after
an offboard loss (issue 8, measured). The link declares the vehicle *lost* and stops the set-point
stream (a zero set-point first) as soon as (a) its own loop had a gap of ``0.8 * COM_OF_LOSS_T`` (this
process stalled; PX4 may have fallen back, and MAVSDK resumes re-sending when the process does), or
(b) the heartbeat shows the vehicle out of OFFBOARD while we had it there (a failsafe, a pilot's
switch). A lost vehicle is PX4's (its failsafe, or the pilot): ``status().authority`` is ``pilot``,
velocity commands are ignored, and only :meth:`Px4MavsdkVehicle.resume_offboard` (an explicit
decision) flies it again.

Pre-flight: battery, heartbeat, MAVSDK's local-position health, the failsafe parameters of
:mod:`groundstation.drivers.px4_params` read with the param plugin (refused on unsafe values unless
``allow_unsafe_params``), and a unique system id: MAVSDK does not expose where a system's packets
come from, but it logs ``New system on: <address> (system ID: <n>)`` for every new source address,
and two addresses for one system id within the link's life (10 s memory) fail the check.

MAVSDK cannot sign MAVLink 2 packets: this link is unsigned (use the ``mavlink+udpin`` driver
where signing is needed).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

from groundstation.drivers.base import (
    Capabilities,
    DriverError,
    LandedState,
    Link,
    LinkContext,
    Odometry,
    PreflightCheck,
    RangeReading,
    VehicleLimits,
    VelocityCommand,
    YawControl,
)
from groundstation.drivers.offboard import OffboardSetpointVehicle, OffboardState, measured_rate_hz
from groundstation.drivers.px4_params import PARAMS as PX4_PARAMS
from groundstation.drivers.px4_params import judge as judge_param
from groundstation.drivers.registry import register_link

log = logging.getLogger("groundstation.drivers.px4_mavsdk")
_liblog = logging.getLogger("groundstation.drivers.px4_mavsdk.libmavsdk")

T = TypeVar("T")

SCHEME = "px4+mavsdk"
URL_FORMS = {
    "udpin": "udpin://<host>:<port>",
    "udpout": "udpout://<host>:<port>",
    "tcpin": "tcpin://<host>:<port>",
    "tcpout": "tcpout://<host>:<port>",
    "serial": "serial://<device>:<baud>",
    "serial_flowcontrol": "serial_flowcontrol://<device>:<baud>",
}
"""The MAVSDK connection URLs a ``px4+mavsdk://`` URI may carry."""
_NET_RE = re.compile(r"^(?P<host>[^:/\s]*):(?P<port>\d{1,5})$")
_SERIAL_RE = re.compile(r"^(?P<dev>/[^:\s]+):(?P<baud>\d+)$")
_NEW_SYSTEM_RE = re.compile(r"New system on: (?P<addr>\S+) \(system ID: (?P<sysid>\d+)\)")

STREAM_GAP_FRACTION = 0.8
"""A gap of the link's loop of this fraction of COM_OF_LOSS_T counts as a loss of our stream."""
HEARTBEAT_LOST_S = 3.0
"""No telemetry for this long [s]: ``link_ok`` false."""
DUPLICATE_MEMORY_S = 10.0
"""Pre-flight fails while a second source address of the system id was seen within this [s]."""
LAND_RESEND_S = 0.5
MODE_CONFIRM_S = 2.5
"""How long an OFFBOARD switch may take to show in the heartbeat [s] (PX4 sends it at 1 Hz)."""

_PARAM_INT = {"COM_OBL_RC_ACT", "NAV_DLL_ACT", "GF_ACTION"}
"""PX4 parameters of type INT32 (the others read here are REAL32)."""

_MODES = {0: "unknown", 1: "auto.ready", 2: "auto.takeoff", 3: "auto.loiter", 4: "auto.mission", 5: "auto.rtl",
          6: "auto.land", 7: "offboard", 8: "auto.follow_target", 9: "manual", 10: "altctl", 11: "posctl",
          12: "acro", 13: "stabilized", 14: "rattitude"}
"""MAVSDK's ``telemetry.FlightMode`` values as the pymavlink driver names PX4's modes."""
_LANDED = {1: LandedState.ON_GROUND, 2: LandedState.IN_AIR, 3: LandedState.TAKING_OFF, 4: LandedState.LANDING}


def mavsdk_url(uri: str) -> str:
    """The MAVSDK connection URL of a ``px4+mavsdk://`` URI. Raises DriverError naming the URI and the forms."""
    forms = ", ".join(f"px4+mavsdk://{f}" for f in URL_FORMS.values())
    if not uri.startswith(f"{SCHEME}://"):
        raise DriverError(f"{uri!r}: not a {SCHEME}:// URI (forms: {forms})")
    url = uri[len(SCHEME) + 3:]
    kind, sep, rest = url.partition("://")
    if not sep or kind not in URL_FORMS:
        raise DriverError(f"{uri!r}: unknown MAVSDK connection {kind!r} (forms: {forms})")
    if kind.startswith("serial"):
        ok = _SERIAL_RE.match(rest) is not None
    else:
        m = _NET_RE.match(rest)
        ok = m is not None and 0 < int(m["port"]) < 65536
    if not ok:
        raise DriverError(f"{uri!r}: expected px4+mavsdk://{URL_FORMS[kind]}")
    return url


class _LibLog:
    """Routes libmavsdk's log (process-wide) to Python logging and records new system source addresses."""

    lock = threading.Lock()
    installed = False
    sources: ClassVar[dict[int, list[tuple[str, float]]]] = {}  # system id -> [(address, wall time first seen)]

    @classmethod
    def install(cls) -> None:
        with cls.lock:
            if cls.installed:
                return
            import mavsdk

            mavsdk.log_subscribe(cls.on_log)
            cls.installed = True

    @classmethod
    def on_log(cls, level: Any, message: str, file: str | None, line: int) -> bool:
        m = _NEW_SYSTEM_RE.search(message)
        if m is not None:
            with cls.lock:
                cls.sources.setdefault(int(m["sysid"]), []).append((m["addr"], time.monotonic()))
        _liblog.log({0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING}.get(int(level), logging.ERROR),
                    "%s", message)
        return True  # not printed by libmavsdk itself

    @classmethod
    def addresses(cls, sysid: int, since_wall_s: float) -> list[str]:
        with cls.lock:
            return [a for a, t in cls.sources.get(sysid, []) if t >= since_wall_s]


@dataclass(frozen=True)
class Px4MavsdkLinkOptions:
    """``px4+mavsdk://`` options.

    setpoint_rate_hz: the watchdog's rate [Hz] (>= 10; it also wakes at every deadline; MAVSDK re-sends the
    set-point at its own 20 Hz). telemetry_rate_hz: position_velocity_ned and attitude rate asked for [Hz].
    status_rate_hz: landed state and battery [Hz]. min_rate_fraction: connect fails unless odometry arrives
    at least at this fraction of the requested rate. offboard_prestream_s: set-points streamed before the
    switch to OFFBOARD [s]. gcs_system_id / gcs_component_id: our MAVLink identity.
    """

    setpoint_rate_hz: float = 20.0
    telemetry_rate_hz: float = 50.0
    status_rate_hz: float = 5.0
    min_rate_fraction: float = 0.5
    offboard_prestream_s: float = 0.3
    gcs_system_id: int = 245
    gcs_component_id: int = 190

    def __post_init__(self) -> None:
        if not (math.isfinite(self.setpoint_rate_hz) and self.setpoint_rate_hz >= 10.0):
            raise ValueError(f"setpoint_rate_hz must be >= 10, got {self.setpoint_rate_hz!r}")
        for name in ("telemetry_rate_hz", "status_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 200):
                raise ValueError(f"{name} must be in (0, 200], got {v!r}")
        if not 0.0 <= self.min_rate_fraction <= 1.0:
            raise ValueError(f"min_rate_fraction must be in [0, 1], got {self.min_rate_fraction!r}")
        if not (math.isfinite(self.offboard_prestream_s) and 0 <= self.offboard_prestream_s <= 5):
            raise ValueError(f"offboard_prestream_s must be in [0, 5], got {self.offboard_prestream_s!r}")
        if not 1 <= self.gcs_system_id <= 255:
            raise ValueError(f"gcs_system_id must be in 1..255, got {self.gcs_system_id!r}")
        if not 1 <= self.gcs_component_id <= 255:
            raise ValueError(f"gcs_component_id must be in 1..255, got {self.gcs_component_id!r}")


@dataclass(frozen=True)
class Px4MavsdkVehicleOptions:
    """A PX4 vehicle through MAVSDK. system_id: its MAVLink system id (1..254). position_source: what its local
    position comes from (``gnss``, ``mocap``, ``vio``, ``simulation``). range_target: the target id its distance
    sensor (``telemetry.distance_sensor``) measures; empty: not used. range_sigma_m: that sensor's 1-sigma [m].
    allow_unsafe_params: fly even when pre-flight finds a failsafe parameter unsafe (``drivers/px4_params.py``)."""

    system_id: int = 1
    position_source: str = "gnss"
    range_target: str = ""
    range_sigma_m: float = 0.02
    allow_unsafe_params: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 254:
            raise ValueError(f"system_id must be in 1..254, got {self.system_id!r}")
        if not (math.isfinite(self.range_sigma_m) and self.range_sigma_m > 0):
            raise ValueError(f"range_sigma_m must be > 0, got {self.range_sigma_m!r}")




class Px4MavsdkVehicle(OffboardSetpointVehicle):
    """One PX4 vehicle through MAVSDK. State is changed under the link's lock; MAVSDK is called on the link's loop."""

    def __init__(self, link: Px4MavsdkLink, agent_id: str, options: Px4MavsdkVehicleOptions,
                 limits: VehicleLimits) -> None:
        self.agent_id = agent_id
        self.limits = limits
        self.options = options
        self._link = link
        self.capabilities = Capabilities(yaw_control=YawControl.ANGLE, altitude_hold=True,
                                         position_source=options.position_source, velocity_frame="native")
        self._system: Any = None  # mavsdk.asyncio.System, once discovered
        self._telemetry: Any = None
        self._action: Any = None
        self._param: Any = None
        self._offboard: Any = None  # a fresh OffboardAsync per entry (released to stop MAVSDK's stream)
        self._tasks: list[asyncio.Task[None]] = []
        self._connected = False
        self._telemetry_wall_s: float | None = None
        self._mode_code = -1
        self._mode_wall_s: float | None = None
        self._armed_tel = False
        self._armed_wall_s: float | None = None
        self._armed_ack_wall_s: float | None = None
        self._landed: LandedState = LandedState.UNKNOWN
        self._battery_pct: float | None = None
        self._local_position_ok: bool | None = None
        self._yaw_ned = 0.0
        self._z_ned = 0.0
        self._odom_count = 0
        self._of_loss_t_s = 1.0
        self._since_wall_s = time.monotonic()
        # offboard and the watchdog
        self._state = OffboardState.IDLE
        self._cmd: VelocityCommand | None = None
        self._yaw_sp: float | None = None  # [rad, NED: clockwise from north]
        self._hold_since_s: float | None = None
        self._sent: tuple[float, float, float, float] | None = None  # the set-point MAVSDK now re-sends
        self._release = False  # stop MAVSDK's stream at the next tick
        self._active_since_wall_s = 0.0
        self._land_sent_wall_s: float | None = None
        self._detail = ""
        self.setpoint_calls = 0  # set_velocity_ned calls made (tests, benchmarks)

    # ----------------------------------------------------------- helpers
    def _name(self) -> str:
        return f"PX4 vehicle {self.agent_id!r} (MAVSDK, system {self.options.system_id})"

    def _need(self) -> None:
        if not self._connected or not self._link.is_open:
            raise DriverError(f"{self._name()}: not connected")

    @property
    def mode(self) -> str:
        return _MODES.get(self._mode_code, "unknown") if self._mode_code >= 0 else "unknown"

    @property
    def armed(self) -> bool:
        """Telemetry's armed flag, or an accepted arm command newer than the last armed update."""
        if self._armed_ack_wall_s is not None and (self._armed_wall_s is None
                                                   or self._armed_ack_wall_s > self._armed_wall_s):
            return True
        return self._armed_tel

    def _wait(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        return self._link.wait(pred, timeout_s)

    # ----------------------------------------------------------- the loop thread: discovery and telemetry
    async def _attach(self, system: Any) -> None:
        """Create the plugins and start the telemetry subscriptions (the link's loop)."""
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self._system = system
        self._telemetry = TelemetryAsync(system)
        self._action = ActionAsync(system)
        self._param = ParamAsync(system)
        tel = self._telemetry
        subs: list[tuple[str, Any, Callable[[Any], None]]] = [
            ("position_velocity_ned", tel.subscribe_position_velocity_ned(), self._on_pvn),
            ("attitude_euler", tel.subscribe_attitude_euler(), self._on_attitude),
            ("flight_mode", tel.subscribe_flight_mode(), self._on_mode),
            ("armed", tel.subscribe_armed(), self._on_armed),
            ("landed_state", tel.subscribe_landed_state(), self._on_landed),
            ("battery", tel.subscribe_battery(), self._on_battery),
            ("health", tel.subscribe_health(), self._on_health),
        ]
        if self.options.range_target:
            subs.append(("distance_sensor", tel.subscribe_distance_sensor(), self._on_distance))
        loop = asyncio.get_running_loop()
        self._tasks = [loop.create_task(self._pump(name, gen, fn), name=f"mavsdk {self.agent_id} {name}")
                       for name, gen, fn in subs]
        with self._link.cond:
            self._link.cond.notify_all()

    async def _pump(self, name: str, gen: Any, fn: Callable[[Any], None]) -> None:
        try:
            async for item in gen:
                fn(item)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("%s: telemetry %s stopped", self.agent_id, name)
        finally:
            with contextlib.suppress(Exception):
                await gen.aclose()

    def _seen(self, wall_s: float) -> None:
        self._telemetry_wall_s = wall_s

    def _on_pvn(self, pvn: Any) -> None:
        wall, host = time.monotonic(), self._link.context.clock()
        p, v = pvn.position, pvn.velocity
        vals = (p.north_m, p.east_m, p.down_m, v.north_m_s, v.east_m_s, v.down_m_s)
        if not all(math.isfinite(float(c)) for c in vals):
            return  # no odometry: the service sees the agent go stale and holds it
        with self._link.cond:
            self._seen(wall)
            self._odom_count += 1
            self._z_ned = float(p.down_m)
            od = Odometry(t_s=host, position_m=(float(p.north_m), float(p.east_m), float(p.down_m)),
                          yaw_rad=self._yaw_ned, velocity_mps=(float(v.north_m_s), float(v.east_m_s),
                                                               float(v.down_m_s)),
                          position_sigma_m=None, position_source=self.options.position_source)
            push = self._connected
            self._link.cond.notify_all()
        if push:
            self._link.push_odometry(self.agent_id, od)

    def _on_attitude(self, att: Any) -> None:
        yaw = math.radians(float(att.yaw_deg))
        if math.isfinite(yaw):
            with self._link.lock:
                self._yaw_ned = yaw

    def _on_mode(self, mode: Any) -> None:
        wall = time.monotonic()
        with self._link.cond:
            self._seen(wall)
            self._mode_code, self._mode_wall_s = int(mode), wall
            if self._state == OffboardState.ACTIVE and wall > self._active_since_wall_s and self.mode != "offboard":
                self._lose(f"vehicle left offboard (mode {self.mode})")
            self._link.cond.notify_all()

    def _on_armed(self, armed: Any) -> None:
        wall = time.monotonic()
        with self._link.cond:
            self._seen(wall)
            self._armed_tel, self._armed_wall_s = bool(armed), wall
            self._settle_landing()
            self._link.cond.notify_all()

    def _on_landed(self, state: Any) -> None:
        with self._link.cond:
            self._seen(time.monotonic())
            self._landed = _LANDED.get(int(state), LandedState.UNKNOWN)
            self._settle_landing()
            self._link.cond.notify_all()

    def _settle_landing(self) -> None:
        if self._state == OffboardState.LANDING and not self.armed and self._landed is LandedState.ON_GROUND:
            self._state = OffboardState.IDLE

    def _on_battery(self, bat: Any) -> None:
        pct = float(bat.remaining_percent)
        with self._link.lock:
            self._battery_pct = pct if math.isfinite(pct) and pct >= 0 else None

    def _on_health(self, health: Any) -> None:
        with self._link.lock:
            self._local_position_ok = bool(health.is_local_position_ok)

    def _on_distance(self, ds: Any) -> None:
        host = self._link.context.clock()
        d = float(ds.current_distance_m)
        if not (self._connected and math.isfinite(d)):
            return
        self._link.push_ranges(self.agent_id, [RangeReading(t_s=host, target_id=self.options.range_target,
                                                            range_m=d, sigma_m=self.options.range_sigma_m)])

    def _lose(self, why: str) -> None:
        """Lock held: the vehicle is no longer ours; a zero set-point, then MAVSDK's stream stops (next tick)."""
        log.warning("%s: %s: set-point stream stopped; not resuming without resume_offboard()", self.agent_id, why)
        self._state, self._cmd, self._hold_since_s = OffboardState.LOST, None, None
        self._release = True
        self._detail = f"{why}; resume_offboard() to fly again"
        self._link.kick()

    # ----------------------------------------------------------- the watchdog (the link's loop)
    async def _tick(self, now_s: float, wall_s: float, gap_s: float) -> None:
        """Watchdog and set-point of this vehicle: every tick, every deadline and every kick."""
        setpoint: tuple[float, float, float, float] | None = None
        release = land = False
        with self._link.lock:
            if not self._connected:
                return
            st = self._state
            if st in (OffboardState.ACTIVE, OffboardState.ENTERING) and gap_s > STREAM_GAP_FRACTION * self._of_loss_t_s:
                self._lose(f"our set-point loop stalled for {gap_s:.2f} s (COM_OF_LOSS_T {self._of_loss_t_s:.2f} s)")
                st = self._state
            if st in (OffboardState.LOST, OffboardState.IDLE):  # lost to us, or stopped (a failed entry, a kill switch)
                release, self._release = self._release, False
                if release and self._sent is not None and self._sent[:3] != (0.0, 0.0, 0.0):
                    setpoint = (0.0, 0.0, 0.0, self._sent[3])  # whatever PX4 does next, never the stale velocity
            elif st == OffboardState.LANDING:
                release, self._release = self._release, False
                if (self.mode != "auto.land" and self._landed not in (LandedState.LANDING, LandedState.ON_GROUND)
                        and (self._land_sent_wall_s is None or wall_s - self._land_sent_wall_s > LAND_RESEND_S)):
                    land, self._land_sent_wall_s = True, wall_s
            elif st in (OffboardState.ACTIVE, OffboardState.ENTERING):
                cmd = self._cmd
                if cmd is not None and now_s >= cmd.valid_until_s:
                    log.info("%s: command deadline passed: holding (link watchdog)", self.agent_id)
                    self._cmd, cmd, self._hold_since_s = None, None, cmd.valid_until_s
                if (st == OffboardState.ACTIVE and self._hold_since_s is not None
                        and now_s - self._hold_since_s >= self._link.context.land_after_s):
                    log.warning("%s: no command for %.1f s after the last deadline: landing (link watchdog)",
                                self.agent_id, now_s - self._hold_since_s)
                    self._start_landing()
                    release, self._release = True, False
                    land, self._land_sent_wall_s = True, wall_s
                else:
                    if self._yaw_sp is None:
                        self._yaw_sp = self._yaw_ned  # keep the heading it has
                    v = (cmd.vx_mps, cmd.vy_mps, cmd.vz_mps) if cmd is not None else (0.0, 0.0, 0.0)
                    want = (v[0], v[1], v[2], math.degrees(self._yaw_sp))
                    if want != self._sent or self._offboard is None:
                        setpoint = want
        if setpoint is not None:
            await self._set(setpoint)
        if release:
            await self._release_stream()
        if land:
            self._link.spawn(self._land_once())

    async def _set(self, sp: tuple[float, float, float, float]) -> None:
        from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw

        if self._offboard is None:
            self._offboard = OffboardAsync(self._system)
        try:
            await self._offboard.set_velocity_ned(VelocityNedYaw(*sp))
        except Exception as exc:  # noqa: BLE001 - logged; the next tick tries again
            log.warning("%s: set_velocity_ned failed (%s)", self.agent_id, exc)
            return
        with self._link.lock:
            self._sent = sp
            self.setpoint_calls += 1

    async def _release_stream(self) -> None:
        """Stop MAVSDK's 20 Hz re-sending without a mode command: release the Offboard plugin."""
        off, self._offboard = self._offboard, None
        with self._link.lock:
            self._sent = None
        if off is None:
            return
        plugin = getattr(off, "_plugin", None)
        if plugin is not None and hasattr(plugin, "destroy"):
            plugin.destroy()
        else:  # a MAVSDK without the plugin handle: stop() stops the stream too, but commands HOLD
            with contextlib.suppress(Exception):
                await off.stop()

    async def _land_once(self) -> None:
        try:
            await self._action.land()
        except Exception as exc:  # noqa: BLE001 - re-sent by the watchdog until the vehicle is seen landing
            log.warning("%s: land: %s", self.agent_id, exc)

    def _start_landing(self) -> None:
        self._state, self._cmd, self._hold_since_s = OffboardState.LANDING, None, None

    # ----------------------------------------------------------- lifecycle (host threads; blocking)
    def connect(self, timeout_s: float) -> None:
        if not self._link.is_open:
            raise DriverError(f"{self._name()}: link not open")
        end = time.monotonic() + timeout_s
        if not self._wait(lambda: self._system is not None and self._mode_code >= 0, timeout_s):
            raise DriverError(f"{self._name()}: not found within {timeout_s:.1f} s on {self._link.uri} "
                              "(no heartbeat of that system id)")
        o = self._link.options
        tel = self._telemetry
        rates = [("position_velocity_ned", tel.set_rate_position_velocity_ned, o.telemetry_rate_hz),
                 ("attitude_euler", tel.set_rate_attitude_euler, o.telemetry_rate_hz),
                 ("landed_state", tel.set_rate_landed_state, o.status_rate_hz),
                 ("battery", tel.set_rate_battery, o.status_rate_hz)]
        if self.options.range_target:
            rates.append(("distance_sensor", tel.set_rate_distance_sensor, o.telemetry_rate_hz))
        for name, fn, hz in rates:
            try:
                self._link.run(fn(hz), max(0.3, end - time.monotonic()), f"{self._name()}: set_rate_{name}")
            except DriverError as exc:
                if name in ("position_velocity_ned", "attitude_euler"):
                    raise
                log.info("%s: %s (telemetry at the vehicle's default rate)", self.agent_id, exc)
        time.sleep(0.05)

        def odometries() -> int:
            with self._link.lock:
                return self._odom_count

        hz = measured_rate_hz(odometries, o.min_rate_fraction * o.telemetry_rate_hz, end)
        if hz < o.min_rate_fraction * o.telemetry_rate_hz:
            raise DriverError(f"{self._name()}: position_velocity_ned arrives at {hz:.1f} Hz, "
                              f"{o.telemetry_rate_hz:.0f} Hz requested")
        loss = self._read_param("COM_OF_LOSS_T", min(1.0, max(0.2, end - time.monotonic())))
        with self._link.lock:
            if loss is not None and math.isfinite(loss) and loss > 0:
                self._of_loss_t_s = loss
            self._connected = True
            n1 = self._odom_count
        self._link.measured_rates_hz[self.agent_id] = hz
        self._wait(lambda: self._odom_count > n1, 0.5)  # the first odometry is pushed before connect returns

    def _read_param(self, name: str, timeout_s: float) -> float | None:
        """A PX4 parameter's value through MAVSDK's param plugin, or None without a reply (PX4: unknown name)."""
        get = self._param.get_param_int if name in _PARAM_INT else self._param.get_param_float
        try:
            return float(self._link.run(get(name), timeout_s, f"{self._name()}: parameter {name}"))
        except DriverError:
            return None

    def preflight(self, timeout_s: float) -> tuple[PreflightCheck, ...]:
        self._need()
        wall = time.monotonic()
        with self._link.lock:
            bat, ok_pos = self._battery_pct, self._local_position_ok
            alive = self._telemetry_wall_s is not None and wall - self._telemetry_wall_s < HEARTBEAT_LOST_S
            mode = self.mode
        checks = [PreflightCheck("battery", bat is None or bat >= 20.0, "unknown" if bat is None else f"{bat:.0f} %"),
                  PreflightCheck("heartbeat", alive, mode),
                  PreflightCheck("local position", bool(ok_pos),
                                 "ok" if ok_pos else "not reported" if ok_pos is None else "not ok (estimator)")]
        dup = self.duplicate_seen(wall)
        checks.append(PreflightCheck("unique system id", dup is None, dup or f"system {self.options.system_id}"))
        per = max(0.2, timeout_s / (len(PX4_PARAMS) + 1))
        for name in PX4_PARAMS:
            val = self._read_param(name, per)
            safe, why = judge_param(name, val)
            if not safe and self.options.allow_unsafe_params and val is not None:
                safe, why = True, f"{why}; flown anyway (allow_unsafe_params)"
            elif not safe and val is not None:
                why += "; set the vehicle option allow_unsafe_params = true to fly anyway"
            checks.append(PreflightCheck(f"param {name}", safe, why))
        return tuple(checks)

    def duplicate_seen(self, wall_s: float) -> str | None:
        """Two source addresses of this system id announced by MAVSDK within DUPLICATE_MEMORY_S, else None."""
        addrs = _LibLog.addresses(self.options.system_id, max(self._since_wall_s, wall_s - DUPLICATE_MEMORY_S))
        if len(set(addrs)) >= 2:
            return (f"system id {self.options.system_id} is sent from {', '.join(sorted(set(addrs)))}: "
                    "two vehicles share it (set MAV_SYS_ID)")
        return None

    def arm(self, timeout_s: float) -> None:
        self._need()
        end = time.monotonic() + timeout_s
        last: str = "no answer"
        while time.monotonic() < end:
            if self.armed:
                return
            try:
                self._link.run(self._action.arm(), max(0.2, end - time.monotonic()), f"{self._name()}: arm")
            except DriverError as exc:
                last = str(exc)
                time.sleep(min(0.5, max(0.0, end - time.monotonic())))  # PX4 denies until its estimator settles
                continue
            with self._link.lock:
                self._armed_ack_wall_s = time.monotonic()
            return
        raise DriverError(f"{self._name()}: not armed within {timeout_s:.1f} s (last: {last})")

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        self._need()
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise DriverError(f"{self._name()}: bad take-off altitude {altitude_m!r}")
        if not self.armed:
            raise DriverError(f"{self._name()}: take-off refused, not armed")
        end = time.monotonic() + timeout_s
        self._link.run(self._action.set_takeoff_altitude(float(altitude_m)), min(2.0, timeout_s / 4),
                       f"{self._name()}: set_takeoff_altitude")
        t_cmd = time.monotonic()
        self._link.run(self._action.takeoff(), max(0.3, end - time.monotonic()), f"{self._name()}: takeoff")
        climbed = self._takeoff_done(altitude_m, t_cmd)
        if not self._wait(climbed, max(0.0, end - time.monotonic())):
            raise DriverError(f"{self._name()}: take-off did not finish within {timeout_s:.1f} s "
                              f"(mode {self.mode}, {self._landed}, {-self._z_ned:.2f} m up of {altitude_m:.2f} m)")
        self._enter_offboard(end)
        with self._link.lock:
            self._hold_since_s = self._link.context.clock()  # the watchdog lands it if no command ever comes

    def _enter_offboard(self, end_wall_s: float) -> None:
        """Stream a zero set-point, offboard.start(), and trust only the heartbeat's flight mode."""
        with self._link.lock:
            self._state, self._cmd, self._yaw_sp, self._detail = OffboardState.ENTERING, None, None, ""
            self._hold_since_s, self._release = None, False
        self._link.kick()  # the watchdog sets the zero set-point: MAVSDK streams it from now on
        time.sleep(self._link.options.offboard_prestream_s)
        last = "no answer"
        while time.monotonic() < end_wall_s:
            with self._link.lock:
                if self._state != OffboardState.ENTERING:
                    raise DriverError(f"{self._name()}: offboard entry interrupted ({self._detail or self._state})")
                off = self._offboard
            if off is None:
                time.sleep(0.05)
                continue
            t0 = time.monotonic()
            try:
                self._link.run(off.start(), max(0.3, end_wall_s - t0), f"{self._name()}: offboard.start")
                last = "offboard.start() succeeded, the heartbeat did not show OFFBOARD"
            except DriverError as exc:
                last = str(exc)
                time.sleep(0.2)
                continue

            def confirmed(t0: float = t0) -> bool:
                return self.mode == "offboard" and self._mode_wall_s is not None and (
                    self._mode_wall_s > t0 or time.monotonic() - t0 > 1.5)

            if self._wait(confirmed, max(0.0, min(MODE_CONFIRM_S, end_wall_s - time.monotonic()))):
                with self._link.lock:
                    self._state, self._active_since_wall_s = OffboardState.ACTIVE, time.monotonic()
                return
            time.sleep(0.2)
        with self._link.lock:
            self._state, self._release = OffboardState.IDLE, True
        self._link.kick()  # the watchdog stops MAVSDK's stream (only it touches the Offboard plugin)
        self._wait(lambda: self._offboard is None, 1.0)
        raise DriverError(f"{self._name()}: OFFBOARD not entered ({last}; mode {self.mode})")

    def resume_offboard(self, timeout_s: float) -> None:
        """The explicit decision to fly a ``lost`` vehicle again: the full OFFBOARD entry, holding at first."""
        self._need()
        with self._link.lock:
            if self._state not in (OffboardState.LOST, OffboardState.IDLE) or self._landed is not LandedState.IN_AIR:
                raise DriverError(f"{self._name()}: nothing to resume ({self._state}, {self._landed})")
        self._enter_offboard(time.monotonic() + timeout_s)
        with self._link.lock:
            self._hold_since_s = self._link.context.clock()

    def land(self) -> None:
        self._need()
        with self._link.lock:
            if self._state == OffboardState.LANDING or (self._landed is LandedState.ON_GROUND and not self.armed):
                return
            self._start_landing()
            self._release, self._land_sent_wall_s = True, None
            self._link.kick()

    def emergency_stop(self) -> None:
        self._need()
        with self._link.lock:
            self._state, self._cmd, self._release = OffboardState.IDLE, None, True
        self._link.kick()
        self._link.spawn(self._action.kill())

    telemetry_lost_s = HEARTBEAT_LOST_S

    def _telemetry_wall_s_last(self) -> float | None:
        return self._telemetry_wall_s


@register_link(SCHEME)
class Px4MavsdkLink(Link):
    """``px4+mavsdk://<MAVSDK connection URL>``: one MAVSDK instance and connection, vehicles by system id."""

    scheme = SCHEME
    Options = Px4MavsdkLinkOptions
    VehicleOptions = Px4MavsdkVehicleOptions

    def __init__(self, uri: str, options: Px4MavsdkLinkOptions, context: LinkContext) -> None:
        super().__init__(uri, options, context)
        self.url = mavsdk_url(uri)
        self.lock = threading.RLock()
        self.cond = threading.Condition(self.lock)
        self._by_sysid: dict[int, Px4MavsdkVehicle] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._mavsdk: Any = None
        self._kick_event: asyncio.Event | None = None
        self._bg: set[asyncio.Task[Any]] = set()
        self._own_tasks: list[asyncio.Task[None]] = []
        self._stopping = False
        self.is_open = False
        self.measured_rates_hz: dict[str, float] = {}
        self.tick_gaps_s: list[float] = []

    def add_vehicle(self, agent_id: str, options: Any, limits: VehicleLimits) -> Px4MavsdkVehicle:
        opts = options if isinstance(options, Px4MavsdkVehicleOptions) else Px4MavsdkVehicleOptions(**(options or {}))
        if opts.system_id in self._by_sysid:
            other = self._by_sysid[opts.system_id].agent_id
            raise DriverError(f"{self.uri}: system id {opts.system_id} is already {other!r}'s "
                              "(two vehicles with one id get merged)")
        veh = Px4MavsdkVehicle(self, agent_id, opts, limits)
        self.vehicles[agent_id] = veh
        self._by_sysid[opts.system_id] = veh
        return veh

    # ----------------------------------------------------------- the loop thread
    def open(self, timeout_s: float) -> None:
        if self.is_open:
            return
        try:
            import mavsdk.asyncio  # noqa: F401 - the px4 extra
        except ImportError as exc:
            raise DriverError(f"{self.uri}: mavsdk is not installed ({exc}); pip install -e '.[px4]'") from None
        _LibLog.install()
        loop = asyncio.new_event_loop()
        # every blocking MAVSDK call goes through this pool: sized so that lifecycle calls waiting for ACKs
        # never delay another vehicle's set-point
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=8 + 4 * len(self._by_sysid),
                                                               thread_name_prefix=f"mavsdk {self.url}")
        loop.set_default_executor(self._executor)
        self._loop = loop
        self._thread = threading.Thread(target=loop.run_forever, name=f"mavsdk-loop {self.uri}", daemon=True)
        self._thread.start()
        self.is_open = True
        for v in self._by_sysid.values():
            v._since_wall_s = time.monotonic()
        try:
            self.run(self._start(), timeout_s, f"{self.uri}: open")
        except DriverError:
            self.close()
            raise

    async def _start(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        cfg.system_id, cfg.component_id = self.options.gcs_system_id, self.options.gcs_component_id
        self._mavsdk = Mavsdk(cfg)
        try:
            await self._mavsdk.add_any_connection(self.url)
        except Exception as exc:  # noqa: BLE001 - MavsdkConnectionError and what ctypes raises
            raise DriverError(f"{self.uri}: MAVSDK cannot open {self.url} ({exc})") from None
        self._kick_event = asyncio.Event()
        self._stopping = False
        loop = asyncio.get_running_loop()
        self._own_tasks = [loop.create_task(self._discover(), name=f"mavsdk discovery {self.uri}"),
                           loop.create_task(self._watchdog(), name=f"mavsdk watchdog {self.uri}")]

    async def _discover(self) -> None:
        """Attach each discovered system to the vehicle of its system id (the others are ignored); polls."""
        mav = self._mavsdk
        while not all(v._system is not None for v in self._by_sysid.values()):
            for system in await mav.get_systems():
                sid = await system.get_system_id()
                veh = self._by_sysid.get(sid)
                if veh is not None and veh._system is None and await system.has_autopilot():
                    await veh._attach(system)
            await asyncio.sleep(0.1)

    async def _watchdog(self) -> None:
        """Every vehicle's watchdog: every 1 / setpoint_rate_hz s, at every deadline, and at once on a kick."""
        period = 1.0 / self.options.setpoint_rate_hz
        ev = self._kick_event
        assert ev is not None
        last = time.monotonic()
        while not self._stopping:
            wait_s = period
            now = self.context.clock()
            with self.lock:
                for v in self._by_sysid.values():
                    c = v._cmd
                    if c is not None:
                        wait_s = min(wait_s, c.valid_until_s - now)
                    if v._hold_since_s is not None and v._state == OffboardState.ACTIVE:
                        wait_s = min(wait_s, v._hold_since_s + self.context.land_after_s - now)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(ev.wait(), max(0.0, wait_s))
            ev.clear()
            if self._stopping:
                return
            with self.lock:  # the clocks are read with the lock held: a stall before it shows as a gap
                wall, now = time.monotonic(), self.context.clock()
            gap, last = wall - last, wall
            self.tick_gaps_s.append(gap)
            del self.tick_gaps_s[:-1000]
            vs = list(self._by_sysid.values())
            results = await asyncio.gather(*(v._tick(now, wall, gap) for v in vs), return_exceptions=True)
            for v, r in zip(vs, results, strict=True):
                if isinstance(r, BaseException):
                    log.error("%s: watchdog tick failed: %r", v.agent_id, r)

    def spawn(self, coro: Coroutine[Any, Any, Any]) -> None:
        """Run ``coro`` on the loop, not waiting for it (any thread)."""
        loop = self._loop
        if loop is None or not self.is_open:
            coro.close()
            return

        def go() -> None:
            task = loop.create_task(coro)
            self._bg.add(task)
            task.add_done_callback(self._done)

        try:
            loop.call_soon_threadsafe(go)
        except RuntimeError:  # the loop is closed
            coro.close()

    def _done(self, task: asyncio.Task[Any]) -> None:
        self._bg.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("%s: %r", self.uri, task.exception())

    def run(self, coro: Coroutine[Any, Any, T], timeout_s: float, what: str) -> T:
        """Run ``coro`` on the loop from a host thread and wait up to ``timeout_s``. Raises DriverError."""
        loop = self._loop
        if loop is None or not self.is_open:
            coro.close()
            raise DriverError(f"{what}: link not open")
        fut = asyncio.run_coroutine_threadsafe(coro, loop)
        try:
            return fut.result(timeout=max(0.0, timeout_s))
        except concurrent.futures.TimeoutError:
            fut.cancel()
            raise DriverError(f"{what}: no answer within {timeout_s:.1f} s") from None
        except DriverError:
            raise
        except Exception as exc:  # noqa: BLE001 - ActionError, OffboardError, ParamError, TelemetryError, ...
            raise DriverError(f"{what}: {exc}") from None

    def kick(self) -> None:
        """Wake the watchdog now (a new command or a hold is set at once, not at the next period). Any thread."""
        loop, ev = self._loop, self._kick_event
        if loop is None or ev is None:
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(ev.set)

    def wait(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        """Wait on the link's condition until ``pred()`` (under the lock) holds or ``timeout_s`` passes [wall]."""
        end = time.monotonic() + timeout_s
        with self.cond:
            while not pred():
                left = end - time.monotonic()
                if left <= 0 or not self.is_open:
                    return pred()
                self.cond.wait(min(left, 0.05))
            return True

    def push_odometry(self, agent_id: str, od: Odometry) -> None:
        try:
            self.context.sink.odometry(agent_id, od)
        except Exception:
            log.exception("%s: the telemetry sink raised", agent_id)

    def push_ranges(self, agent_id: str, readings: list[RangeReading]) -> None:
        try:
            self.context.sink.ranges(agent_id, readings)
        except Exception:
            log.exception("%s: the telemetry sink raised", agent_id)

    def close(self) -> None:
        if not self.is_open:
            return
        loop = self._loop
        with self.lock:
            for v in self._by_sysid.values():
                v._connected = False
                v._state = OffboardState.IDLE
            self.cond.notify_all()
        if loop is not None and self._thread is not None and self._thread.is_alive():
            with contextlib.suppress(Exception):
                asyncio.run_coroutine_threadsafe(self._shutdown(), loop).result(5.0)
            if self._executor is not None:  # blocking MAVSDK calls still running finish before MAVSDK goes
                self._executor.shutdown(wait=True, cancel_futures=True)
            with contextlib.suppress(Exception):
                asyncio.run_coroutine_threadsafe(self._destroy(), loop).result(5.0)
            loop.call_soon_threadsafe(loop.stop)
            self._thread.join(5.0)
        self.is_open = False
        if loop is not None and not loop.is_running():
            with contextlib.suppress(Exception):
                loop.close()
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
        self._loop = self._thread = self._executor = None
        self._kick_event = None

    async def _shutdown(self) -> None:
        """Stop the watchdog (by its flag: cancelling its wait_for can be swallowed), then cancel the rest."""
        self._stopping = True
        if self._kick_event is not None:
            self._kick_event.set()
        discover, watchdog = self._own_tasks or [None, None]
        if watchdog is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.shield(watchdog), 2.0)
        tasks = [t for t in (discover, watchdog, *self._bg, *(t for v in self._by_sysid.values() for t in v._tasks))
                 if t is not None and not t.done()]
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=2.0)
        for v in self._by_sysid.values():
            with contextlib.suppress(Exception):
                await v._release_stream()

    async def _destroy(self) -> None:
        """After the executor has drained: drop the plugins, then MAVSDK itself (nothing calls into them now)."""
        for v in self._by_sysid.values():
            v._system = v._telemetry = v._action = v._param = None
            v._tasks = []
        if self._mavsdk is not None:
            with contextlib.suppress(Exception):
                self._mavsdk.destroy()
            self._mavsdk = None
