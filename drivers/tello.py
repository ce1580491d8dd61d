"""The DJI Tello link (``tello://<ip>``): Tello / Tello EDU drones over the SDK, through djitellopy.

Nothing above this module sees djitellopy. What it does and how this driver wraps it:

* djitellopy binds one command socket (``0.0.0.0:Tello.CONTROL_UDP_PORT``) and one state socket
  (``0.0.0.0:Tello.STATE_UDP_PORT``) for the whole process, in module globals, on the first
  ``Tello()``, and tells drones apart by source IP. This driver sets those two class attributes from
  the link's options (``local_command_port``, ``state_port``) before the first ``Tello()`` of the
  process and sets each instance's destination to ``(ip, command_port)``; a later link asking for
  other local ports gets a ``DriverError`` (they cannot change within a process). Several links and
  several vehicles per link share the sockets.
* djitellopy polls replies with 100 ms sleeps, retries a silent drone 3 x 7 s and returns an
  ``Aborting command`` string instead of raising. This driver sends lifecycle commands itself on
  djitellopy's socket and looks at the reply queue djitellopy's receiver fills every 5 ms, up to the
  call's ``timeout_s`` (an acknowledged command costs a round trip plus at most 5 ms, not 100 ms); it
  clears the drone's reply queue first (a late reply would otherwise answer the next command), spaces
  commands to one drone ``command_gap_s`` after the last reply, parses replies with
  :mod:`groundstation.wire.tello` and raises ``DriverError`` naming the drone.
* the state string: djitellopy's receiver replaces ``drones[ip]['state']`` with a new dict on every
  packet; the link's state thread polls it every 5 ms, so a packet is stamped on the host clock
  (``LinkContext.clock``) within about 5 ms of its arrival, re-parsed with the wire module (SI units).
  A datagram that is not ASCII (a binary ``0xCC`` packet) stops djitellopy's state thread for the
  process: this driver then reports ``link_ok = False`` ("no state for ... s").

Control: the link's rc thread sends ``rc a b c d`` to every flying vehicle with a valid command at
``rc_rate_hz`` (default 20 Hz), each converted from the current native (take-off frame) velocity with
the vehicle's heading **at sending time** (the last state's yaw) and a yaw rate that tracks the yaw set-point
(``groundstation/core/yaw_tracking.py``: :class:`YawSetpoint`, :func:`yaw_rate_command`): the set-point's own rate
of change (the median slope over the commands of the last ``YAW_FF_WINDOW_S``) as feed-forward, plus
``yaw_gain_per_s`` x the error to the set-point carried on at that rate to the sending instant
(:func:`heading_error`: the short way round, or the long way when that meets a fast set-point more than
``LONG_WAY_MIN_RAD`` off sooner), at most ``max_yaw_rate_rad_s``; scaled by ``mps_per_rc_unit`` and clamped to
-100..100. (A P loop alone trails a set-point turning at w by w / gain: the service turns a circling agent at about
75 deg/s, so gain 4 trailed by ~20 deg, more with the set-point's 10 Hz steps; docs/ranging.md.) The same thread is
the watchdog: it wakes at the earliest deadline, sends
``rc 0 0 0 0`` at once, then keeps sending it at the stream's rate while the vehicle holds (a lost zero
or a late, reordered rc from before the deadline would otherwise leave the drone flying its last
velocity: the Tello SDK's rc has no sequence number), and sends ``land`` ``land_after_s`` later if no
newer command came. A dead ground station (nothing sends) still ends in the Tello's own 15 s auto-land.

Odometry, in the **take-off frame** (x forward, y left, z up at ``connect``; the agent's ``frame`` maps it to
the world), from the vehicle's ``position_source`` (vehicle option, default the link's):

* ``dead_reckoning`` (default): the state's velocity rotated from the Tello's start-up heading, integrated
  between packets (trapezoid); z is the state's height ``h``; yaw is the state's yaw less the yaw at
  ``connect``. ``position_sigma_m`` grows by ``drift_mps`` per second of flight.
* ``mission_pad`` (Tello EDU): the link sends ``mon`` and ``mdirection 0`` at ``connect``; a state whose
  ``mid`` is one of the link's ``mission_pads`` (each pad's world pose in the config) is an absolute fix:
  the pad-relative ``x y z`` and ``mpry`` yaw turned into the world (:func:`pad_fix_to_world`), then into the
  take-off frame through the agent's frame (``LinkContext.resources["frames"]``); the fix re-anchors the
  heading (the yaw at ``connect`` is replaced so that the state's yaw reads the pad's). Between pads: dead
  reckoning from the last fix (``position_source = "dead_reckoning"``, sigma ``pad_sigma_m`` + drift).
* ``external``: a motion-capture bridge publishes the agent's world-frame pose as an ``odom`` payload
  (the bus contract's schema) on ``<prefix>/mocap/<agent>/odom`` (:func:`external_pose_key`); each sample
  (stamped on arrival, signature-checked when the bus has a key) is pushed at once as odometry
  (``position_source = "mocap"``) and re-anchors the heading at the next state. A pose older than
  ``external_timeout_s``: dead reckoning from it until the next.

Status: battery and temperature from the state; Wi-Fi SNR from a ``wifi?`` read polled every
``wifi_poll_s`` by the link's own poll thread (never on the rc thread, skipped while a lifecycle command is
waiting for its reply); link health (state age, rc sent) in ``detail``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from groundstation.core.frames import VehicleFrame, wrap_angle
from groundstation.core.yaw_tracking import YawSetpoint, heading_error, yaw_rate_command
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
from groundstation.wire.tello import (
    RC_ZERO,
    PadPose,
    RcCommand,
    RcScale,
    TelloProtocolError,
    TelloState,
    body_from_rc,
    pad_fix_to_world,
    parse_read_reply,
    parse_reply,
    parse_state,
    ranges_m,
    rc_from_body,
    rc_from_world,
)

log = logging.getLogger("groundstation.drivers.tello")

_PORTS_LOCK = threading.Lock()
_PORTS: tuple[int, int] | None = None
"""The (local command, state) ports djitellopy's process-wide sockets were bound to, once bound."""

def bound_ports() -> tuple[int, int] | None:
    """The (local command, state) UDP ports djitellopy's sockets use in this process, once a link opened."""
    return _PORTS


STATE_POLL_S = 0.005
"""How often the state thread looks for a new state packet [s] (the stamping error bound)."""
ASK_POLL_S = 0.005
"""How often an acknowledged command looks for its reply [s]."""
HEIGHT_BLEND = 0.3
"""The share of the gap between the height estimate and the state's ``h`` closed at each state."""
STOP_REPEATS = 3
"""``rc 0 0 0 0`` is sent at least this many times, 50 ms apart, at a deadline or a hold (against packet loss);
while the vehicle holds in the air it goes on at the rc rate until the landing."""
LANDED_HEIGHT_M = 0.05
"""At or below this height [m] a landing vehicle is on the ground."""
AIRBORNE_MIN_M = 0.2
"""After ``takeoff``'s ``ok``, both the state's ``h`` and ``tof`` must exceed this [m]: the drone is airborne."""
POSITION_SOURCES = ("dead_reckoning", "mission_pad", "external")
"""A Tello vehicle's ``position_source`` choices (see the module docstring)."""
EXTERNAL_POSE_SEGMENT = "mocap"
def external_pose_key(prefix: str, agent_id: str) -> str:
    """The key an external pose source (a motion-capture bridge) publishes an agent's world-frame ``odom``
    payload on: ``<prefix>/mocap/<agent>/odom`` (outside the v1 contract's ``agent/**``, so the service and
    the recorder never take it for the agent's own odometry)."""
    return f"{prefix}/{EXTERNAL_POSE_SEGMENT}/{agent_id}/odom"


@dataclass(frozen=True)
class TelloLinkOptions:
    """``tello://<ip>`` options.

    command_port: the drones' SDK port [UDP] (8889). local_command_port: djitellopy's command socket
    port on this host (8889; process-wide). state_port: where the drones send state (8890; process-wide).
    rc_rate_hz: the rc stream's rate [Hz] (>= 10). mps_per_rc_unit: speed per rc unit [m/s], calibrated per
    drone (0.01: rc 100 = 1 m/s). rad_s_per_rc_unit: yaw rate per rc unit [rad/s]. yaw_gain_per_s: heading
    controller gain [1/s]. climb_gain_per_s: the post-take-off climb's gain [1/s]. state_timeout_s: no state
    for longer -> link_ok false [s]. min_battery_pct, max_temp_c: pre-flight limits. drift_mps: dead
    reckoning's sigma growth [m per s of flight]. position_source: the default of the link's vehicles
    (``dead_reckoning``, ``mission_pad``, ``external``; a vehicle's own option overrides it).
    mission_pads: the world pose of each mission pad in the room (:class:`PadPose`). pad_sigma_m: the 1-sigma
    of a pad fix [m]. external_timeout_s: an external pose older than this is not used [s].
    external_sigma_m: the 1-sigma of an external pose that carries no ``pos_sigma_m`` [m].
    wifi_poll_s: how often ``wifi?`` (SNR) is read [s] (0: never). min_wifi_snr: pre-flight minimum SNR (0: any).
    command_gap_s: the least time between a reply and the next acknowledged command to the same drone [s].
    response_lag_s: the drone's first-order velocity response to rc [s] (the velocity estimate's model).
    velocity_resolution_mps: the state's velocity step (whole dm/s: 0.1) [m/s]; 0: take it as it is.
    range_sigma_m: the 1-sigma of ranges read from ``rng_<target>`` state fields [m] (not a Tello's: the
    emulator's stand-in for a range sensor on the drone; a plain Tello sends none, and pushes no ranges).
    """

    command_port: int = 8889
    local_command_port: int = 8889
    state_port: int = 8890
    rc_rate_hz: float = 20.0
    mps_per_rc_unit: float = 0.01
    rad_s_per_rc_unit: float = math.radians(1.0)
    yaw_gain_per_s: float = 4.0
    climb_gain_per_s: float = 1.5
    state_timeout_s: float = 0.5
    min_battery_pct: float = 20.0
    max_temp_c: float = 90.0
    drift_mps: float = 0.02
    position_source: str = "dead_reckoning"
    mission_pads: tuple[PadPose, ...] = ()
    pad_sigma_m: float = 0.05
    external_timeout_s: float = 0.3
    external_sigma_m: float = 0.01
    wifi_poll_s: float = 5.0
    min_wifi_snr: float = 0.0
    command_gap_s: float = 0.1
    response_lag_s: float = 0.15
    velocity_resolution_mps: float = 0.1
    range_sigma_m: float = 0.05

    def __post_init__(self) -> None:
        for name in ("command_port", "local_command_port", "state_port"):
            p = getattr(self, name)
            if not (isinstance(p, int) and 0 < p < 65536):
                raise ValueError(f"{name} must be a UDP port 1..65535, got {p!r}")
        if not (math.isfinite(self.rc_rate_hz) and 10.0 <= self.rc_rate_hz <= 100.0):
            raise ValueError(f"rc_rate_hz must be in 10..100, got {self.rc_rate_hz!r}")
        for name in ("mps_per_rc_unit", "rad_s_per_rc_unit", "yaw_gain_per_s", "climb_gain_per_s",
                     "state_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if self.position_source not in POSITION_SOURCES:
            raise ValueError(f"position_source must be one of {', '.join(POSITION_SOURCES)}, "
                             f"got {self.position_source!r}")
        ids = [p.pad_id for p in self.mission_pads]
        if len(set(ids)) != len(ids):
            raise ValueError(f"mission_pads: a pad id twice in {ids}")
        for name in ("pad_sigma_m", "external_sigma_m", "range_sigma_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v!r}")
        if not (math.isfinite(self.response_lag_s) and 0 <= self.response_lag_s <= 5.0):
            raise ValueError(f"response_lag_s must be in 0..5, got {self.response_lag_s!r}")
        if not (math.isfinite(self.velocity_resolution_mps) and 0 <= self.velocity_resolution_mps <= 1.0):
            raise ValueError(f"velocity_resolution_mps must be in 0..1, got {self.velocity_resolution_mps!r}")
        if not (math.isfinite(self.command_gap_s) and 0 <= self.command_gap_s <= 1.0):
            raise ValueError(f"command_gap_s must be in 0..1, got {self.command_gap_s!r}")
        if not (math.isfinite(self.external_timeout_s) and 0 < self.external_timeout_s <= 10):
            raise ValueError(f"external_timeout_s must be in (0, 10], got {self.external_timeout_s!r}")
        if not (math.isfinite(self.wifi_poll_s) and (self.wifi_poll_s == 0 or 1.0 <= self.wifi_poll_s <= 3600)):
            raise ValueError(f"wifi_poll_s must be 0 (off) or in 1..3600, got {self.wifi_poll_s!r}")

    @property
    def rc_scale(self) -> RcScale:
        return RcScale(self.mps_per_rc_unit, self.rad_s_per_rc_unit)


@dataclass(frozen=True)
class TelloVehicleOptions:
    """A Tello. ip: its address (default: the link URI's host). position_source: where its position comes
    from (``dead_reckoning``, ``mission_pad``, ``external``; empty: the link's ``position_source``)."""

    ip: str = ""
    position_source: str = ""

    def __post_init__(self) -> None:
        if self.position_source not in ("", *POSITION_SOURCES):
            raise ValueError(f"position_source must be one of {', '.join(POSITION_SOURCES)} (or empty: the "
                             f"link's), got {self.position_source!r}")


class TelloVehicle(Vehicle):
    """One Tello on the link. State changes under the link's lock."""

    def __init__(self, link: TelloLink, agent_id: str, options: TelloVehicleOptions, limits: VehicleLimits) -> None:
        self.agent_id = agent_id
        self.limits = limits
        self._link = link
        self.ip = options.ip or link.host
        if not self.ip:
            raise DriverError(f"Tello {agent_id!r}: no address (tello://<ip> or vehicle.ip)")
        self.position_source = options.position_source or link.options.position_source
        if self.position_source == "mission_pad" and not link.options.mission_pads:
            raise DriverError(f"Tello {agent_id!r}: position_source 'mission_pad' but the link has no mission_pads "
                              f"(each pad's world pose: mission_pads = [{{pad_id = 1, position_m = [0, 0, 0], "
                              f"yaw_rad = 0.0}}])")
        self.capabilities = Capabilities(
            yaw_control=YawControl.RATE, altitude_hold=True, velocity_frame="body",
            position_source={"external": "mocap"}.get(self.position_source, self.position_source))
        self._pads = {p.pad_id: p for p in link.options.mission_pads}
        self._frame: VehicleFrame | None = None
        self._fix_sigma_m = 0.0
        self._ext: tuple[float, tuple[float, float, float], float] | None = None
        """The last external pose: (arrival [host clock], native position [m], native yaw [rad])."""
        self.pad_fixes = 0
        """States that carried a fix on a configured pad (tests, benchmarks)."""
        self.external_refused = 0
        """External poses refused (not an odom payload, or unsigned with a bus key)."""
        self._ask_lock = threading.Lock()
        self._last_reply_s = -math.inf
        self._rc_log: deque[tuple[float, RcCommand]] = deque(maxlen=64)
        """The rc sent lately, (host clock [s], rc): the velocity estimate's model input, piece by piece."""
        self._v_su: tuple[float, float, float] | None = None
        """The velocity estimate [m/s, the Tello's start-up frame] (:meth:`_velocity_estimate`)."""
        self._z: float | None = None
        self._snr: float | None = None
        self._snr_t: float | None = None
        self._tello: Any = None
        self._connected = False
        self._state: TelloState | None = None
        self._state_obj: object = None
        self._state_t: float | None = None
        self._yaw0: float = 0.0
        self._pos = [0.0, 0.0]
        self._vel = (0.0, 0.0, 0.0)
        self._flight_s = 0.0
        self._landed = LandedState.UNKNOWN
        self._cmd: VelocityCommand | None = None
        self._yaw_sp: YawSetpoint | None = None
        self._climb_to_m: float | None = None
        self._hold_since_s: float | None = None
        self._watchdog_landed = False
        self._stop_sends = 0
        self._land_resend_s: float | None = None
        self._ground_since_s: float | None = None
        self.rc_sent = 0
        """rc datagrams sent (benchmarks and tests)."""
        self.last_rc: RcCommand = RC_ZERO

    def _name(self) -> str:
        return f"Tello {self.agent_id!r} ({self.ip})"

    def _clock(self) -> float:
        return self._link.context.clock()

    # ----------------------------------------------------------- djitellopy, bounded
    def _require(self) -> Any:
        if not self._connected or self._tello is None:
            raise DriverError(f"{self._name()}: not connected")
        return self._tello

    def _ask(self, command: str, timeout_s: float) -> str:
        """Send a command, wait for its reply at most ``timeout_s``; the reply text. Raises DriverError.

        Not djitellopy's ``send_command_with_return`` (it sleeps 100 ms between looks at the reply queue, so an
        acknowledged command costs at least 100 ms): the command goes out on djitellopy's socket and the reply
        queue its receiver thread fills is looked at every ``ASK_POLL_S``. Commands to one drone are spaced
        ``command_gap_s`` after the last reply (djitellopy's rule: a Tello drops commands sent too close)."""
        tello = self._tello
        if tello is None:
            raise DriverError(f"{self._name()}: link not open")
        t0 = time.monotonic()
        if not self._ask_lock.acquire(timeout=timeout_s):
            raise DriverError(f"{self._name()}: {command!r} not sent: another command waited for its reply "
                              f"for {timeout_s:.1f} s")
        try:
            gap = self._link.options.command_gap_s - (time.monotonic() - self._last_reply_s)
            if gap > 0:
                time.sleep(gap)
            try:
                responses = tello.get_own_udp_object()["responses"]
            except (KeyError, AttributeError):
                raise DriverError(f"{self._name()}: not registered with djitellopy (link closed?)") from None
            responses.clear()  # a late reply would otherwise answer this command
            self._send(command)
            while not responses:
                if time.monotonic() - t0 > timeout_s:
                    raise DriverError(f"{self._name()}: no reply to {command!r} within {timeout_s:.1f} s")
                time.sleep(ASK_POLL_S)
            raw = responses.pop(0)
            self._last_reply_s = time.monotonic()
        finally:
            self._ask_lock.release()
        try:
            return bytes(raw).decode("ascii").strip()
        except UnicodeDecodeError:
            raise DriverError(f"{self._name()}: the reply to {command!r} is not text: {bytes(raw)[:16]!r}") from None

    def _ask_ok(self, command: str, timeout_s: float) -> None:
        reply = self._ask(command, timeout_s)
        try:
            r = parse_reply(reply)
        except TelloProtocolError as exc:
            raise DriverError(f"{self._name()}: {exc}") from None
        if r.kind != "ok":
            raise DriverError(f"{self._name()}: {command!r} refused: {r.text!r}")

    def _send(self, text: str) -> None:
        """A datagram without a reply (rc, land, emergency): never blocks."""
        tello = self._tello
        if tello is None:
            return
        try:
            tello.send_command_without_return(text)
        except OSError as exc:
            log.warning("%s: send %r failed: %s", self._name(), text, exc)

    def _send_rc(self, rc: RcCommand) -> None:
        self._rc_log.append((self._clock(), rc))
        self.last_rc = rc
        self.rc_sent += 1
        self._send(rc.encode().decode())

    # ----------------------------------------------------------- lifecycle
    def connect(self, timeout_s: float) -> None:
        if self._tello is None:
            raise DriverError(f"{self._name()}: link not open")
        t0 = time.monotonic()
        self._ask_ok("command", timeout_s)
        if self.position_source == "mission_pad":
            # pad detection is off until ``mon``; ``mdirection 0``: the downward camera (the state's x y z)
            for c in ("mon", "mdirection 0"):
                self._ask_ok(c, max(0.5, timeout_s - (time.monotonic() - t0)))
        with self._link.lock:
            self._state_obj = None
            self._state = None
            self._ext = None
            self._fix_sigma_m = 0.0
        while time.monotonic() - t0 < timeout_s:
            with self._link.lock:
                if self._state is not None:
                    st = self._state
                    self._yaw0 = st.yaw_rad
                    self._pos = [0.0, 0.0]
                    self._v_su, self._z = None, None
                    self._flight_s = 0.0
                    self._landed = LandedState.IN_AIR if st.height_m > LANDED_HEIGHT_M else LandedState.ON_GROUND
                    self._connected = True
                    return
            time.sleep(0.01)
        raise DriverError(f"{self._name()}: 'command' answered but no state packet within {timeout_s:.1f} s "
                          f"(is state port {self._link.options.state_port} free and reachable?)")

    def preflight(self, timeout_s: float) -> tuple[PreflightCheck, ...]:
        """The checks, each by name: ``command`` (still in SDK mode), ``sdk`` (a version; 2.0+ for mission pads),
        ``state`` (arriving), ``battery`` (at least ``min_battery_pct``), ``temperature`` (at most ``max_temp_c``),
        ``wifi`` (the SNR; at least ``min_wifi_snr`` if set)."""
        self._require()
        o = self._link.options
        t0 = time.monotonic()

        def left() -> float:
            return max(0.5, timeout_s - (time.monotonic() - t0))

        checks: list[PreflightCheck] = []
        try:
            self._ask_ok("command", left())
            checks.append(PreflightCheck("command", True, "ok"))
        except DriverError as exc:
            checks.append(PreflightCheck("command", False, str(exc)))
        try:
            sdk = str(parse_read_reply("sdk?", self._ask("sdk?", left()))).strip()
        except (DriverError, TelloProtocolError) as exc:
            checks.append(PreflightCheck("sdk", False, str(exc)))
        else:
            ok = sdk.isdigit()
            detail = f"SDK {sdk}"
            if ok and self.position_source == "mission_pad" and int(sdk) < 20:
                ok, detail = False, f"SDK {sdk}: mission pads need SDK 2.0 or later (a Tello EDU)"
            checks.append(PreflightCheck("sdk", ok, detail if sdk.isdigit() else f"not an SDK version: {sdk!r}"))
        with self._link.lock:
            st, age = self._state, self._state_age()
        checks.append(PreflightCheck("state", st is not None and age <= o.state_timeout_s,
                                     f"last state {age:.2f} s ago" if math.isfinite(age) else "no state"))
        if st is not None:
            checks.append(PreflightCheck("battery", st.battery_pct >= o.min_battery_pct,
                                         f"{st.battery_pct:.0f} % (min {o.min_battery_pct:.0f} %)"))
            checks.append(PreflightCheck("temperature", st.temp_high_c <= o.max_temp_c,
                                         f"{st.temp_low_c:.0f}~{st.temp_high_c:.0f} C (max {o.max_temp_c:.0f} C)"))
        try:
            snr = parse_read_reply("wifi?", self._ask("wifi?", left()))
        except (DriverError, TelloProtocolError) as exc:
            checks.append(PreflightCheck("wifi", o.min_wifi_snr <= 0, f"not read: {exc}"))
        else:
            if isinstance(snr, float):
                with self._link.lock:
                    self._snr, self._snr_t = snr, self._clock()
            ok = not isinstance(snr, float) or snr >= o.min_wifi_snr
            checks.append(PreflightCheck("wifi", ok, f"SNR {snr}" + (f" (min {o.min_wifi_snr:g})"
                                                                    if o.min_wifi_snr > 0 else "")))
        return tuple(checks)

    @property
    def wifi_snr(self) -> float | None:
        """The last Wi-Fi SNR read (``wifi?``), or None."""
        return self._snr

    def arm(self, timeout_s: float) -> None:
        self._require()  # a Tello arms on take-off

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        self._require()
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise DriverError(f"{self._name()}: bad take-off altitude {altitude_m!r}")
        t0 = time.monotonic()
        with self._link.lock:
            self._landed = LandedState.TAKING_OFF
            self._cmd, self._hold_since_s, self._watchdog_landed = None, None, False
            self._yaw_sp = None
        try:
            self._ask_ok("takeoff", timeout_s)
            self._confirm_airborne(min(2.0, max(0.3, timeout_s - (time.monotonic() - t0))))
        except DriverError:
            with self._link.lock:
                self._landed = LandedState.UNKNOWN
            raise
        with self._link.lock:
            self._climb_to_m = altitude_m
            self._yaw_sp = YawSetpoint.fixed(self._yaw_now(), self._clock())
        self._link.wake()
        while time.monotonic() - t0 < timeout_s:
            with self._link.lock:
                st = self._state
                if st is not None and abs(st.height_m - altitude_m) <= 0.04:
                    self._climb_to_m = None
                    self._landed = LandedState.IN_AIR
                    self._hold_since_s = self._clock()
                    self._stop_sends = STOP_REPEATS
                    self._link.wake()
                    return
            time.sleep(0.01)
        with self._link.lock:
            self._climb_to_m = None
            self._landed = LandedState.IN_AIR
            self._hold_since_s = self._clock()
            self._stop_sends = STOP_REPEATS
        raise DriverError(f"{self._name()}: took off but did not reach {altitude_m:.2f} m within {timeout_s:.1f} s")

    def _confirm_airborne(self, within_s: float) -> None:
        """After ``takeoff``'s ``ok``: a state with both ``h`` and ``tof`` above AIRBORNE_MIN_M within ``within_s``,
        or DriverError (the drone is still on the ground; a land is sent in case its motors run)."""
        t_end = time.monotonic() + within_s
        st: TelloState | None = None
        while time.monotonic() < t_end:
            with self._link.lock:
                st = self._state
            if st is not None and st.height_m > AIRBORNE_MIN_M and st.tof_m > AIRBORNE_MIN_M:
                return
            time.sleep(0.02)
        self._send("land")
        seen = "no state" if st is None else f"h {st.height_m:.2f} m, tof {st.tof_m:.2f} m"
        raise DriverError(f"{self._name()}: 'takeoff' answered ok but it is not airborne after {within_s:.1f} s "
                          f"({seen}; both must exceed {AIRBORNE_MIN_M:g} m)")

    def land(self) -> None:
        self._require()
        with self._link.lock:
            self._cmd, self._climb_to_m = None, None
            if self._landed in (LandedState.ON_GROUND, LandedState.LANDING):
                return
            self._landed = LandedState.LANDING
            self._land_resend_s = time.monotonic() + 1.0
        self._send("land")

    def emergency_stop(self) -> None:
        self._require()
        self._send("emergency")
        with self._link.lock:
            self._cmd, self._climb_to_m = None, None
            self._landed = LandedState.ON_GROUND

    # ----------------------------------------------------------- control
    def command(self, cmd: VelocityCommand) -> None:
        if not all(math.isfinite(c) for c in (cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.valid_until_s)):
            raise DriverError(f"{self._name()}: non-finite command {cmd}")
        if cmd.yaw_rad is not None and not math.isfinite(cmd.yaw_rad):
            raise DriverError(f"{self._name()}: non-finite yaw {cmd.yaw_rad}")
        vx, vy, vz = self.limits.clamp(cmd.vx_mps, cmd.vy_mps, cmd.vz_mps)
        self._require()
        with self._link.lock:
            if self._landed is not LandedState.IN_AIR or self._climb_to_m is not None:
                return
            self._cmd = VelocityCommand(vx, vy, vz, cmd.yaw_rad, cmd.valid_until_s)
            self._hold_since_s = None
            self._watchdog_landed = False
            now = self._clock()
            if cmd.yaw_rad is None:
                if self._yaw_sp is not None:
                    self._yaw_sp.freeze(now)  # "keep the heading": it stops turning where it is
            elif self._yaw_sp is None:
                self._yaw_sp = YawSetpoint(deque([(now, cmd.yaw_rad)]))
            else:
                self._yaw_sp.update(now, cmd.yaw_rad)
            rc = self._rc_now()
        self._send_rc(rc)  # at once: the stream carries on from here
        self._link.wake()

    def hold(self) -> None:
        self._require()
        with self._link.lock:
            self._cmd = None
            if self._hold_since_s is None:
                self._hold_since_s = self._clock()
            if self._yaw_sp is not None:
                self._yaw_sp.freeze(self._clock())
            flying = self._landed is LandedState.IN_AIR
            if flying:
                self._stop_sends = STOP_REPEATS - 1
        if flying:
            self._send_rc(RC_ZERO)
            self._link.wake()

    def status(self) -> VehicleStatus:
        if not self._connected:
            return VehicleStatus(LandedState.UNKNOWN, False, False, "disconnected", Authority.NONE)
        with self._link.lock:
            st, age, landed = self._state, self._state_age(), self._landed
            holding = self._cmd is None
        ok = age <= self._link.options.state_timeout_s
        flying = landed in (LandedState.TAKING_OFF, LandedState.IN_AIR, LandedState.LANDING)
        detail = f"state {age:.2f} s old" if math.isfinite(age) else "no state"
        with self._link.lock:
            snr, snr_t = self._snr, self._snr_t
        if snr is not None and snr_t is not None:
            detail += f"; wifi SNR {snr:.0f} ({max(0.0, self._clock() - snr_t):.0f} s ago)"
        if st is not None:
            detail += f"; {st.temp_low_c:.0f}~{st.temp_high_c:.0f} C; h {st.height_m:.2f} m"
        detail += f"; {self.position_source}; rc sent {self.rc_sent}"
        if not ok:
            detail = f"no state for {age:.1f} s; " + detail if math.isfinite(age) else detail
        return VehicleStatus(landed, flying, ok, "hold" if holding and landed is LandedState.IN_AIR else str(landed),
                             Authority.OURS if ok else Authority.NONE,
                             None if st is None else st.battery_pct, (), detail)

    # ----------------------------------------------------------- the link's threads (lock held)
    def _state_age(self) -> float:
        return math.inf if self._state_t is None else max(0.0, self._clock() - self._state_t)

    def _yaw_now(self) -> float:
        """Heading in the take-off frame [rad, ccw] now: the last state's, carried on by the yaw rate last sent
        for the state's age (at most 0.2 s; a state is up to 0.1 s old, 9 deg at 90 deg/s)."""
        if self._state is None:
            return 0.0
        age = 0.0 if self._state_t is None else min(max(0.0, self._clock() - self._state_t), 0.2)
        rate = -self.last_rc.yaw_cw * self._link.options.rad_s_per_rc_unit
        return wrap_angle(self._state.yaw_rad - self._yaw0 + rate * age)

    def _yaw_measured(self) -> float:
        """Heading in the take-off frame [rad, ccw] of the last state (odometry)."""
        return 0.0 if self._state is None else wrap_angle(self._state.yaw_rad - self._yaw0)

    def _rc_now(self) -> RcCommand:
        """The rc of this instant: the active command with the heading now, or the climb, or zero."""
        o = self._link.options
        heading = self._yaw_now()
        rate = 0.0
        sp = self._yaw_sp
        if sp is not None:
            target, ff, w = sp.at(self._clock()), sp.rate_rad_s(), self.limits.max_yaw_rate_rad_s
            e = heading_error(target, heading, ff, w, sp.turn)
            sp.turn = math.copysign(1.0, e) if e != 0.0 else sp.turn
            rate = yaw_rate_command(target, ff, heading, o.yaw_gain_per_s, w, sp.turn)
        if self._climb_to_m is not None:
            h = self._state.height_m if self._state is not None else 0.0
            w = self.limits.max_vertical_speed_mps
            vz = max(-w, min(w, o.climb_gain_per_s * (self._climb_to_m - h)))
            return rc_from_body(0.0, 0.0, vz, rate, o.rc_scale)
        cmd = self._cmd
        if cmd is None:
            return RC_ZERO
        return rc_from_world(cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, rate, heading, o.rc_scale)

    def _on_state(self, raw: dict[str, Any], t_s: float) -> tuple[Odometry | None, list[RangeReading]] | None:
        """A new state dict from djitellopy, measured at ``t_s`` [host clock]: odometry (None while a fresh
        external pose is the odometry) and ranges to push."""
        try:
            st = parse_state(";".join(f"{k}:{v}" for k, v in raw.items()) + ";")
            rngs = ranges_m(st)
        except TelloProtocolError as exc:
            log.warning("%s: bad state: %s", self._name(), exc)
            return None
        o = self._link.options
        prev_t = self._state_t
        self._state, self._state_t = st, t_s
        source = "dead_reckoning"
        z = st.height_m
        ext = self._ext
        ext_fresh = ext is not None and t_s - ext[0] <= o.external_timeout_s
        fix = self._pad_fix(st) if self.position_source == "mission_pad" else None
        if fix is not None:
            (px, py, z), yaw = fix
            self._yaw0 = wrap_angle(st.yaw_rad - yaw)  # the pad's heading re-anchors the IMU's
        elif ext_fresh and ext is not None:
            self._yaw0 = wrap_angle(st.yaw_rad - ext[2])
        airborne = self._landed is not LandedState.ON_GROUND and st.height_m > LANDED_HEIGHT_M
        dt = 0.0 if prev_t is None else min(max(0.0, t_s - prev_t), 0.5)
        vf, vl, vu = self._velocity_estimate(st, prev_t if airborne else None, t_s)
        c, s = math.cos(-self._yaw0), math.sin(-self._yaw0)
        v = (c * vf - s * vl, s * vf + c * vl, vu)
        if fix is None:
            z = self._height_estimate(st.height_m, vu, dt if airborne else 0.0)
        else:
            self._z = z
        if fix is not None:
            self._pos = [px, py]
            self._flight_s, self._fix_sigma_m = 0.0, o.pad_sigma_m
            self.pad_fixes += 1
            source = "mission_pad"
        elif prev_t is not None and self._landed is not LandedState.ON_GROUND and not ext_fresh:
            self._pos[0] += 0.5 * (v[0] + self._vel[0]) * dt
            self._pos[1] += 0.5 * (v[1] + self._vel[1]) * dt
            self._flight_s += dt
        self._vel = v
        self._track_landing(st, t_s)
        if not self._connected:
            return None
        sigma = self._link.options.range_sigma_m
        rr = [RangeReading(t_s, tid, r, sigma) for tid, r in rngs.items()]
        if ext_fresh:
            return None, rr  # the external pose is the odometry, pushed as it arrives
        od = Odometry(t_s=t_s, position_m=(self._pos[0], self._pos[1], z), yaw_rad=self._yaw_measured(),
                      velocity_mps=v, position_sigma_m=self._fix_sigma_m + o.drift_mps * self._flight_s,
                      position_source=source)
        return od, rr

    def _velocity_estimate(self, st: TelloState, t0_s: float | None, t1_s: float) -> tuple[float, float, float]:
        """The velocity [m/s, the Tello's start-up frame] at ``t1_s`` from the state's, which comes in whole dm/s
        per axis.

        A model predicts it from the last estimate (at ``t0_s``, the previous state): each rc sent in between,
        from when it was sent, through a first-order lag of ``response_lag_s`` (turned with the state's heading).
        The prediction is kept within half a resolution step (``velocity_resolution_mps`` / 2) of each measured
        axis: the estimate closest to the model that the measurement allows. ``t0_s`` None (on the ground, the
        first state) or ``velocity_resolution_mps`` 0: the measurement as it is."""
        o = self._link.options
        meas = st.velocity_mps
        q = 0.5 * o.velocity_resolution_mps
        prev = self._v_su
        if t0_s is None or t1_s <= t0_s or q <= 0 or prev is None:
            self._v_su = meas
            return meas
        c, s = math.cos(st.yaw_rad), math.sin(st.yaw_rad)
        log_ = list(self._rc_log)
        cur = next((rc for t, rc in reversed(log_) if t <= t0_s), RC_ZERO)
        v = list(prev)
        t = t0_s
        for tr, rc in [*((tr, rc) for tr, rc in log_ if t0_s < tr <= t1_s), (t1_s, None)]:
            dt = tr - t
            if dt > 0:
                f, left, up, _ = body_from_rc(cur, o.rc_scale)
                cmd = (c * f - s * left, s * f + c * left, up)
                a = 1.0 - math.exp(-dt / o.response_lag_s) if o.response_lag_s > 0 else 1.0
                v = [p + a * (cm - p) for p, cm in zip(v, cmd, strict=True)]
            t = tr
            if rc is not None:
                cur = rc
        est = tuple(min(max(p, m - q), m + q) for p, m in zip(v, meas, strict=True))
        self._v_su = (est[0], est[1], est[2])
        return self._v_su

    def _height_estimate(self, h_m: float, vz_mps: float, dt_s: float) -> float:
        """Height [m]: the state's ``h`` (whole cm, stamped on arrival) blended with the velocity estimate
        (a complementary filter: the velocity carries it between states, ``HEIGHT_BLEND`` of the gap to ``h``
        closes at each); ``h`` itself on the ground."""
        z = self._z
        if dt_s <= 0 or z is None or self._link.options.velocity_resolution_mps <= 0:
            self._z = h_m
            return h_m
        z += 0.5 * (vz_mps + self._vel[2]) * dt_s
        z += HEIGHT_BLEND * (h_m - z)
        self._z = z
        return z

    def _pad_fix(self, st: TelloState) -> tuple[tuple[float, float, float], float] | None:
        """The state's mission-pad fix in the take-off frame: ((x, y, z) [m], yaw [rad]), or None (no pad seen,
        or one not in the config)."""
        mp = st.mission_pad
        pad = self._pads.get(mp.pad_id) if mp is not None else None
        if mp is None or pad is None or self._frame is None:
            return None
        p_w, yaw_w = pad_fix_to_world(mp, pad)
        return self._frame.position_to_vehicle(p_w), self._frame.yaw_to_vehicle(yaw_w)

    def _on_external(self, msg: dict[str, Any], t_s: float) -> Odometry | None:
        """An external world-frame pose (an ``odom`` payload) arrived at ``t_s`` [host clock]: the odometry to
        push (lock held), or None before ``connect``."""
        f = self._frame
        if f is None:
            return None
        p = f.position_to_vehicle((msg["x"], msg["y"], msg["z"]))
        yaw = f.yaw_to_vehicle(msg["yaw"])
        vel = f.velocity_to_vehicle((msg["vx"], msg["vy"], msg["vz"]))
        sig = msg.get("pos_sigma_m")
        self._ext = (t_s, p, yaw)
        self._pos = [p[0], p[1]]
        self._flight_s = 0.0
        self._fix_sigma_m = float(sig) if sig is not None else self._link.options.external_sigma_m
        self._vel = vel
        if not self._connected:
            return None
        return Odometry(t_s=t_s, position_m=p, yaw_rad=yaw, velocity_mps=vel, position_sigma_m=self._fix_sigma_m,
                        position_source="mocap")

    def _track_landing(self, st: TelloState, t_s: float) -> None:
        low = st.height_m <= LANDED_HEIGHT_M
        if self._landed is LandedState.LANDING and low:
            self._landed = LandedState.ON_GROUND
            self._cmd = None
        elif self._landed is LandedState.IN_AIR and low and abs(st.velocity_mps[2]) < 0.05:
            # landed by itself (auto-land, emergency, a pilot): on the ground after 1 s down there
            if self._ground_since_s is None:
                self._ground_since_s = t_s
            elif t_s - self._ground_since_s >= 1.0:
                self._landed, self._cmd = LandedState.ON_GROUND, None
        else:
            self._ground_since_s = None

    def _service(self, now_s: float, rc_due: bool) -> tuple[RcCommand | None, str | None, float]:
        """Watchdog and rc stream: (rc to send or None, other datagram or None, next wake-up [host clock])."""
        land_after = self._link.context.land_after_s
        nxt = math.inf
        rc: RcCommand | None = None
        extra: str | None = None
        cmd = self._cmd
        if cmd is not None and now_s >= cmd.valid_until_s:
            log.info("%s: command deadline passed: rc 0 0 0 0 (link watchdog)", self.agent_id)
            self._cmd, self._hold_since_s = None, cmd.valid_until_s
            self._stop_sends = STOP_REPEATS - 1
            return RC_ZERO, None, now_s + 0.05
        if cmd is not None:
            nxt = cmd.valid_until_s
        if self._landed is LandedState.IN_AIR or self._landed is LandedState.TAKING_OFF:
            if cmd is not None or self._climb_to_m is not None:
                if rc_due:
                    rc = self._rc_now()
            elif rc_due and (self._stop_sends > 0 or self._hold_since_s is not None):
                # holding in the air: rc 0 0 0 0 at the stream's rate until the landing, so that a lost zero, or
                # a late (reordered) rc from before the deadline, is overwritten within one rc period
                self._stop_sends = max(0, self._stop_sends - 1)
                rc = RC_ZERO
        if (self._hold_since_s is not None and self._landed is LandedState.IN_AIR and not self._watchdog_landed):
            land_at = self._hold_since_s + land_after
            if now_s >= land_at:
                log.warning("%s: no command for %.1f s after the last deadline: landing (link watchdog)",
                            self.agent_id, now_s - self._hold_since_s)
                self._watchdog_landed = True
                self._landed = LandedState.LANDING
                self._land_resend_s = time.monotonic() + 1.0
                extra = "land"
            else:
                nxt = min(nxt, land_at)
        if (self._landed is LandedState.LANDING and self._land_resend_s is not None
                and time.monotonic() >= self._land_resend_s and self._state is not None
                and self._state.height_m > LANDED_HEIGHT_M and abs(self._state.velocity_mps[2]) < 0.05):
            self._land_resend_s = time.monotonic() + 1.0  # not descending: the land was lost, send it again
            extra = "land"
        return rc, extra, nxt


class TelloLink(Link):
    """``tello://<ip>``: Tellos over the SDK through djitellopy's process-wide sockets."""

    scheme = "tello"
    Options = TelloLinkOptions
    VehicleOptions = TelloVehicleOptions

    def __init__(self, uri: str, options: TelloLinkOptions, context: LinkContext) -> None:
        super().__init__(uri, options, context)
        self.host = uri.split("://", 1)[1].strip("/").split(":")[0] if "://" in uri else ""
        self.lock = threading.RLock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._threads: list[threading.Thread] = []
        self._subs: list[Any] = []
        self._open = False

    def add_vehicle(self, agent_id: str, options: Any, limits: VehicleLimits) -> TelloVehicle:
        opts = options if isinstance(options, TelloVehicleOptions) else TelloVehicleOptions(**(options or {}))
        veh = TelloVehicle(self, agent_id, opts, limits)
        if any(v.ip == veh.ip for v in self.vehicles.values() if isinstance(v, TelloVehicle)):
            raise DriverError(f"{self.uri}: two vehicles at {veh.ip} (a Tello is told apart by its IP)")
        self.vehicles[agent_id] = veh
        return veh

    def wake(self) -> None:
        self._wake.set()

    def open(self, timeout_s: float) -> None:
        if self._open:
            return
        global _PORTS
        try:
            from djitellopy import tello as dj
        except ImportError as exc:
            raise DriverError(f"{self.uri}: djitellopy is not installed ({exc}); pip install -e '.[tello]'") from None
        o = self.options
        frames = self.context.resources.get("frames") or {}
        for aid, v in self.vehicles.items():
            assert isinstance(v, TelloVehicle)
            f = frames.get(aid)
            v._frame = f if isinstance(f, VehicleFrame) else None
            if v.position_source != "dead_reckoning" and v._frame is None:
                raise DriverError(f"{self.uri}: {aid!r} (position_source {v.position_source!r}) needs its agent's "
                                  f"frame to map a world pose into its take-off frame (LinkContext.resources"
                                  f"['frames'], which Fleet.from_config fills)")
        externals = [v for v in self.vehicles.values() if isinstance(v, TelloVehicle)
                     and v.position_source == "external"]
        bus = self.context.resources.get("bus")
        if externals and bus is None:
            raise DriverError(f"{self.uri}: position_source 'external' needs the bus (LinkContext.resources['bus'], "
                              f"which Fleet.from_config fills)")
        want = (o.local_command_port, o.state_port)
        with _PORTS_LOCK:
            if _PORTS is None and dj.threads_initialized:
                _PORTS = (dj.Tello.CONTROL_UDP_PORT, dj.Tello.STATE_UDP_PORT)
            if _PORTS is not None and _PORTS != want:
                raise DriverError(f"{self.uri}: djitellopy's sockets are bound to ports {_PORTS} in this process; "
                                  f"this link asks for {want} (local_command_port, state_port must match)")
            dj.Tello.LOGGER.setLevel(logging.WARNING)  # it logs every rc at INFO
            dj.Tello.CONTROL_UDP_PORT, dj.Tello.STATE_UDP_PORT = want
            try:
                for v in self.vehicles.values():
                    assert isinstance(v, TelloVehicle)
                    t = dj.Tello(v.ip)
                    t.address = (v.ip, o.command_port)
                    t.retry_count = 1
                    v._tello = t
            except OSError as exc:
                raise DriverError(f"{self.uri}: cannot bind djitellopy's command socket on port "
                                  f"{o.local_command_port}: {exc}") from None
            _PORTS = want
        self._stop.clear()
        for v in externals:
            self._subscribe_external(bus, v)
        loops = [(self._state_loop, "tello-state"), (self._rc_loop, "tello-rc")]
        if o.wifi_poll_s > 0:
            loops.append((self._wifi_loop, "tello-wifi"))
        for target, name in loops:
            th = threading.Thread(target=target, name=f"{name}-{self.host or 'link'}", daemon=True)
            th.start()
            self._threads.append(th)
        self._open = True

    def close(self) -> None:
        if not self._open:
            return
        self._stop.set()
        self._wake.set()
        for th in self._threads:
            th.join(2.0)
        self._threads.clear()
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closed already
                pass
        self._subs.clear()
        try:
            from djitellopy import tello as dj
            for v in self.vehicles.values():
                assert isinstance(v, TelloVehicle)
                v._connected = False
                dj.drones.pop(v.ip, None)
                if v._tello is not None:
                    # djitellopy's Tello.__del__ deletes drones[its host]: point a retired instance elsewhere,
                    # or its garbage collection would unregister the next link's drone at the same address
                    v._tello.address = (f"retired-{id(v._tello)}", 0)
                v._tello = None
        except Exception:  # close never raises
            log.exception("%s: close", self.uri)
        self._open = False

    # ----------------------------------------------------------- threads
    def _state_loop(self) -> None:
        sink = self.context.sink
        while not self._stop.wait(STATE_POLL_S):
            pushes: list[tuple[str, tuple[Odometry | None, list[RangeReading]]]] = []
            with self.lock:
                now = self.context.clock()
                for aid, v in self.vehicles.items():
                    assert isinstance(v, TelloVehicle)
                    t = v._tello
                    if t is None:
                        continue
                    try:
                        raw = t.get_own_udp_object()["state"]
                    except KeyError:
                        continue
                    if raw is v._state_obj or not raw:
                        continue
                    v._state_obj = raw
                    od = v._on_state(dict(raw), now)
                    if od is not None:
                        pushes.append((aid, od))
            # ranges first: a real-time service steps once every agent's new odometry is in
            for aid, (_, rngs) in pushes:
                try:
                    if rngs:
                        sink.ranges(aid, rngs)
                except Exception:
                    log.exception("%s: the telemetry sink raised", aid)
            for aid, (od, _) in pushes:
                if od is None:
                    continue
                try:
                    sink.odometry(aid, od)
                except Exception:
                    log.exception("%s: the telemetry sink raised", aid)

    def _subscribe_external(self, bus: Any, v: TelloVehicle) -> None:
        """Take ``v``'s external pose from ``<prefix>/mocap/<agent>/odom`` (the ``odom`` schema, world frame)."""
        from groundstation.wire.protocol import ProtocolError, decode

        key = external_pose_key(bus.keys.prefix, v.agent_id)
        verifier = getattr(bus, "verifier", None)
        sink = self.context.sink
        warned: set[str] = set()

        def on_sample(sample: Any) -> None:
            t_s = self.context.clock()
            data = sample.payload.to_bytes()
            try:
                if verifier is not None:  # with a bus key, only a signed pose steers a drone
                    att = sample.attachment
                    verifier.verify(key, data, att.to_bytes() if att is not None else None)
                msg = decode("odom", data)
            except ProtocolError as exc:
                if exc.reason not in warned:
                    warned.add(exc.reason)
                    log.warning("%s: external pose on %s refused: %s (further ones counted, not logged)",
                                v.agent_id, key, exc)
                v.external_refused += 1
                return
            with self.lock:
                od = v._on_external(msg, t_s)
            if od is not None:
                try:
                    sink.odometry(v.agent_id, od)
                except Exception:
                    log.exception("%s: the telemetry sink raised", v.agent_id)

        self._subs.append(bus.session.declare_subscriber(key, on_sample))
        log.info("%s: external pose from %s", v.agent_id, key)

    def _wifi_loop(self) -> None:
        """Read each connected drone's Wi-Fi SNR (``wifi?``) every ``wifi_poll_s``, off the rc thread; a drone
        whose command socket is busy (a lifecycle command waiting for its reply) is skipped this round."""
        period = self.options.wifi_poll_s
        while not self._stop.wait(period):
            for v in list(self.vehicles.values()):
                if self._stop.is_set():
                    return
                assert isinstance(v, TelloVehicle)
                if not v._connected or not v._ask_lock.acquire(blocking=False):
                    continue
                v._ask_lock.release()
                try:
                    snr = parse_read_reply("wifi?", v._ask("wifi?", 1.0))
                except (DriverError, TelloProtocolError) as exc:
                    log.debug("%s: wifi? failed: %s", v.agent_id, exc)
                    continue
                if isinstance(snr, float):
                    with self.lock:
                        v._snr, v._snr_t = snr, self.context.clock()

    def _rc_loop(self) -> None:
        period = 1.0 / self.options.rc_rate_hz
        next_rc = self.context.clock()
        while not self._stop.is_set():
            self._wake.clear()
            sends: list[tuple[TelloVehicle, RcCommand | None, str | None]] = []
            with self.lock:
                now = self.context.clock()
                rc_due = now >= next_rc
                if rc_due:
                    next_rc = max(next_rc + period, now - period)
                wake_at = next_rc
                for v in self.vehicles.values():
                    assert isinstance(v, TelloVehicle)
                    if not v._connected:
                        continue
                    rc, extra, nxt = v._service(now, rc_due)
                    wake_at = min(wake_at, nxt)
                    if rc is not None or extra is not None:
                        sends.append((v, rc, extra))
            for v, rc, extra in sends:
                if rc is not None:
                    v._send_rc(rc)
                if extra is not None:
                    v._send(extra)
            self._wake.wait(max(0.0, wake_at - self.context.clock()))


register_link("tello")(TelloLink)
