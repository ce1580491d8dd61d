"""The ArduPilot-like personality of the MAVLink vehicle emulator: an ArduCopter in GUIDED, on loopback.

Chosen per vehicle with ``EmulatedVehicle(..., autopilot="ardupilot")`` (see
:mod:`groundstation.sitl.mavlink_emulator`, which owns the sockets, the thread and the telemetry
streams; this module only changes the autopilot's rules). What it reproduces of ArduCopter 4.x
(its documentation and source, **not** measured here: no ArduPilot SITL is installed on this machine):

- HEARTBEAT with ``MAV_AUTOPILOT_ARDUPILOTMEGA``, ``MAV_TYPE_QUADROTOR``, ``custom_mode`` = the
  ArduCopter mode number (:data:`COPTER_MODES`: STABILIZE 0, ALT_HOLD 2, AUTO 3, GUIDED 4, LOITER 5,
  RTL 6, LAND 9, POSHOLD 16, BRAKE 17, SMART_RTL 21) and ``base_mode`` with CUSTOM_MODE_ENABLED,
  STABILIZE_ENABLED, MANUAL_INPUT_ENABLED, GUIDED_ENABLED in the guided-like modes and SAFETY_ARMED;
  it boots in STABILIZE;
- MAV_CMD_DO_SET_MODE (param1 CUSTOM_MODE_ENABLED, param2 the mode number) acknowledged **once**
  (ACCEPTED, or FAILED for a mode it does not fly);
- arming (MAV_CMD_COMPONENT_ARM_DISARM) FAILED before ``ready_after_s`` (pre-arm checks) and in RTL,
  LAND, BRAKE, AUTO; an armed vehicle that has not taken off disarms after ``DISARM_DELAY`` (10 s);
- MAV_CMD_NAV_TAKEOFF only in GUIDED, armed and on the ground (else FAILED), to param7 [m above
  home]; the vehicle stays in GUIDED once there;
- SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) obeyed in GUIDED only: a **velocity** target
  (position ignored in ``type_mask``) times out after ``GUID_TIMEOUT`` [s] (3 s) and the vehicle
  then stops and holds; a **position** target (velocity ignored) is flown to at :data:`WPNAV_SPEED_MPS`
  and never times out; the yaw is taken unless ignored;
- the GCS failsafe: with ``FS_GCS_ENABLE`` != 0, an armed vehicle in the air that received a GCS
  heartbeat (from system ``SYSID_MYGCS``, 255) and then none for ``FS_GCS_TIMEOUT`` [s] switches to
  RTL (1..4, 6) or LAND (5, 7); heartbeats coming back do not restore the previous mode;
- MAV_CMD_NAV_LAND and MAV_CMD_NAV_RETURN_TO_LAUNCH as mode changes (LAND disarms on touch-down; another
  mode chosen while still in the air stops the descent);
- AUTOPILOT_VERSION (MAV_CMD_REQUEST_MESSAGE) with ArduPilot's capabilities, PARAM_ENCODE_C_CAST among them;
- the parameter protocol with ArduPilot's encoding: the float field carries the value **cast** to
  float whatever its type (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST``), never PX4's byte-wise
  INT32; the types are ArduPilot's (FS_GCS_ENABLE and FENCE_ENABLE INT8, GUID_TIMEOUT REAL32,
  LOG_BITMASK INT32, ...); an unknown parameter gets no reply.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from groundstation.sitl.mavlink_emulator import (
    FORCE_DISARM_MAGIC,
    IGNORE_POS,
    IGNORE_VEL,
    IGNORE_YAW,
    INT32,
    REAL32,
    RTL_SPEED_MPS,
    TAKEOFF_CLIMB_MPS,
    _Autopilot,
)

INT8, INT16 = mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16

COPTER_MODES: dict[str, int] = {"stabilize": 0, "acro": 1, "alt_hold": 2, "auto": 3, "guided": 4, "loiter": 5,
                                "rtl": 6, "circle": 7, "land": 9, "drift": 11, "sport": 13, "poshold": 16,
                                "brake": 17, "smart_rtl": 21}
"""ArduCopter's mode numbers (``ArduCopter/mode.h``), by the lower-case name this project uses."""
FLOWN_MODES = {"stabilize", "alt_hold", "guided", "loiter", "rtl", "land", "poshold", "brake", "smart_rtl"}
"""The modes the emulator flies (DO_SET_MODE to another one fails)."""
GUIDED_LIKE = {"auto", "rtl", "loiter", "guided", "circle", "poshold", "brake", "smart_rtl"}
"""Modes whose heartbeat carries MAV_MODE_FLAG_GUIDED_ENABLED (ArduCopter's ``base_mode()``)."""
NOT_ARMABLE = {"rtl", "land", "brake", "auto", "smart_rtl"}

DEFAULT_PARAMS: dict[str, tuple[float, int]] = {
    "FS_GCS_ENABLE": (0, INT8),      # GCS failsafe: 0 disabled (the default), 1 RTL, 5 land, ...
    "FS_GCS_TIMEOUT": (5.0, REAL32),  # s without a GCS heartbeat before the GCS failsafe
    "GUID_TIMEOUT": (3.0, REAL32),   # s: a GUIDED velocity target times out (position targets never do)
    "FENCE_ENABLE": (0, INT8),       # geofence: 0 off (the default)
    "FENCE_ACTION": (1, INT8),       # 1 RTL or land
    "FENCE_RADIUS": (300.0, REAL32),  # m
    "FENCE_ALT_MAX": (100.0, REAL32),  # m
    "SYSID_MYGCS": (255, INT16),     # the GCS whose heartbeats keep the GCS failsafe off
    "DISARM_DELAY": (10, INT8),      # s armed on the ground before disarming by itself
    "LOG_BITMASK": (176126, INT32),  # an INT32: cast to float on the wire, not byte-wise
}
"""The parameters of the ArduPilot personality: name -> (ArduCopter's default, MAV_PARAM_TYPE)."""

ARDUPILOT_CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                          | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                          | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                          | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                          | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                          | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                          | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
                          | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                          | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
                          | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
"""AUTOPILOT_VERSION.capabilities of the ArduPilot personality (parameters cast to float: PARAM_ENCODE_C_CAST)."""

WPNAV_SPEED_MPS = 5.0
"""Horizontal speed towards a GUIDED position target [m/s] (WPNAV_SPEED, capped by the vehicle's limit)."""

PROFILE: dict[int, float] = {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 4.0,
                             mavlink.MAVLINK_MSG_ID_ATTITUDE: 4.0, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
                             mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0}
"""Default rates [Hz] before any SET_MESSAGE_INTERVAL (a telemetry port's SRx_* stream rates)."""


def copter_mode_name(custom_mode: int) -> str:
    """``"guided"``, ``"land"``, ... from an ArduCopter custom mode number (``"unknown"`` otherwise)."""
    return {v: k for k, v in COPTER_MODES.items()}.get(custom_mode, "unknown")


class ArduCopterAutopilot(_Autopilot):
    """The ArduCopter-like state machine of one emulated vehicle (the emulator's thread, or under its lock)."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.params = dict(DEFAULT_PARAMS)
        self.rates_hz = dict(PROFILE)
        if self.spec.range_target is not None:
            self.rates_hz[mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR] = 10.0
        self.copter_mode = "stabilize"
        self.vel_target_ned: tuple[float, float, float] | None = None
        self.vel_target_s: float | None = None
        self.pos_target_world: np.ndarray | None = None
        self.last_gcs_hb_s: float | None = None
        self.gcs_failsafe = False
        self.armed_on_ground_s: float | None = None
        self.velocity_timeouts = 0

    # ------------------------------------------------------------- modes
    @property
    def mode(self) -> str:
        return self.copter_mode

    def set_copter_mode(self, name: str) -> None:
        self.copter_mode = name
        self.vel_target_ned = self.vel_target_s = self.pos_target_world = None
        self.setpoint_yaw = None
        if name == "land" and self.sim.flying:
            self.sim.landing, self.sim.climb_to_m = True, None
        elif self.sim.landing and self.sim.flying:
            self.sim.landing = False  # another mode out of LAND in the air: it stops descending and holds

    def land(self) -> None:
        self.set_copter_mode("land")

    # ------------------------------------------------------------- incoming
    def handle(self, msg: mavlink.MAVLink_message, now_s: float) -> None:
        name = msg.get_type()
        if name == "HEARTBEAT" and msg.get_srcSystem() == int(self.params["SYSID_MYGCS"][0]):
            self.last_gcs_hb_s = now_s
        target = getattr(msg, "target_system", None)
        if name in ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET") and target in (None, 0, self.sysid):
            self.received.append(name)
            self.param_message(msg)
            return
        super().handle(msg, now_s)

    def param_message(self, msg: mavlink.MAVLink_message) -> None:
        names = list(self.params)
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            for pid in names:
                self.param_value(pid)
            return
        pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        if kind == "PARAM_REQUEST_READ" and msg.param_index >= 0:
            pid = names[msg.param_index] if msg.param_index < len(names) else ""
        if pid not in self.params:
            return  # unknown: no reply
        if kind == "PARAM_SET":
            ptype = self.params[pid][1]
            value = float(msg.param_value)  # the C cast: a float whatever the type
            self.params[pid] = (float(round(value)) if ptype != REAL32 else value, ptype)
        self.param_value(pid)

    def param_value(self, pid: str) -> None:
        value, ptype = self.params[pid]
        names = list(self.params)
        self.send(self.mav.param_value_encode(pid.encode(), float(value), ptype, len(names), names.index(pid)))

    def command(self, msg: mavlink.MAVLink_message, now_s: float) -> None:
        c, s = msg.command, self.sim
        if c in (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE,
                 mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            super().command(msg, now_s)  # rates and requested messages: as the PX4 personality
        elif c == mavlink.MAV_CMD_DO_SET_MODE:
            name = copter_mode_name(int(msg.param2))
            if not int(msg.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or name not in FLOWN_MODES:
                self.ack(c, mavlink.MAV_RESULT_FAILED)
                return
            self.set_copter_mode(name)
            self.ack(c, mavlink.MAV_RESULT_ACCEPTED)  # one ACK (PX4 sends two)
        elif c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 >= 0.5:
                if s.armed:
                    self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
                elif now_s - self.emu.started_s < self.spec.ready_after_s or self.copter_mode in NOT_ARMABLE:
                    self.ack(c, mavlink.MAV_RESULT_FAILED)  # "PreArm: ..." or "Mode not armable"
                else:
                    s.armed, self.armed_on_ground_s = True, now_s
                    self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
            elif msg.param2 == FORCE_DISARM_MAGIC:
                s.armed = s.flying = s.landing = False
                s.climb_to_m = None
                s.position_m[2] = min(float(s.position_m[2]), self.frame.params.origin_m[2])  # it falls
                self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
            elif s.flying:
                self.ack(c, mavlink.MAV_RESULT_FAILED)
            else:
                s.armed = False
                self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
        elif c == mavlink.MAV_CMD_NAV_TAKEOFF:
            alt = float(msg.param7)
            if self.copter_mode != "guided" or not s.armed or s.flying or not (math.isfinite(alt) and alt > 0):
                self.ack(c, mavlink.MAV_RESULT_FAILED)
                return
            s.flying, s.landing = True, False
            s.climb_to_m, s.climb_mps = self.frame.params.origin_m[2] + alt, TAKEOFF_CLIMB_MPS
            s.command((0.0, 0.0, 0.0), None)
            self.armed_on_ground_s = None
            self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
        elif c == mavlink.MAV_CMD_NAV_LAND:
            self.set_copter_mode("land")
            self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
        elif c == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self.set_copter_mode("rtl")
            self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
        else:
            self.ack(c, mavlink.MAV_RESULT_UNSUPPORTED)

    def setpoint(self, msg: mavlink.MAVLink_message, now_s: float) -> None:
        s = self.sim
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED or self.copter_mode != "guided":
            return  # ArduCopter takes targets in GUIDED only
        if not s.flying or s.taking_off or s.landing:
            return
        mask = msg.type_mask
        self.last_setpoint_s = now_s
        if not mask & IGNORE_POS:
            pos = (msg.x, msg.y, msg.z)
            if all(math.isfinite(x) for x in pos):
                self.pos_target_world = np.array(self.frame.position_to_world(pos), dtype=float)
                self.vel_target_ned = self.vel_target_s = None
        elif not mask & IGNORE_VEL:
            vel = (msg.vx, msg.vy, msg.vz)
            if all(math.isfinite(x) for x in vel):
                self.vel_target_ned, self.vel_target_s = vel, now_s
                self.pos_target_world = None
        if not mask & IGNORE_YAW and math.isfinite(msg.yaw):
            self.setpoint_yaw = msg.yaw

    # ------------------------------------------------------------- the autopilot, every step
    def step(self, now_s: float, dt_s: float) -> None:
        s = self.sim
        self.check_gcs_failsafe(now_s)
        if s.armed and not s.flying and self.armed_on_ground_s is not None \
                and now_s - self.armed_on_ground_s >= self.params["DISARM_DELAY"][0] > 0:
            s.armed, self.armed_on_ground_s = False, None  # ArduCopter disarms by itself on the ground
        yaw = None if self.setpoint_yaw is None else self.frame.yaw_to_world(self.setpoint_yaw)
        if s.taking_off or s.landing or not s.flying:
            pass
        elif self.copter_mode == "guided" and self.pos_target_world is not None:
            d = self.pos_target_world - s.position_m
            dist = float(np.linalg.norm(d))
            v = np.zeros(3) if dist < 1e-3 else d / dist * min(WPNAV_SPEED_MPS, dist / max(dt_s, 1e-3))
            s.command((float(v[0]), float(v[1]), float(v[2])), yaw)
        elif self.copter_mode == "guided" and self.vel_target_s is not None:
            if now_s - self.vel_target_s >= self.params["GUID_TIMEOUT"][0]:
                self.vel_target_ned = self.vel_target_s = None  # the velocity target timed out: stop
                self.velocity_timeouts += 1
                s.command((0.0, 0.0, 0.0), yaw)
            else:
                assert self.vel_target_ned is not None
                s.command(self.frame.velocity_to_world(self.vel_target_ned), yaw)
        elif self.copter_mode in ("rtl", "smart_rtl"):
            home = np.array(self.frame.params.origin_m[:2])
            d = home - s.position_m[:2]
            dist = float(np.linalg.norm(d))
            if dist < 0.2:
                self.set_copter_mode("land")
            else:
                v = d / dist * min(RTL_SPEED_MPS, dist / max(dt_s, 1e-3))
                s.command((float(v[0]), float(v[1]), 0.0), None)
        else:
            s.command((0.0, 0.0, 0.0), yaw if self.copter_mode == "guided" else None)  # hold
        s.integrate(dt_s)
        self.stream(now_s)

    def check_gcs_failsafe(self, now_s: float) -> None:
        act = int(self.params["FS_GCS_ENABLE"][0])
        if self.last_gcs_hb_s is None or act == 0:
            return
        lost = now_s - self.last_gcs_hb_s >= self.params["FS_GCS_TIMEOUT"][0]
        if not lost:
            self.gcs_failsafe = False  # cleared; the mode it switched to stays
            return
        if self.gcs_failsafe or not (self.sim.armed and self.sim.flying) or self.copter_mode in ("land", "rtl"):
            return
        self.gcs_failsafe = True
        self.set_copter_mode("land" if act in (5, 7) else "rtl")

    def autopilot_version(self) -> mavlink.MAVLink_message:
        """AUTOPILOT_VERSION as ArduCopter 4.5 advertises itself: parameters as C casts, not byte-wise."""
        zeros8 = [0] * 8
        version = (4 << 24) | (5 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
        return self.mav.autopilot_version_encode(ARDUPILOT_CAPABILITIES, version, 0, 0, 0, zeros8, zeros8, zeros8,
                                                 0, 0, 2000 + self.sysid)

    def telemetry(self, mid: int, now_s: float) -> mavlink.MAVLink_message | None:
        if mid != mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return super().telemetry(mid, now_s)
        s = self.sim
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                | (mavlink.MAV_MODE_FLAG_GUIDED_ENABLED if self.copter_mode in GUIDED_LIKE else 0)
                | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if s.armed else 0))
        state = mavlink.MAV_STATE_CRITICAL if self.gcs_failsafe else (
            mavlink.MAV_STATE_ACTIVE if s.flying else mavlink.MAV_STATE_STANDBY)
        return self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                         COPTER_MODES[self.copter_mode], state)
