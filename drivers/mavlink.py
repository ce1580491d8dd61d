"""The pymavlink link (``mavlink+udpin://<host>:<port>``): PX4 vehicles over MAVLink 2 on one UDP socket.

One link binds one UDP port (PX4 SITL's offboard/API link sends to ``14540+i``; a real vehicle's
companion link, wherever it is configured to send) and serves every vehicle whose packets arrive
there, **demultiplexed by source system id** (``[[agents]] vehicle.system_id``). It answers each
vehicle at the address its packets come from.

Threads (started by :meth:`MavlinkLink.open`, stopped by :meth:`MavlinkLink.close`):

- the **reader**: parses every datagram (pymavlink's generated ``common`` dialect, MAVLink 2), hands
  each message to its vehicle by source system id, and pushes odometry from LOCAL_POSITION_NED (the
  vehicle's local NED frame, yaw from ATTITUDE) stamped on the host clock (the vehicle's
  ``time_boot_ms`` translated to the host clock by the smallest observed offset, so a stamp is
  never later than the arrival);
- the **stream**: every ``1 / setpoint_rate_hz`` s (20 Hz by default) it runs each vehicle's
  watchdog and sends its current set-point (SET_POSITION_TARGET_LOCAL_NED, velocity and yaw, in
  the vehicle's local NED frame) while the vehicle is ours in OFFBOARD; once a second it sends the
  GCS HEARTBEAT.

The watchdog (the contract's rule): at a command's deadline the stream sends zero velocity at
once (hold), and ``land_after_s`` after it (or after take-off, or after a ``hold()`` with no
deadline pending) it commands MAV_CMD_NAV_LAND and stops streaming, whatever the host does.

PX4 offboard, as measured on a real PX4 (issue 8): ``takeoff`` climbs with MAV_CMD_NAV_TAKEOFF
(MIS_TAKEOFF_ALT set first), then enters OFFBOARD: it streams zero-velocity set-points first
(``offboard_prestream_s``), sends MAV_CMD_DO_SET_MODE, ignores the first ACCEPTED (PX4 acknowledges
twice and the second answer is the commander's), and returns only once a heartbeat received after
the switch reports OFFBOARD.

**No silent return to offboard.** PX4 re-enters OFFBOARD by itself when set-points resume after an
offboard loss. So the link stops streaming to a vehicle, for good, as soon as either (a) its own
stream had a gap of ``0.8 * COM_OF_LOSS_T`` (the process stalled: PX4 may have fallen back), or
(b) a heartbeat reports the vehicle out of OFFBOARD while we had it there (a failsafe, a pilot's
mode switch). The vehicle is then ``lost``: ``status().authority`` is ``pilot``, its detail says
why, and velocity commands are ignored. Only an explicit :meth:`MavlinkVehicle.resume_offboard`
(an operator's or the service's decision; lifecycle, blocking) re-enters OFFBOARD, through the
same entry as at take-off.

Link options (``[[links]] options``): see :class:`MavlinkLinkOptions`; vehicle options
(``[[agents]] vehicle``): :class:`MavlinkVehicleOptions`. The agent's ``frame`` must be
``convention = "ned"`` with ``origin_m`` the vehicle's local origin (home) in the world; the host
maps it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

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
from groundstation.drivers.mavlink_forward import MavlinkForwarder, parse_endpoint
from groundstation.drivers.mavlink_signing import LinkSigning
from groundstation.drivers.mavlink_transport import SCHEMES as TRANSPORT_SCHEMES
from groundstation.drivers.mavlink_transport import PeerConnection, parse_uri
from groundstation.drivers.offboard import OffboardSetpointVehicle, OffboardState, measured_rate_hz
from groundstation.drivers.px4_params import PARAMS as PX4_PARAMS
from groundstation.drivers.px4_params import judge as judge_param
from groundstation.drivers.registry import register_link

log = logging.getLogger("groundstation.drivers.mavlink")

PX4_MAIN_OFFBOARD = 6
PX4_MAIN_AUTO = 4
PX4_SUB_LOITER, PX4_SUB_LAND = 3, 6
_PX4_MAINS = {1: "manual", 2: "altctl", 3: "posctl", 4: "auto", 5: "acro", 6: "offboard", 7: "stabilized"}
_PX4_SUBS = {1: "ready", 2: "takeoff", 3: "loiter", 4: "mission", 5: "rtl", 6: "land"}
FORCE_DISARM_MAGIC = 21196.0
STREAM_GAP_FRACTION = 0.8
"""A stream gap of this fraction of COM_OF_LOSS_T counts as a loss of our stream."""
HEARTBEAT_LOST_S = 3.0
PEER_SILENT_S = 3.0
"""A vehicle's address is its own while it sent a packet within this [s]; after that a new one may take over."""
DUPLICATE_MEMORY_S = 10.0
"""Pre-flight fails while a second source of the system id was seen within this [s]."""
"""No heartbeat for this long [s]: ``link_ok`` false."""
_VEL_YAW_MASK = 0b111 | (0b111 << 6) | (1 << 11)  # ignore position, acceleration, yaw rate
_IGNORE_YAW = 1 << 10

_LANDED = {mavlink.MAV_LANDED_STATE_ON_GROUND: LandedState.ON_GROUND,
           mavlink.MAV_LANDED_STATE_IN_AIR: LandedState.IN_AIR,
           mavlink.MAV_LANDED_STATE_TAKEOFF: LandedState.TAKING_OFF,
           mavlink.MAV_LANDED_STATE_LANDING: LandedState.LANDING}


def px4_mode_name(custom_mode: int) -> str:
    """``offboard``, ``auto.loiter``, ... from PX4's custom mode word (main << 16 | sub << 24)."""
    main = _PX4_MAINS.get((custom_mode >> 16) & 0xFF, "unknown")
    return f"auto.{_PX4_SUBS.get((custom_mode >> 24) & 0xFF, 'unknown')}" if main == "auto" else main


@dataclass(frozen=True)
class MavlinkLinkOptions:
    """``mavlink+udpin://`` options.

    setpoint_rate_hz: set-point stream and watchdog rate [Hz] (>= 10; PX4 needs > 2). telemetry_rate_hz:
    the LOCAL_POSITION_NED and ATTITUDE rate requested with SET_MESSAGE_INTERVAL [Hz]. status_rate_hz:
    EXTENDED_SYS_STATE and SYS_STATUS [Hz]. min_rate_fraction: connect fails unless LOCAL_POSITION_NED
    arrives at least at this fraction of the requested rate. heartbeat_rate_hz: the vehicle's HEARTBEAT rate
    asked for (mode changes and losses of OFFBOARD show sooner; a refusal is only logged).
    offboard_prestream_s: set-points streamed before the switch to OFFBOARD [s].
    gcs_system_id / gcs_component_id: our MAVLink identity.
    signing_key_file: a 32-byte MAVLink 2 signing key (``drivers/mavlink_signing.py``): when set, every frame
    sent is signed and unsigned, badly signed and MAVLink 1 frames are refused (counted by reason, logged).
    forward_to: ``"<host>:<port>"`` (QGroundControl: ``"127.0.0.1:14550"``) gets a copy of every frame of the
    vehicles (``drivers/mavlink_forward.py``); what comes back is dropped unless ``forward_writable``.
    """

    setpoint_rate_hz: float = 20.0
    telemetry_rate_hz: float = 50.0
    status_rate_hz: float = 5.0
    min_rate_fraction: float = 0.5
    offboard_prestream_s: float = 0.2
    heartbeat_rate_hz: float = 5.0
    gcs_system_id: int = 255
    gcs_component_id: int = mavlink.MAV_COMP_ID_MISSIONPLANNER
    signing_key_file: str = ""
    forward_to: str = ""
    forward_writable: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.setpoint_rate_hz) and self.setpoint_rate_hz >= 10.0):
            raise ValueError(f"setpoint_rate_hz must be >= 10, got {self.setpoint_rate_hz!r}")
        for name in ("telemetry_rate_hz", "status_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 200):
                raise ValueError(f"{name} must be in (0, 200], got {v!r}")
        if not 0.0 <= self.min_rate_fraction <= 1.0:
            raise ValueError(f"min_rate_fraction must be in [0, 1], got {self.min_rate_fraction!r}")
        if not (math.isfinite(self.offboard_prestream_s) and self.offboard_prestream_s >= 0):
            raise ValueError(f"offboard_prestream_s must be >= 0, got {self.offboard_prestream_s!r}")
        if not 1 <= self.gcs_system_id <= 255:
            raise ValueError(f"gcs_system_id must be in 1..255, got {self.gcs_system_id!r}")
        if self.forward_to:
            parse_endpoint(self.forward_to)  # ValueError saying the form


@dataclass(frozen=True)
class MavlinkVehicleOptions:
    """A MAVLink vehicle. system_id: its source system id (1..254). component_id: its autopilot's (1).
    position_source: what its local position comes from (``gnss``, ``mocap``, ``vio``, ``simulation``).
    range_target: the target id its DISTANCE_SENSOR (a UWB or other range module reporting through the
    autopilot) measures; empty: DISTANCE_SENSOR is ignored. range_sigma_m: that sensor's 1-sigma [m] when
    the message's covariance is unknown. allow_unsafe_params: fly even when pre-flight finds a failsafe
    parameter unsafe (``drivers/px4_params.py``: an action that cuts the motors, a long offboard-loss time)."""

    system_id: int = 1
    component_id: int = mavlink.MAV_COMP_ID_AUTOPILOT1
    position_source: str = "gnss"
    range_target: str = ""
    range_sigma_m: float = 0.02
    allow_unsafe_params: bool = False
    autopilot: str = "auto"
    """``auto`` (the first heartbeat decides: PX4 or ArduPilot, ``drivers/ardupilot.py``), ``px4`` or
    ``ardupilot`` (a heartbeat of the other autopilot is refused and connect fails)."""

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 254:
            raise ValueError(f"system_id must be in 1..254, got {self.system_id!r}")
        if self.autopilot not in ("auto", "px4", "ardupilot"):
            raise ValueError(f"autopilot must be auto, px4 or ardupilot, got {self.autopilot!r}")




class MavlinkVehicle(OffboardSetpointVehicle):
    """One PX4 vehicle on a MAVLink link. State is changed under the link's lock.

    An ArduPilot heartbeat makes it a :class:`groundstation.drivers.ardupilot.ArduPilotVehicle` (the
    autopilot-specific parts below are class attributes and methods that one overrides)."""

    _LAND_MODE = "auto.land"
    _LOSS_PARAM = "COM_OF_LOSS_T"
    _PREFLIGHT_PARAMS: tuple[str, ...] = PX4_PARAMS
    _judge_param = staticmethod(judge_param)

    def __init__(self, link: MavlinkLink, agent_id: str, options: MavlinkVehicleOptions,
                 limits: VehicleLimits) -> None:
        self.agent_id = agent_id
        self.limits = limits
        self.options = options
        self._link = link
        self.capabilities = Capabilities(yaw_control=YawControl.ANGLE, altitude_hold=True,
                                         position_source=options.position_source, velocity_frame="native")
        self._connected = False
        self._peer: tuple[str, int] | None = None
        self._hb_wall_s: float | None = None
        self._hb_count = 0
        self._custom_mode = 0
        self._base_mode = 0
        self._landed: LandedState = LandedState.UNKNOWN
        self._battery_pct: float | None = None
        self._yaw_ned = 0.0
        self._armed_ack_wall_s: float | None = None
        self._z_ned = 0.0
        self._offset_s: float | None = None  # host clock - vehicle boot clock [s]
        self._lpn_count = 0
        self._bad_lpn = 0
        self._peer_wall_s = -1e18  # when the vehicle's address last sent a packet [s, monotonic]
        self._dup_wall_s: float | None = None
        self._dup_addr: tuple[str, int] | None = None
        self._acks: list[tuple[float, int, int]] = []  # (wall time, command, result)
        self._params: dict[str, tuple[float, float]] = {}  # name -> (value, wall time received)
        self._of_loss_t_s = 1.0
        # offboard and the watchdog
        self._state = OffboardState.IDLE
        self._cmd: VelocityCommand | None = None
        self._yaw_sp: float | None = None
        self._hold_since_s: float | None = None
        self._last_sent_wall_s: float | None = None
        self._active_since_wall_s = 0.0
        self._land_sent_wall_s: float | None = None
        self._detail = ""

    # ----------------------------------------------------------- helpers
    def _name(self) -> str:
        return f"MAVLink vehicle {self.agent_id!r} (system {self.options.system_id})"

    def _need(self) -> None:
        if not self._connected or not self._link.is_open:
            raise DriverError(f"{self._name()}: not connected")

    def _send(self, msg: mavlink.MAVLink_message) -> None:
        if self._peer is None:
            raise DriverError(f"{self._name()}: no address yet (no packet received from it)")
        self._link.send(msg, self._peer)

    @property
    def mode(self) -> str:
        return px4_mode_name(self._custom_mode) if self._hb_count else "unknown"

    @property
    def armed(self) -> bool:
        """The heartbeat's armed flag, or an ACCEPTED arm command newer than the last heartbeat."""
        if self._armed_ack_wall_s is not None and (self._hb_wall_s is None or self._armed_ack_wall_s > self._hb_wall_s):
            return True
        return bool(self._base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def _wait(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        """Wait on the link's condition until ``pred()`` (under the lock) holds or ``timeout_s`` passes [wall]."""
        end = time.monotonic() + timeout_s
        with self._link.cond:
            while not pred():
                left = end - time.monotonic()
                if left <= 0 or not self._link.is_open:
                    return pred()
                self._link.cond.wait(min(left, 0.05))
            return True

    def _command_long(self, command: int, params: tuple[float, ...], timeout_s: float, *,
                      final_ack: bool = False, retries: int = 3) -> int:
        """Send COMMAND_LONG and return its result. ``final_ack``: wait out a second ACK (DO_SET_MODE) and
        return the last one received within ``SECOND_ACK_WAIT_S``, never the first ACCEPTED alone."""
        p = list(params) + [0.0] * (7 - len(params))
        per_try = max(0.2, timeout_s / max(1, retries))
        for attempt in range(retries):
            t0 = time.monotonic()
            self._send(self._link.mav.command_long_encode(self.options.system_id, self.options.component_id,
                                                          command, attempt, *p))

            def got(t0: float = t0) -> list[int]:
                return [r for t, c, r in self._acks if t >= t0 and c == command]

            if not self._wait(lambda: bool(got()), per_try):
                continue
            if final_ack:  # PX4: ACCEPTED at once by the MAVLink module, then the commander's answer
                self._wait(lambda: len(got()) >= 2, min(0.25, per_try))
            with self._link.lock:
                res = got()
            return res[-1]
        raise DriverError(f"{self._name()}: no COMMAND_ACK for command {command} after {retries} tries")

    def _param(self, name: str, timeout_s: float) -> float | None:
        """A parameter's value (PARAM_REQUEST_READ), or None when the vehicle does not answer (PX4: unknown)."""
        t0 = time.monotonic()
        self._send(self._link.mav.param_request_read_encode(self.options.system_id, self.options.component_id,
                                                            name.encode(), -1))
        ok = self._wait(lambda: name in self._params and self._params[name][1] >= t0, timeout_s)
        return self._params[name][0] if ok else None

    def _set_param(self, name: str, value: float, ptype: int, timeout_s: float) -> None:
        wire = struct.unpack("<f", struct.pack("<i", int(value)))[0] if ptype == mavlink.MAV_PARAM_TYPE_INT32 \
            else float(value)
        for _ in range(3):
            t0 = time.monotonic()
            self._send(self._link.mav.param_set_encode(self.options.system_id, self.options.component_id,
                                                       name.encode(), wire, ptype))
            if self._wait(lambda t0=t0: name in self._params and self._params[name][1] >= t0, timeout_s / 3):
                if abs(self._params[name][0] - value) < 1e-4:
                    return
        raise DriverError(f"{self._name()}: parameter {name} could not be set to {value}")

    # ----------------------------------------------------------- the reader thread (lock held)
    def _on_message(self, msg: mavlink.MAVLink_message, addr: tuple[str, int], wall_s: float, host_s: float
                    ) -> Odometry | RangeReading | None:
        if self._peer is not None and addr != self._peer and wall_s - self._peer_wall_s < PEER_SILENT_S:
            # the same system id from a second address while the first is alive: two vehicles share it;
            # the second one is ignored (its telemetry is not ours, our commands never go to it)
            if self._dup_wall_s is None or wall_s - self._dup_wall_s >= DUPLICATE_MEMORY_S:
                log.error("%s: system id %d also arrives from %s (the vehicle is at %s): two vehicles share it; "
                          "ignoring the second", self._name(), self.options.system_id, addr, self._peer)
            self._dup_wall_s, self._dup_addr = wall_s, addr
            return None
        self._peer, self._peer_wall_s = addr, wall_s
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return None
            if self._hb_count == 0:  # the first heartbeat decides the autopilot (PX4 or ArduPilot)
                from groundstation.drivers.ardupilot import adopt_autopilot

                if not adopt_autopilot(self, msg.autopilot):
                    return None
            self._hb_wall_s, self._hb_count = wall_s, self._hb_count + 1
            self._custom_mode, self._base_mode = msg.custom_mode, msg.base_mode
            self._check_offboard(wall_s)
        elif kind == "COMMAND_ACK":
            self._acks.append((wall_s, msg.command, msg.result))
            del self._acks[:-64]
        elif kind == "EXTENDED_SYS_STATE":
            self._landed = _LANDED.get(msg.landed_state, LandedState.UNKNOWN)
        elif kind == "SYS_STATUS":
            self._battery_pct = None if msg.battery_remaining < 0 else float(msg.battery_remaining)
        elif kind == "ATTITUDE":
            self._yaw_ned = float(msg.yaw)
        elif kind == "PARAM_VALUE":
            pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            val = float(msg.param_value)
            if msg.param_type == mavlink.MAV_PARAM_TYPE_INT32:
                val = float(struct.unpack("<i", struct.pack("<f", msg.param_value))[0])
            self._params[pid] = (val, wall_s)
        elif kind == "DISTANCE_SENSOR":
            if not self._connected or not self.options.range_target or self._offset_s is None:
                return None
            cov = msg.covariance
            sigma = math.sqrt(cov) / 100.0 if 0 < cov < 255 else self.options.range_sigma_m
            return RangeReading(t_s=min(msg.time_boot_ms / 1000.0 + self._offset_s, host_s),
                                target_id=self.options.range_target, range_m=msg.current_distance / 100.0,
                                sigma_m=sigma)
        elif kind == "LOCAL_POSITION_NED":
            if not all(math.isfinite(float(c)) for c in (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)):
                self._bad_lpn += 1
                if self._bad_lpn == 1:
                    log.warning("%s: LOCAL_POSITION_NED with a non-finite value (not used; further ones counted)",
                                self._name())
                return None  # no odometry: the service sees the agent go stale and holds it
            self._lpn_count += 1
            self._z_ned = float(msg.z)
            boot_s = msg.time_boot_ms / 1000.0
            sample = host_s - boot_s
            if self._offset_s is None or sample < self._offset_s - 1.0 or sample > self._offset_s + 5.0:
                self._offset_s = sample  # first sample, or the vehicle rebooted
            else:
                self._offset_s = min(self._offset_s + 2e-5, sample)  # the fastest delivery; drifts slowly
            if not self._connected:
                return None
            return Odometry(t_s=min(boot_s + self._offset_s, host_s), position_m=(msg.x, msg.y, msg.z),
                            yaw_rad=self._yaw_ned, velocity_mps=(msg.vx, msg.vy, msg.vz),
                            position_sigma_m=None, position_source=self.options.position_source)
        return None

    def _check_offboard(self, wall_s: float) -> None:
        """A heartbeat: a vehicle we had in OFFBOARD that reports another mode is lost to us (no silent return)."""
        if self._state == OffboardState.ACTIVE and wall_s > self._active_since_wall_s and self.mode != "offboard":
            self._lose(f"vehicle left offboard (mode {self.mode})")
        if self._state == OffboardState.LANDING and not self.armed and self._landed is LandedState.ON_GROUND:
            self._state = OffboardState.IDLE

    def _lose(self, why: str) -> None:
        log.warning("%s: %s: set-point stream stopped; not resuming without resume_offboard()", self.agent_id, why)
        self._state, self._cmd, self._hold_since_s = OffboardState.LOST, None, None
        self._detail = f"{why}; resume_offboard() to fly again"

    # ----------------------------------------------------------- the stream thread (lock held)
    def _service(self, now_s: float, wall_s: float) -> None:
        """Watchdog and set-point for this vehicle, every stream period."""
        if not self._connected or self._peer is None:
            return
        st = self._state
        if st == OffboardState.LANDING:
            if (self.mode != self._LAND_MODE and self._landed not in (LandedState.LANDING, LandedState.ON_GROUND)
                    and (self._land_sent_wall_s is None or wall_s - self._land_sent_wall_s > 0.5)):
                self._send_land(wall_s)  # not seen landing yet: say it again
            return
        if st not in (OffboardState.ACTIVE, OffboardState.ENTERING):
            return
        if self._last_sent_wall_s is not None and wall_s - self._last_sent_wall_s > STREAM_GAP_FRACTION * \
                self._of_loss_t_s:
            self._lose(f"our set-point stream stalled for {wall_s - self._last_sent_wall_s:.2f} s "
                       f"(COM_OF_LOSS_T {self._of_loss_t_s:.2f} s)")
            return
        cmd = self._cmd
        if cmd is not None and now_s >= cmd.valid_until_s:
            log.info("%s: command deadline passed: holding (link watchdog)", self.agent_id)
            self._cmd, cmd, self._hold_since_s = None, None, cmd.valid_until_s
        if (st == OffboardState.ACTIVE and self._hold_since_s is not None
                and now_s - self._hold_since_s >= self._link.context.land_after_s):
            log.warning("%s: no command for %.1f s after the last deadline: landing (link watchdog)",
                        self.agent_id, now_s - self._hold_since_s)
            self._start_landing(wall_s)
            return
        v = (cmd.vx_mps, cmd.vy_mps, cmd.vz_mps) if cmd is not None else (0.0, 0.0, 0.0)
        yaw = self._yaw_sp
        mask = _VEL_YAW_MASK | (_IGNORE_YAW if yaw is None else 0)
        boot_ms = int((time.monotonic() - self._link.started_wall_s) * 1000) & 0xFFFFFFFF
        self._send(self._link.mav.set_position_target_local_ned_encode(
            boot_ms, self.options.system_id, self.options.component_id, mavlink.MAV_FRAME_LOCAL_NED, mask,
            0.0, 0.0, 0.0, v[0], v[1], v[2], 0.0, 0.0, 0.0, 0.0 if yaw is None else yaw, 0.0))
        self._last_sent_wall_s = wall_s

    def _send_land(self, wall_s: float) -> None:
        self._land_sent_wall_s = wall_s
        with contextlib.suppress(DriverError):
            self._send(self._link.mav.command_long_encode(self.options.system_id, self.options.component_id,
                                                          mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, math.nan,
                                                          math.nan, math.nan, math.nan))

    def _start_landing(self, wall_s: float) -> None:
        self._state, self._cmd, self._hold_since_s, self._last_sent_wall_s = OffboardState.LANDING, None, None, None
        self._send_land(wall_s)

    # ----------------------------------------------------------- lifecycle
    def connect(self, timeout_s: float) -> None:
        if not self._link.is_open:
            raise DriverError(f"{self._name()}: link not open")
        end = time.monotonic() + timeout_s
        if not self._wait(lambda: self._hb_count > 0, timeout_s):
            raise DriverError(f"{self._name()}: no heartbeat within {timeout_s:.1f} s on {self._link.uri}"
                              + (f" ({self._detail})" if self._detail else ""))
        o = self._link.options
        rates = {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: o.telemetry_rate_hz,
                 mavlink.MAVLINK_MSG_ID_ATTITUDE: o.telemetry_rate_hz,
                 mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: o.status_rate_hz,
                 mavlink.MAVLINK_MSG_ID_SYS_STATUS: o.status_rate_hz}
        if self.options.range_target:
            rates[mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR] = o.telemetry_rate_hz
        rates[mavlink.MAVLINK_MSG_ID_HEARTBEAT] = o.heartbeat_rate_hz
        for mid, hz in rates.items():
            res = self._command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (mid, 1e6 / hz),
                                     max(0.3, end - time.monotonic()))
            if res != mavlink.MAV_RESULT_ACCEPTED and mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                log.info("%s: a faster HEARTBEAT refused (result %s): mode changes show within 1 s", self.agent_id,
                         res)
            elif res != mavlink.MAV_RESULT_ACCEPTED:
                raise DriverError(f"{self._name()}: SET_MESSAGE_INTERVAL {mid} refused (result {res})")
        # check the rate arrives (after the change took effect)
        time.sleep(0.05)

        def positions() -> int:
            with self._link.lock:
                return self._lpn_count

        hz = measured_rate_hz(positions, o.min_rate_fraction * o.telemetry_rate_hz, end)
        if hz < o.min_rate_fraction * o.telemetry_rate_hz:
            raise DriverError(f"{self._name()}: LOCAL_POSITION_NED arrives at {hz:.1f} Hz, "
                              f"{o.telemetry_rate_hz:.0f} Hz requested")
        loss = self._param(self._LOSS_PARAM, min(1.0, max(0.2, end - time.monotonic())))
        with self._link.lock:
            if loss is not None and math.isfinite(loss) and loss > 0:
                self._of_loss_t_s = loss
            self._connected = True
            n1 = self._lpn_count
        self._link.measured_rates_hz[self.agent_id] = hz
        self._wait(lambda: self._lpn_count > n1, 0.5)  # the first odometry is pushed before connect returns

    def preflight(self, timeout_s: float) -> tuple[PreflightCheck, ...]:
        self._need()
        checks = [PreflightCheck("battery", self._battery_pct is None or self._battery_pct >= 20.0,
                                 "unknown" if self._battery_pct is None else f"{self._battery_pct:.0f} %"),
                  PreflightCheck("heartbeat", self._hb_wall_s is not None
                                 and time.monotonic() - self._hb_wall_s < HEARTBEAT_LOST_S, self.mode)]
        dup = self._duplicate_seen(time.monotonic())
        checks.append(PreflightCheck("unique system id", dup is None, dup or f"system {self.options.system_id}"))
        per = max(0.2, timeout_s / 5)
        for name in self._PREFLIGHT_PARAMS:
            val = self._param(name, per)
            safe, why = self._judge_param(name, val)
            if not safe and self.options.allow_unsafe_params and val is not None:
                safe, why = True, f"{why}; flown anyway (allow_unsafe_params)"
            elif not safe and val is not None:
                why += "; set the vehicle option allow_unsafe_params = true to fly anyway"
            checks.append(PreflightCheck(f"param {name}", safe, why))
        return tuple(checks)

    def _duplicate_seen(self, wall_s: float) -> str | None:
        """Another source of this system id within the last DUPLICATE_MEMORY_S, else None."""
        if self._dup_wall_s is not None and wall_s - self._dup_wall_s < DUPLICATE_MEMORY_S:
            return (f"system id {self.options.system_id} is sent from {self._dup_addr} as well as from "
                    f"{self._peer}: two vehicles share it (set MAV_SYS_ID)")
        return None

    def arm(self, timeout_s: float) -> None:
        self._need()
        end = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < end:
            if self.armed:
                return
            last = self._command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), max(0.2, end - time.monotonic()),
                                      retries=1)
            if last == mavlink.MAV_RESULT_ACCEPTED:  # the heartbeat confirms it (or not) within a period
                with self._link.lock:
                    self._armed_ack_wall_s = time.monotonic()
                return
            time.sleep(min(0.5, max(0.0, end - time.monotonic())))  # PX4 denies until its estimator settles
        raise DriverError(f"{self._name()}: not armed within {timeout_s:.1f} s (last result {last})")

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        self._need()
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise DriverError(f"{self._name()}: bad take-off altitude {altitude_m!r}")
        if not self.armed:
            raise DriverError(f"{self._name()}: take-off refused, not armed")
        end = time.monotonic() + timeout_s
        self._set_param("MIS_TAKEOFF_ALT", altitude_m, mavlink.MAV_PARAM_TYPE_REAL32, min(1.0, timeout_s / 4))
        res = self._command_long(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan, math.nan),
                                 max(0.3, end - time.monotonic()))
        if res != mavlink.MAV_RESULT_ACCEPTED:
            raise DriverError(f"{self._name()}: take-off refused (result {res})")
        climbed = self._takeoff_done(altitude_m, time.monotonic())
        if not self._wait(climbed, max(0.0, end - time.monotonic())):
            raise DriverError(f"{self._name()}: take-off did not finish within {timeout_s:.1f} s "
                              f"(mode {self.mode}, {self._landed})")
        self._enter_offboard(end)
        with self._link.lock:
            self._hold_since_s = self._link.context.clock()  # the watchdog lands it if no command ever comes

    def _enter_offboard(self, end_wall_s: float) -> None:
        """Stream zero set-points, switch to OFFBOARD, trust only the final ACK, confirm from a heartbeat."""
        with self._link.lock:
            self._state, self._cmd, self._yaw_sp, self._detail = OffboardState.ENTERING, None, None, ""
            self._last_sent_wall_s = None
        time.sleep(self._link.options.offboard_prestream_s)
        last: Any = None
        while time.monotonic() < end_wall_s:
            with self._link.lock:
                if self._state != OffboardState.ENTERING:
                    raise DriverError(f"{self._name()}: offboard entry interrupted ({self._detail or self._state})")
            t0 = time.monotonic()
            last = self._command_long(mavlink.MAV_CMD_DO_SET_MODE,
                                      (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_OFFBOARD, 0),
                                      max(0.3, end_wall_s - time.monotonic()), final_ack=True)
            if last == mavlink.MAV_RESULT_ACCEPTED and self._wait(
                    lambda t0=t0: self._hb_wall_s is not None and self._hb_wall_s > t0 and self.mode == "offboard",
                    max(0.0, min(2.5, end_wall_s - time.monotonic()))):
                with self._link.lock:
                    self._state, self._active_since_wall_s = OffboardState.ACTIVE, time.monotonic()
                return
            time.sleep(0.2)
        with self._link.lock:
            self._state = OffboardState.IDLE
        raise DriverError(f"{self._name()}: OFFBOARD not entered (last result {last}, mode {self.mode})")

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
            self._start_landing(time.monotonic())

    def emergency_stop(self) -> None:
        self._need()
        with self._link.lock:
            self._state, self._cmd = OffboardState.IDLE, None
            self._send(self._link.mav.command_long_encode(self.options.system_id, self.options.component_id,
                                                          mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0,
                                                          FORCE_DISARM_MAGIC, 0, 0, 0, 0, 0))

    telemetry_lost_s = HEARTBEAT_LOST_S

    def _telemetry_wall_s_last(self) -> float | None:
        return self._hb_wall_s


@register_link(*TRANSPORT_SCHEMES)
class MavlinkLink(Link):
    """``mavlink+udpin://<host>:<port>``: one UDP socket bound there, vehicles by source system id.

    ``mavlink+udpout://``, ``mavlink+tcp://`` and ``mavlink+serial://`` talk to one peer through pymavlink's
    mavutil instead (``drivers/mavlink_transport.py``); the rest of the link is the same."""

    scheme = "mavlink+udpin"
    Options = MavlinkLinkOptions
    VehicleOptions = MavlinkVehicleOptions

    def __init__(self, uri: str, options: MavlinkLinkOptions, context: LinkContext) -> None:
        super().__init__(uri, options, context)
        self.endpoint = parse_uri(uri)  # DriverError showing the expected form
        self.bind = (self.endpoint.host, self.endpoint.port)
        self.lock = threading.RLock()
        self.cond = threading.Condition(self.lock)
        self.mav = mavlink.MAVLink(None, srcSystem=options.gcs_system_id, srcComponent=options.gcs_component_id)
        self.mav.robust_parsing = True
        self._rx = mavlink.MAVLink(None, srcSystem=options.gcs_system_id, srcComponent=options.gcs_component_id)
        self._rx.robust_parsing = True
        self._sock: Any = None  # a UDP socket (udpin) or a PeerConnection shaped like one
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._kick = threading.Event()
        self._threads: list[threading.Thread] = []
        self._by_sysid: dict[int, MavlinkVehicle] = {}
        self.is_open = False
        self.started_wall_s = time.monotonic()
        self.measured_rates_hz: dict[str, float] = {}
        self.signing: LinkSigning | None = None
        """MAVLink 2 signing (link option ``signing_key_file``; set up at open): its ``refused_counts`` by reason."""
        self.forwarder: MavlinkForwarder | None = None
        """Forwarding to ``forward_to`` (set up at open): its counters of frames sent and dropped."""
        self.sent_setpoint_periods_s: list[float] = []

    def add_vehicle(self, agent_id: str, options: Any, limits: VehicleLimits) -> MavlinkVehicle:
        opts = options if isinstance(options, MavlinkVehicleOptions) else MavlinkVehicleOptions(**(options or {}))
        if opts.system_id in self._by_sysid:
            other = self._by_sysid[opts.system_id].agent_id
            raise DriverError(f"{self.uri}: system id {opts.system_id} is already {other!r}'s "
                              "(two vehicles with one id get merged)")
        if opts.autopilot == "ardupilot":
            from groundstation.drivers.ardupilot import ArduPilotVehicle

            veh: MavlinkVehicle = ArduPilotVehicle(self, agent_id, opts, limits)
        else:
            veh = MavlinkVehicle(self, agent_id, opts, limits)
        self.vehicles[agent_id] = veh
        self._by_sysid[opts.system_id] = veh
        return veh

    def open(self, timeout_s: float) -> None:
        if self.is_open:
            return
        if self.options.signing_key_file and self.signing is None:
            self.signing = LinkSigning.from_file(self.options.signing_key_file)  # DriverError naming the file
            self.signing.apply(self.mav, self._rx)
        if self.endpoint.scheme != "mavlink+udpin":
            sock: Any = PeerConnection(self.endpoint, timeout_s)  # DriverError if it cannot connect
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind(self.bind)
            except OSError as exc:
                sock.close()
                raise DriverError(f"{self.uri}: cannot bind UDP {self.bind[0]}:{self.bind[1]} ({exc})") from None
        sock.settimeout(0.05)
        if self.options.forward_to:
            fwd = MavlinkForwarder(parse_endpoint(self.options.forward_to), self.options.forward_writable,
                                   self._forward_uplink, self.uri)
            try:
                fwd.open()
            except DriverError:
                sock.close()
                raise
            self.forwarder = fwd
        self._sock = sock
        self._stop.clear()
        self.is_open = True
        self.started_wall_s = time.monotonic()
        self._threads = [threading.Thread(target=self._read, name=f"mavlink-rx {self.uri}", daemon=True),
                         threading.Thread(target=self._stream, name=f"mavlink-stream {self.uri}", daemon=True)]
        for th in self._threads:
            th.start()

    def close(self) -> None:
        if not self.is_open:
            return
        self._stop.set()
        self._kick.set()
        for th in self._threads:
            if th is not threading.current_thread():
                th.join(2.0)
        with self.lock:
            self.is_open = False
            for v in self._by_sysid.values():
                v._connected = False
                v._state = OffboardState.IDLE
            self.cond.notify_all()
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
        if self.forwarder is not None:
            self.forwarder.close()
            self.forwarder = None
        self._threads = []

    def send(self, msg: mavlink.MAVLink_message, addr: tuple[str, int]) -> None:
        """Pack ``msg`` (our system id, the next sequence number) and send it to ``addr``. Raises DriverError."""
        sock = self._sock
        if sock is None or not self.is_open:
            raise DriverError(f"{self.uri}: link not open")
        with self._send_lock:
            data = msg.pack(self.mav)
            try:
                sock.sendto(data, addr)
            except OSError as exc:
                raise DriverError(f"{self.uri}: send to {addr} failed ({exc})") from None

    def _forward_uplink(self, msg: mavlink.MAVLink_message) -> None:
        """A message from the forwarding endpoint (``forward_writable``): to its target vehicle, or all (0), as ours."""
        target = int(getattr(msg, "target_system", 0) or 0)
        with self.lock:
            peers = [v._peer for s, v in self._by_sysid.items() if v._peer is not None and target in (0, s)]
        for addr in peers:
            self.send(msg, addr)

    def kick(self) -> None:
        """Wake the stream thread now (a new command or a hold is sent at once, not at the next period)."""
        self._kick.set()

    def _read(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            wall, host = time.monotonic(), self.context.clock()
            try:
                msgs = self._rx.parse_buffer(data) or []
            except mavlink.MAVError:
                continue
            pushes: list[tuple[str, Odometry | RangeReading]] = []
            forward: list[bytes] = []
            with self.lock:
                for msg in msgs:
                    if self.signing is not None and self.signing.refused(msg, addr, self.uri):
                        continue
                    veh = self._by_sysid.get(msg.get_srcSystem())
                    if veh is None or msg.get_srcComponent() != veh.options.component_id:
                        continue
                    od = veh._on_message(msg, addr, wall, host)
                    if self.forwarder is not None and veh._peer == addr:
                        forward.append(bytes(msg.get_msgbuf()))  # the vehicle's own frame (a twin's is not)
                    if od is not None:
                        pushes.append((veh.agent_id, od))
                self.cond.notify_all()
            if forward and self.forwarder is not None:
                self.forwarder.downlink(forward)
            pushes.sort(key=lambda p: isinstance(p[1], Odometry))  # ranges first (the contract's order)
            for aid, od in pushes:
                try:
                    if isinstance(od, RangeReading):
                        self.context.sink.ranges(aid, [od])
                    else:
                        self.context.sink.odometry(aid, od)
                except Exception:  # the sink's problem must not stop the reader
                    log.exception("%s: the telemetry sink raised", aid)

    def _stream(self) -> None:
        period = 1.0 / self.options.setpoint_rate_hz
        next_hb = time.monotonic()
        next_sp = time.monotonic()
        last = None
        while not self._stop.is_set():
            self._kick.wait(max(0.0, next_sp - time.monotonic()))
            kicked = self._kick.is_set()
            self._kick.clear()
            if self._stop.is_set():
                return
            wall = time.monotonic()
            if not kicked and wall < next_sp:
                continue
            if wall >= next_hb:
                next_hb = wall + 1.0
                self._heartbeat()
            with self.lock:
                # the clocks are read with the lock held: a stall before it must show as a gap in the stream
                wall, now = time.monotonic(), self.context.clock()
                for v in self._by_sysid.values():
                    try:
                        v._service(now, wall)
                    except DriverError as exc:
                        log.warning("%s: %s", v.agent_id, exc)
            if last is not None and not kicked:
                self.sent_setpoint_periods_s.append(wall - last)
                del self.sent_setpoint_periods_s[:-1000]
            if not kicked:
                last = wall
                next_sp += period
                if next_sp < wall:
                    next_sp = wall + period

    def _heartbeat(self) -> None:
        msg = self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                        mavlink.MAV_STATE_ACTIVE)
        with self.lock:
            peers = {v._peer for v in self._by_sysid.values() if v._peer is not None}
            fixed = getattr(self._sock, "fixed_peer", None)  # udpout, tcp, serial: the one peer, heard or not yet
            if fixed is not None:
                peers = {fixed}
        for addr in peers:
            with contextlib.suppress(DriverError):
                self.send(msg, addr)
