"""A MAVLink 2 vehicle emulator on UDP loopback, PX4-like: the vehicles of a SITL world, flown over MAVLink.

Each emulated vehicle has a system id, its own UDP socket on ``127.0.0.1`` (an ephemeral port, like
a PX4 SITL instance's) and a remote address it streams to (``127.0.0.1:14540+i`` for PX4 instance
``i``; the driver's ``udpin`` port). It answers whoever sent to it last, as PX4 does. Packing and
parsing go through pymavlink's generated ``pymavlink.dialects.v20.common.MAVLink`` class, from bytes.

What it reproduces of a real PX4 (``../shared/px4-sitl/README.md`` and issue 8, measured there):

- HEARTBEAT with ``MAV_AUTOPILOT_PX4``, ``MAV_TYPE_QUADROTOR`` and PX4's custom mode
  (``main_mode << 16 | sub_mode << 24``; :data:`PX4_MAIN`, :data:`PX4_AUTO_SUB`), 1 Hz;
- HEARTBEAT at 1 Hz whatever is asked (SET_MESSAGE_INTERVAL for it: FAILED, as the real PX4 answers);
  the ground mode is AUTO_LOITER, as the real PX4 SITL reports it without RC;
- LOCAL_POSITION_NED (30 Hz, the offboard/API link's rate; 1 Hz with ``profile="normal"``, a GCS
  link's), ATTITUDE, EXTENDED_SYS_STATE (landed state), SYS_STATUS (battery) at default rates, and
  at the rates SET_MESSAGE_INTERVAL asks for (up to :data:`MAX_RATE_HZ`);
- COMMAND_LONG answered by COMMAND_ACK; MAV_CMD_DO_SET_MODE acknowledged **twice**: ACCEPTED at
  once (the MAVLink module), then the commander's real answer :data:`SECOND_ACK_DELAY_S` later;
- OFFBOARD only with a recent set-point stream (the last SET_POSITION_TARGET_LOCAL_NED less than
  COM_OF_LOSS_T old); arming in OFFBOARD refused without one;
- in OFFBOARD, COM_OF_LOSS_T [s] without set-points: fall back by COM_OBL_RC_ACT (0..2 mean a
  manual mode, which without RC becomes RTL; 3 RTL; 4 land; 5 hold), and **return to OFFBOARD by
  itself** as soon as set-points resume, unless a mode was commanded since (as the real PX4 does);
- MAV_CMD_NAV_TAKEOFF (to MIS_TAKEOFF_ALT above home when param 7 is NaN, else param 7 [m AMSL]
  with home at ``home_amsl_m``), then AUTO_LOITER; MAV_CMD_NAV_LAND (descend, disarm on the ground);
  MAV_CMD_COMPONENT_ARM_DISARM (21196 in param 2 forces a disarm: the motors stop in the air);
- the parameter protocol (PARAM_REQUEST_READ / _LIST, PARAM_SET -> PARAM_VALUE; INT32 values
  byte-wise in the float field, as PX4 encodes them) for COM_OF_LOSS_T, COM_OBL_RC_ACT, NAV_DLL_ACT,
  MIS_TAKEOFF_ALT; a request for an unknown parameter gets **no reply**;
- SET_POSITION_TARGET_LOCAL_NED velocity (and yaw) set-points in the vehicle's local NED frame
  (:class:`EmulatedVehicle` ``native``: its origin and rotation in the world) moving the world's
  :class:`~groundstation.sitl.world.SimVehicle`; position set-points are not emulated;
- optional DISTANCE_SENSOR ranges [cm] to one target of the world;
- what MAVSDK asks of an autopilot (found by running ``mavsdk`` 4.1 against it): MAV_CMD_REQUEST_MESSAGE
  (answered ACCEPTED, then the message: AUTOPILOT_VERSION with PX4's capabilities, among them
  ``PARAM_ENCODE_BYTEWISE``, HOME_POSITION at the local origin, or any message it streams) and
  MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES; SYS_STATUS sets the pre-arm-check bit once arming is
  allowed (MAVSDK's ``health.is_armable``).

Time: the emulator runs on the wall clock (``time.monotonic``) in one thread of its own, which steps
the physics of its vehicles (not the world's targets) every :attr:`MavlinkEmulator.step_s`. The
vehicles' state may be read from other threads under :attr:`MavlinkEmulator.lock`.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from groundstation.core.frames import FrameParams, VehicleFrame
from groundstation.sitl.world import SimVehicle, SimWorld

LOOPBACK = "127.0.0.1"

PX4_MAIN = {"manual": 1, "altctl": 2, "posctl": 3, "auto": 4, "acro": 5, "offboard": 6, "stabilized": 7}
"""PX4's main modes (``px4_custom_mode.h``)."""
PX4_AUTO_SUB = {"ready": 1, "takeoff": 2, "loiter": 3, "mission": 4, "rtl": 5, "land": 6}
"""PX4's AUTO sub-modes."""

MAX_RATE_HZ = 120.0
"""The highest message rate SET_MESSAGE_INTERVAL obtains (the real PX4 honoured about 120 Hz)."""
SECOND_ACK_DELAY_S = 0.005
"""Delay of the commander's answer to DO_SET_MODE after the MAVLink module's ACCEPTED [s]."""
FORCE_DISARM_MAGIC = 21196.0
TAKEOFF_CLIMB_MPS = 1.5
"""PX4's MPC_TKO_SPEED default [m/s]."""
RTL_SPEED_MPS = 2.0
HOME_LAT_DEG, HOME_LON_DEG = 47.397742, 8.545594
"""The geodetic home HOME_POSITION reports (PX4 SITL's default, Zurich); the local frame is what the emulator flies."""
PX4_CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
"""AUTOPILOT_VERSION.capabilities, as PX4 advertises them (INT32 parameters byte-wise in the float field)."""

PROFILES: dict[str, dict[int, float]] = {
    # PX4's "onboard" MAVLink mode (the offboard/API link on 14540+i): LOCAL_POSITION_NED at about 30 Hz
    "onboard": {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
                mavlink.MAVLINK_MSG_ID_ATTITUDE: 20.0, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
                mavlink.MAVLINK_MSG_ID_SYS_STATUS: 5.0},
    # PX4's "normal" mode (a GCS link): LOCAL_POSITION_NED at 1 Hz
    "normal": {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
               mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
               mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0},
}
"""Default message rates [Hz] by message id, per link profile."""

REAL32, INT32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32
DEFAULT_PARAMS: dict[str, tuple[float, int]] = {
    "COM_OF_LOSS_T": (1.0, REAL32),   # s without set-points before the offboard-loss failsafe
    "COM_OBL_RC_ACT": (0, INT32),     # 0 position (no RC: RTL), 1 altitude, 2 manual, 3 RTL, 4 land, 5 hold
    "NAV_DLL_ACT": (0, INT32),        # data-link loss action: 0 disabled
    "GF_ACTION": (2, INT32),          # geofence breach action: 2 hold (PX4's default)
    "MIS_TAKEOFF_ALT": (2.5, REAL32),  # m above home
}
"""The parameters the emulator knows: name -> (default, MAV_PARAM_TYPE)."""

# type_mask bits of SET_POSITION_TARGET_LOCAL_NED
IGNORE_POS = 0b111
IGNORE_VEL = 0b111 << 3
IGNORE_YAW = 1 << 10


def param_to_wire(value: float, ptype: int) -> float:
    """The float field of PARAM_VALUE / PARAM_SET for ``value``: INT32 byte-wise (PX4's encoding)."""
    if ptype == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def param_from_wire(wire: float, ptype: int) -> float:
    """The value carried in a PARAM_VALUE / PARAM_SET float field (INT32: byte-wise)."""
    if ptype == INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


def px4_custom_mode(main: str, sub: str | None = None) -> int:
    """PX4's custom mode word for a main mode and (AUTO only) a sub-mode."""
    return (PX4_MAIN[main] << 16) | ((PX4_AUTO_SUB[sub] if sub else 0) << 24)


def px4_mode_name(custom_mode: int) -> str:
    """``"offboard"``, ``"auto.loiter"``, ... from a PX4 custom mode word (``"unknown"`` if not PX4's)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    mains = {v: k for k, v in PX4_MAIN.items()}
    subs = {v: k for k, v in PX4_AUTO_SUB.items()}
    name = mains.get(main, "unknown")
    return f"auto.{subs.get(sub, 'unknown')}" if name == "auto" else name


@dataclass
class EmulatedVehicle:
    """One emulated autopilot: its MAVLink identity, its vehicle in the world and its local frame.

    name: the world vehicle it flies. system_id: its MAVLink system id (1..254). remote_port: the UDP port
    on 127.0.0.1 it streams to (the driver's ``udpin`` port). native: its local NED frame in the world
    (origin = home). profile: ``onboard`` or ``normal`` default rates. ready_after_s: arming is denied
    until this long after start (a real PX4's estimator settles in 3-5 s). range_target: the world target
    DISTANCE_SENSOR measures (None: no DISTANCE_SENSOR).
    """

    name: str
    system_id: int
    remote_port: int
    native: FrameParams = field(default_factory=lambda: FrameParams(convention="ned"))
    profile: str = "onboard"
    ready_after_s: float = 0.0
    range_target: str | None = None
    home_amsl_m: float = 0.0
    autopilot: str = "px4"
    """``px4`` (this module) or ``ardupilot`` (:mod:`groundstation.sitl.ardupilot_emulator`: an ArduCopter)."""
    params: dict[str, float] = field(default_factory=dict)
    """Parameter values that replace the personality's defaults (names it knows only)."""
    signing_key: bytes | None = None
    """A 32-byte MAVLink 2 signing key: every frame sent is signed, unsigned or badly signed ones are ignored."""
    mavlink1: bool = False
    """Send MAVLink 1 frames (an old radio or autopilot; a signing link must refuse them)."""
    tcp_server: bool = False
    """Serve MAVLink on a TCP socket on 127.0.0.1 (:meth:`MavlinkEmulator.tcp_port_of`), as ArduPilot SITL's 5760,
    as well as on UDP: once a client connects, everything is sent to it."""


class _Autopilot:
    """The PX4-like state machine of one emulated vehicle (the emulator's thread, or under its lock)."""

    def __init__(self, emu: MavlinkEmulator, spec: EmulatedVehicle, sim: SimVehicle) -> None:
        self.emu, self.spec, self.sim = emu, spec, sim
        self.frame = VehicleFrame(spec.native)
        self.mav = mavlink.MAVLink(None, srcSystem=spec.system_id, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
        self.mav.robust_parsing = True
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock.setblocking(False)
        self.remote: tuple[str, int] = (LOOPBACK, spec.remote_port)
        self.params: dict[str, tuple[float, int]] = dict(DEFAULT_PARAMS)
        self.rates_hz: dict[int, float] = dict(PROFILES[spec.profile])
        if spec.range_target is not None:
            self.rates_hz[mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR] = 10.0
        self.next_send_s: dict[int, float] = {}
        self.main, self.sub = "auto", "loiter"  # the real PX4 SITL (SIH, no RC) reports AUTO_LOITER on the ground
        self.last_setpoint_s: float | None = None
        self.offboard_lost = False  # in a fallback caused by the offboard loss: set-points resuming return to OFFBOARD
        self.setpoint_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.setpoint_yaw: float | None = None
        self.received: list[str] = []  # message type names received (tests)
        self.tcp_listen: socket.socket | None = None
        self.tcp_conn: socket.socket | None = None
        if spec.tcp_server:
            self.tcp_listen = socket.create_server((LOOPBACK, 0))
            self.tcp_listen.setblocking(False)
        if spec.signing_key is not None:
            if len(spec.signing_key) != 32:
                raise ValueError(f"vehicle {spec.name}: a signing key is 32 bytes, got {len(spec.signing_key)}")
            sig = self.mav.signing  # pymavlink's signing state; timestamps in 10 us since 2015-01-01 (MAVLink 2)
            sig.secret_key, sig.sign_outgoing, sig.link_id = spec.signing_key, True, 0
            sig.timestamp = int((time.time() - 1420070400) * 100_000)
        self.sent_counts: dict[str, int] = {}
        self.gcs_heartbeats = 0

    # ------------------------------------------------------------- helpers
    @property
    def sysid(self) -> int:
        return self.spec.system_id

    @property
    def mode(self) -> str:
        return f"auto.{self.sub}" if self.main == "auto" else self.main

    def set_mode(self, main: str, sub: str | None = None) -> None:
        self.main, self.sub = main, sub if main == "auto" else None

    def stream_ok(self, now_s: float) -> bool:
        """A recent set-point stream: the last set-point is younger than COM_OF_LOSS_T."""
        return self.last_setpoint_s is not None and now_s - self.last_setpoint_s < self.params["COM_OF_LOSS_T"][0]

    def send(self, msg: mavlink.MAVLink_message) -> None:
        data = msg.pack(self.mav, force_mavlink1=self.spec.mavlink1)
        try:
            if self.tcp_conn is not None:
                self.tcp_conn.sendall(data)
            else:
                self.sock.sendto(data, self.remote)
        except OSError:
            return  # nobody listening (ICMP unreachable, a TCP client gone or slow): harmless, as for a real PX4
        name = msg.get_type()
        self.sent_counts[name] = self.sent_counts.get(name, 0) + 1

    def ack(self, command: int, result: int) -> None:
        self.send(self.mav.command_ack_encode(command, result))

    def landed_state(self) -> int:
        s = self.sim
        if s.landing:
            return mavlink.MAV_LANDED_STATE_LANDING
        if s.taking_off:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if s.flying:
            return mavlink.MAV_LANDED_STATE_IN_AIR
        return mavlink.MAV_LANDED_STATE_ON_GROUND

    # ------------------------------------------------------------- incoming
    def handle(self, msg: mavlink.MAVLink_message, now_s: float) -> None:
        name = msg.get_type()
        self.received.append(name)
        if name == "HEARTBEAT":
            self.gcs_heartbeats += 1
            return
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.sysid):
            return
        if name == "COMMAND_LONG":
            self.command(msg, now_s)
        elif name == "SET_POSITION_TARGET_LOCAL_NED":
            self.setpoint(msg, now_s)
        elif name == "PARAM_REQUEST_READ":
            pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            names = list(self.params)
            if msg.param_index >= 0:
                pid = names[msg.param_index] if msg.param_index < len(names) else ""
            if pid in self.params:  # an unknown parameter gets no reply (as the real PX4)
                self.param_value(pid)
        elif name == "PARAM_REQUEST_LIST":
            for pid in self.params:
                self.param_value(pid)
        elif name == "PARAM_SET":
            pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            if pid in self.params:
                ptype = self.params[pid][1]
                self.params[pid] = (param_from_wire(msg.param_value, ptype), ptype)
                self.param_value(pid)

    def param_value(self, pid: str) -> None:
        value, ptype = self.params[pid]
        names = list(self.params)
        self.send(self.mav.param_value_encode(pid.encode(), param_to_wire(value, ptype), ptype, len(names),
                                              names.index(pid)))

    def command(self, msg: mavlink.MAVLink_message, now_s: float) -> None:
        c, s = msg.command, self.sim
        if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, interval_us = int(msg.param1), msg.param2
            if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:  # the real PX4 answers FAILED: its heartbeat stays at 1 Hz
                self.ack(c, mavlink.MAV_RESULT_FAILED)
                return
            if interval_us < 0:
                self.rates_hz[mid] = 0.0
            elif interval_us == 0:
                self.rates_hz[mid] = PROFILES[self.spec.profile].get(mid, 0.0)
            else:
                self.rates_hz[mid] = min(MAX_RATE_HZ, 1e6 / interval_us)
            self.next_send_s.pop(mid, None)
            self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
        elif c == mavlink.MAV_CMD_REQUEST_MESSAGE:
            mid = int(msg.param1)
            reply = self.requested(mid, now_s)
            self.ack(c, mavlink.MAV_RESULT_ACCEPTED if reply is not None else mavlink.MAV_RESULT_DENIED)
            if reply is not None:
                self.send(reply)
        elif c == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
            self.send(self.autopilot_version())
        elif c == mavlink.MAV_CMD_DO_SET_MODE:
            self.ack(c, mavlink.MAV_RESULT_ACCEPTED)  # the MAVLink module, at once; the commander answers later
            main = {v: k for k, v in PX4_MAIN.items()}.get(int(msg.param2))
            sub = {v: k for k, v in PX4_AUTO_SUB.items()}.get(int(msg.param3)) if main == "auto" else None
            self.emu.later(now_s + SECOND_ACK_DELAY_S, lambda: self.switch_mode(c, main, sub))
        elif c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 >= 0.5:
                if now_s - self.emu.started_s < self.spec.ready_after_s:
                    self.ack(c, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)  # "heading estimate not stable"
                elif self.main == "offboard" and not self.stream_ok(now_s):
                    self.ack(c, mavlink.MAV_RESULT_DENIED)  # arming in OFFBOARD needs a set-point stream
                else:
                    s.armed = True
                    self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
            elif msg.param2 == FORCE_DISARM_MAGIC:
                s.armed = s.flying = s.landing = False
                s.climb_to_m = None
                s.position_m[2] = min(float(s.position_m[2]), self.frame.params.origin_m[2])  # it falls
                self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
            elif s.flying:
                self.ack(c, mavlink.MAV_RESULT_DENIED)
            else:
                s.armed = False
                self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
        elif c == mavlink.MAV_CMD_NAV_TAKEOFF:
            if not s.armed or s.landing:
                self.ack(c, mavlink.MAV_RESULT_DENIED)
                return
            home_z = self.frame.params.origin_m[2]
            alt = self.params["MIS_TAKEOFF_ALT"][0] if math.isnan(msg.param7) else msg.param7 - self.spec.home_amsl_m
            s.flying, s.landing = True, False
            s.climb_to_m, s.climb_mps = home_z + alt, TAKEOFF_CLIMB_MPS
            s.command((0.0, 0.0, 0.0), None)
            self.set_mode("auto", "takeoff")
            self.offboard_lost = False
            self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
        elif c == mavlink.MAV_CMD_NAV_LAND:
            self.land()
            self.offboard_lost = False
            self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
        elif c == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self.set_mode("auto", "rtl")
            self.offboard_lost = False
            self.ack(c, mavlink.MAV_RESULT_ACCEPTED)
        else:
            self.ack(c, mavlink.MAV_RESULT_UNSUPPORTED)

    def requested(self, mid: int, now_s: float) -> mavlink.MAVLink_message | None:
        """The message MAV_CMD_REQUEST_MESSAGE asks for, or None when the emulator has none of that id."""
        if mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.autopilot_version()
        if mid == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return self.mav.home_position_encode(round(HOME_LAT_DEG * 1e7), round(HOME_LON_DEG * 1e7),
                                                 round(self.spec.home_amsl_m * 1000), 0.0, 0.0, 0.0,
                                                 [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                 int((now_s - self.emu.started_s) * 1e6))
        return self.telemetry(mid, now_s)

    def autopilot_version(self) -> mavlink.MAVLink_message:
        zeros8 = [0] * 8
        return self.mav.autopilot_version_encode(PX4_CAPABILITIES, 0x010F00FF, 0, 0, 0, zeros8, zeros8, zeros8,
                                                 0, 0, 1000 + self.sysid)

    def switch_mode(self, command: int, main: str | None, sub: str | None) -> None:
        """The commander's answer to DO_SET_MODE (the second COMMAND_ACK)."""
        now = self.emu.now()
        if main is None or (main == "auto" and sub is None):
            self.ack(command, mavlink.MAV_RESULT_DENIED)
            return
        if main == "offboard" and not self.stream_ok(now):
            self.ack(command, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
            return
        self.offboard_lost = False  # a decision: the offboard-loss fallback no longer returns by itself
        if main == "auto" and sub == "land":
            self.land()
        else:
            if main == "auto" and sub == "takeoff" and not self.sim.flying:
                self.ack(command, mavlink.MAV_RESULT_DENIED)
                return
            self.set_mode(main, sub)
            if main == "offboard":
                self.setpoint_yaw = None
        self.ack(command, mavlink.MAV_RESULT_ACCEPTED)

    def land(self) -> None:
        s = self.sim
        self.set_mode("auto", "land")
        if s.flying:
            s.landing, s.climb_to_m = True, None

    def setpoint(self, msg: mavlink.MAVLink_message, now_s: float) -> None:
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            return
        self.last_setpoint_s = now_s
        mask = msg.type_mask
        vel = (0.0, 0.0, 0.0) if mask & IGNORE_VEL else (msg.vx, msg.vy, msg.vz)
        if not all(math.isfinite(x) for x in vel):
            return
        self.setpoint_ned = vel
        self.setpoint_yaw = None if mask & IGNORE_YAW or not math.isfinite(msg.yaw) else msg.yaw
        if self.offboard_lost:  # the real PX4 goes back to OFFBOARD by itself within about 25 ms
            self.offboard_lost = False
            self.set_mode("offboard")

    # ------------------------------------------------------------- the autopilot, every step
    def step(self, now_s: float, dt_s: float) -> None:
        s = self.sim
        if self.main == "offboard" and not self.stream_ok(now_s) and s.armed:
            act = int(self.params["COM_OBL_RC_ACT"][0])  # the offboard-loss failsafe
            if act == 4:
                self.land()
            elif act == 5:
                self.set_mode("auto", "loiter")
            else:
                self.set_mode("auto", "rtl")  # 0..2 need RC, which there is none of: RTL; 3: RTL
            self.offboard_lost = True
        if s.taking_off or s.landing or not s.flying:
            pass
        elif self.main == "offboard":
            vw = self.frame.velocity_to_world(self.setpoint_ned)
            yaw = None if self.setpoint_yaw is None else self.frame.yaw_to_world(self.setpoint_yaw)
            s.command(vw, yaw)
        elif self.mode == "auto.rtl":
            home = np.array(self.frame.params.origin_m[:2])
            d = home - s.position_m[:2]
            dist = float(np.linalg.norm(d))
            if dist < 0.2:
                self.land()
            else:
                v = d / dist * min(RTL_SPEED_MPS, dist / max(dt_s, 1e-3))
                s.command((float(v[0]), float(v[1]), 0.0), None)
        else:
            s.command((0.0, 0.0, 0.0), None)  # loiter / hold / position without sticks
        was_taking_off = s.taking_off
        s.integrate(dt_s)
        if was_taking_off and not s.taking_off and self.mode == "auto.takeoff":
            self.set_mode("auto", "loiter")
        self.stream(now_s)

    def stream(self, now_s: float) -> None:
        for mid, hz in self.rates_hz.items():
            if hz <= 0.0:
                continue
            due = self.next_send_s.get(mid, now_s)
            if now_s + 1e-6 < due:
                continue
            # keep the cadence, but never send a burst to catch up
            self.next_send_s[mid] = due + 1.0 / hz if now_s - due < 1.0 / hz else now_s + 1.0 / hz
            msg = self.telemetry(mid, now_s)
            if msg is not None:
                self.send(msg)

    def telemetry(self, mid: int, now_s: float) -> mavlink.MAVLink_message | None:
        s, m = self.sim, self.mav
        boot_ms = int((now_s - self.emu.started_s) * 1000.0) & 0xFFFFFFFF
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if s.armed else 0)
            state = mavlink.MAV_STATE_ACTIVE if s.armed else mavlink.MAV_STATE_STANDBY
            cm = px4_custom_mode(self.main, self.sub)
            return m.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, cm, state)
        if mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p = self.frame.position_to_vehicle(tuple(float(x) for x in s.position_m))
            v = self.frame.velocity_to_vehicle(tuple(float(x) for x in s.velocity_mps))
            return m.local_position_ned_encode(boot_ms, *p, *v)
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            return m.attitude_encode(boot_ms, 0.0, 0.0, self.frame.yaw_to_vehicle(float(s.yaw_rad)), 0.0, 0.0, 0.0)
        if mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return m.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed_state())
        if mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = 0xFFFF  # + the pre-arm check bit once arming is allowed (MAVSDK's health.is_armable)
            if now_s - self.emu.started_s >= self.spec.ready_after_s:
                sensors |= mavlink.MAV_SYS_STATUS_PREARM_CHECK
            return m.sys_status_encode(sensors, sensors, sensors, 200, 16000, -1, int(s.battery_pct), 0, 0, 0, 0, 0, 0)
        if mid == mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR and self.spec.range_target is not None:
            tgt = self.emu.world.targets[self.spec.range_target]
            d = float(np.linalg.norm(s.position_m[:2] - tgt.position_m))
            return m.distance_sensor_encode(boot_ms, 10, 65000, min(65535, round(d * 100.0)),
                                            mavlink.MAV_DISTANCE_SENSOR_UNKNOWN, 0, mavlink.MAV_SENSOR_ROTATION_NONE, 1)
        return None


class MavlinkEmulator:
    """PX4-like MAVLink vehicles of ``world`` on UDP loopback; :meth:`start` / :meth:`stop` (idempotent).

    step_s: the physics and streaming period [s] (5 ms: up to 200 Hz streams).
    """

    def __init__(self, world: SimWorld, vehicles: list[EmulatedVehicle], step_s: float = 0.005,
                 clock: Callable[[], float] = time.monotonic) -> None:
        ids = [v.system_id for v in vehicles]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate system ids {ids}")
        self.world = world
        self.specs = list(vehicles)
        self.step_s = step_s
        self.now = clock
        self.lock = threading.RLock()
        self.started_s = clock()
        self.autopilots: dict[int, _Autopilot] = {}
        self._later: list[tuple[float, Callable[[], None]]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def port_of(self, system_id: int) -> int:
        """The UDP port on 127.0.0.1 the vehicle of ``system_id`` listens on (after :meth:`start`)."""
        return int(self.autopilots[system_id].sock.getsockname()[1])

    def tcp_port_of(self, system_id: int) -> int:
        """The TCP port on 127.0.0.1 of a vehicle made with ``tcp_server=True`` (after :meth:`start`)."""
        listen = self.autopilots[system_id].tcp_listen
        if listen is None:
            raise ValueError(f"vehicle {system_id} has no TCP server (EmulatedVehicle.tcp_server)")
        return int(listen.getsockname()[1])

    def vehicle(self, system_id: int) -> _Autopilot:
        return self.autopilots[system_id]

    def later(self, at_s: float, fn: Callable[[], None]) -> None:
        """Run ``fn`` in the emulator's thread at ``at_s`` (its clock)."""
        self._later.append((at_s, fn))

    def start(self) -> MavlinkEmulator:
        if self._thread is not None:
            return self
        self.started_s = self.now()
        for spec in self.specs:
            ap = _autopilot_class(spec.autopilot)(self, spec, self.world.vehicles[spec.name])
            for pid, value in spec.params.items():
                if pid not in ap.params:
                    raise ValueError(f"vehicle {spec.name}: unknown parameter {pid!r} (known: {', '.join(ap.params)})")
                ap.params[pid] = (float(value), ap.params[pid][1])
            self.autopilots[spec.system_id] = ap
        self._thread = threading.Thread(target=self._run, name="mavlink-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for ap in self.autopilots.values():
            for sk in (ap.sock, ap.tcp_listen, ap.tcp_conn):
                if sk is not None:
                    with contextlib.suppress(OSError):
                        sk.close()

    def __enter__(self) -> MavlinkEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        socks = {ap.sock: ap for ap in self.autopilots.values()}
        last = self.now()
        next_step = last
        while not self._stop.is_set():
            timeout = max(0.0, next_step - self.now())
            tcp = _tcp_sockets(self.autopilots.values())
            try:
                readable, _, _ = select.select(list(socks) + list(tcp), [], [], timeout)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                # a socket closed by another thread since the list was made (a test dropping the TCP client, as
                # a bridge restarting would): look again without it, rather than end the emulator's thread
                time.sleep(0.001)
                continue
            now = self.now()
            with self.lock:
                for sk in readable:
                    if sk in tcp:
                        _serve_tcp(sk, tcp[sk], now)
                        continue
                    ap = socks[sk]
                    while True:
                        try:
                            data, addr = sk.recvfrom(65535)
                        except (BlockingIOError, OSError):
                            break
                        ap.remote = addr  # answer whoever talks to us (PX4's udp remote follows the sender)
                        try:
                            msgs = ap.mav.parse_buffer(data) or []
                        except mavlink.MAVError:
                            continue
                        for msg in msgs:
                            ap.handle(msg, now)
                due = [(t, fn) for t, fn in self._later if t <= now]
                if due:
                    self._later = [(t, fn) for t, fn in self._later if t > now]
                    for _, fn in sorted(due, key=lambda x: x[0]):
                        fn()
                if now >= next_step:
                    dt = min(now - last, 0.1)
                    last = now
                    for ap in self.autopilots.values():
                        ap.step(now, dt)
                    next_step += self.step_s
                    if next_step < now:
                        next_step = now + self.step_s


def _autopilot_class(name: str) -> type[_Autopilot]:
    """The state machine of a personality: ``px4`` or ``ardupilot``."""
    if name == "px4":
        return _Autopilot
    if name == "ardupilot":
        from groundstation.sitl.ardupilot_emulator import ArduCopterAutopilot

        return ArduCopterAutopilot
    raise ValueError(f"unknown autopilot personality {name!r} (px4 or ardupilot)")


def _tcp_sockets(autopilots: object) -> dict[socket.socket, _Autopilot]:
    """The TCP server sockets (listening, and the connected client's) of the vehicles that have one."""
    out: dict[socket.socket, _Autopilot] = {}
    for ap in autopilots:  # type: ignore[attr-defined]
        for sk in (ap.tcp_listen, ap.tcp_conn):
            if sk is not None and sk.fileno() >= 0:  # (-1: closed)
                out[sk] = ap
    return out


def _serve_tcp(sk: socket.socket, ap: _Autopilot, now_s: float) -> None:
    """Accept a TCP client (it replaces the previous one, as ArduPilot SITL's 5760 does) or read from it."""
    if sk is ap.tcp_listen:
        try:
            conn, _ = sk.accept()
        except OSError:
            return
        conn.setblocking(False)
        if ap.tcp_conn is not None:
            with contextlib.suppress(OSError):
                ap.tcp_conn.close()
        ap.tcp_conn = conn
        return
    try:
        data = sk.recv(65536)
    except (BlockingIOError, InterruptedError):
        return
    except OSError:
        data = b""
    if not data:  # the client went away
        with contextlib.suppress(OSError):
            sk.close()
        ap.tcp_conn = None
        return
    try:
        msgs = ap.mav.parse_buffer(data) or []
    except mavlink.MAVError:
        return
    for msg in msgs:
        ap.handle(msg, now_s)
