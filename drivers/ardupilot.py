"""ArduPilot (ArduCopter) vehicles on the pymavlink link: GUIDED velocity control, same link, same watchdog.

There is no separate scheme: a ``mavlink+udpin://`` (or ``udpout``, ``tcp``, ``serial``) link serves
PX4 and ArduPilot vehicles alike. A vehicle's **first heartbeat** decides: ``MAV_AUTOPILOT_ARDUPILOTMEGA``
makes it an :class:`ArduPilotVehicle` (:func:`adopt_autopilot`); the vehicle option ``autopilot``
(``auto``, ``px4``, ``ardupilot``) may insist on one, and then a heartbeat of the other is refused
(connect fails, saying so).

What differs from PX4 (``drivers/mavlink.py``), after ArduCopter 4.x's documentation (tested against
the emulator's ArduPilot personality only, ``sitl/ardupilot_emulator.py``; no real ArduPilot here):

- modes are ArduCopter's mode numbers in ``custom_mode`` (GUIDED 4, LOITER 5, RTL 6, LAND 9, BRAKE 17, ...);
  a mode is entered with MAV_CMD_DO_SET_MODE, which ArduPilot acknowledges once, and is trusted only
  when a heartbeat received after the request reports it;
- ``arm`` switches to GUIDED first (ArduCopter takes off in GUIDED only), ``takeoff`` sends
  MAV_CMD_NAV_TAKEOFF with the altitude in param7 [m above home], waits to be in the air at the
  altitude in GUIDED (a failsafe's or a pilot's mode chosen meanwhile is never overridden), then starts
  streaming; ``land`` switches to LAND
  (DO_SET_MODE 9), re-sent until the vehicle is seen landing;
- velocity + yaw set-points are the same SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) at the
  link's set-point rate; ArduPilot drops a velocity target after ``GUID_TIMEOUT`` (3 s) and stops;
- **a stall of our stream** longer than ``0.8 * GUID_TIMEOUT``: ArduPilot has stopped by itself and
  stays in GUIDED, so nothing would stop a resumed stream from flying it again. The link treats it
  as lost (``authority = pilot``, velocity commands ignored, only ``resume_offboard()`` flies it
  again), but since it is still ours in GUIDED it **holds** it (zero-velocity set-points) and
  **lands** it ``land_after_s`` after the stall began: every stop ends hold -> land;
- leaving GUIDED (a pilot's switch, the GCS failsafe's RTL or LAND) loses the vehicle, as for PX4;
- parameters are encoded as C casts (a float whatever the type), not byte-wise;
- pre-flight judges FS_GCS_ENABLE, GUID_TIMEOUT and FENCE_ENABLE (``drivers/ardupilot_params.py``;
  ``allow_unsafe_params`` flies anyway, as for PX4); the offboard-loss time of the stall rule is
  GUID_TIMEOUT, read at connect.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time

from pymavlink.dialects.v20 import common as mavlink

from groundstation.drivers.ardupilot_params import PARAMS as ARDUPILOT_PARAMS
from groundstation.drivers.ardupilot_params import judge as judge_ardupilot_param
from groundstation.drivers.base import DriverError, LandedState, Odometry, RangeReading
from groundstation.drivers.mavlink import STREAM_GAP_FRACTION, MavlinkVehicle
from groundstation.drivers.offboard import OffboardState

log = logging.getLogger("groundstation.drivers.ardupilot")

COPTER_MODES: dict[str, int] = {"stabilize": 0, "acro": 1, "alt_hold": 2, "auto": 3, "guided": 4, "loiter": 5,
                                "rtl": 6, "circle": 7, "land": 9, "drift": 11, "sport": 13, "flip": 14,
                                "autotune": 15, "poshold": 16, "brake": 17, "throw": 18, "avoid_adsb": 19,
                                "guided_nogps": 20, "smart_rtl": 21, "flowhold": 22, "follow": 23, "zigzag": 24,
                                "systemid": 25, "autorotate": 26, "auto_rtl": 27, "turtle": 28}
"""ArduCopter's flight mode numbers (``ArduCopter/mode.h``), by the lower-case names used in ``status().mode``."""
_MODE_NAMES = {v: k for k, v in COPTER_MODES.items()}
_VEL_YAW_MASK = 0b111 | (0b111 << 6) | (1 << 11)  # ignore position, acceleration, yaw rate
_IGNORE_YAW = 1 << 10
_AUTOPILOT_NAMES = {mavlink.MAV_AUTOPILOT_PX4: "PX4", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot"}


def copter_mode_name(custom_mode: int) -> str:
    """``guided``, ``land``, ... from ArduCopter's custom mode number (``mode<N>`` for one not listed)."""
    return _MODE_NAMES.get(custom_mode, f"mode{custom_mode}")


def adopt_autopilot(vehicle: MavlinkVehicle, autopilot: int) -> bool:
    """The first heartbeat's ``autopilot`` field decides the vehicle's class (reader thread, link lock held).

    ArduPilot makes ``vehicle`` an :class:`ArduPilotVehicle` (its ``__class__`` is replaced: the two share
    every attribute, the subclass only overrides the autopilot's rules). False, and the heartbeat is not
    taken, when the vehicle option ``autopilot`` insists on another autopilot (the reason is the vehicle's
    detail, which connect's error quotes)."""
    want = vehicle.options.autopilot
    is_ardupilot = autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    if (want == "ardupilot" and not is_ardupilot) or (want == "px4" and autopilot != mavlink.MAV_AUTOPILOT_PX4):
        got = _AUTOPILOT_NAMES.get(autopilot, f"MAV_AUTOPILOT {autopilot}")
        why = f"its heartbeat says {got}, but the vehicle option autopilot is {want!r}: not taken"
        if vehicle._detail != why:
            log.error("%s: %s", vehicle.agent_id, why)
            vehicle._detail = why
        return False
    if is_ardupilot and not isinstance(vehicle, ArduPilotVehicle):
        vehicle.__class__ = ArduPilotVehicle
        log.info("%s: ArduPilot heartbeat: flown in GUIDED", vehicle.agent_id)
    vehicle._detail = ""
    return True


class ArduPilotVehicle(MavlinkVehicle):
    """An ArduCopter on a MAVLink link, flown in GUIDED. State is changed under the link's lock."""

    _LAND_MODE = "land"
    _LOSS_PARAM = "GUID_TIMEOUT"
    _PREFLIGHT_PARAMS = ARDUPILOT_PARAMS
    _judge_param = staticmethod(judge_ardupilot_param)
    _stall_hold_since_s: float | None = None
    """Host time [s] our stream stopped, while the vehicle holds in GUIDED before the landing (else None).
    A class default: the instance may have been made a MavlinkVehicle and adopted at its first heartbeat."""

    @property
    def mode(self) -> str:
        return copter_mode_name(self._custom_mode) if self._hb_count else "unknown"

    # ----------------------------------------------------------- the reader thread (lock held)
    def _on_message(self, msg: mavlink.MAVLink_message, addr: tuple[str, int], wall_s: float, host_s: float
                    ) -> Odometry | RangeReading | None:
        out = super()._on_message(msg, addr, wall_s, host_s)
        if msg.get_type() == "PARAM_VALUE" and self._peer == addr and self._peer_wall_s == wall_s:
            pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            self._params[pid] = (float(msg.param_value), wall_s)  # ArduPilot: a C cast, whatever the type
        return out

    def _check_offboard(self, wall_s: float) -> None:
        """A heartbeat: a vehicle we had in GUIDED that reports another mode is lost to us (no silent return)."""
        if self._state == OffboardState.ACTIVE and wall_s > self._active_since_wall_s and self.mode != "guided":
            self._lose(f"vehicle left GUIDED (mode {self.mode})")
        if self._stall_hold_since_s is not None and self.mode != "guided":
            self._stall_hold_since_s = None  # a pilot or a failsafe has it now: no hold or landing of ours
        if self._state == OffboardState.LANDING and not self.armed and self._landed is LandedState.ON_GROUND:
            self._state = OffboardState.IDLE

    # ----------------------------------------------------------- the stream thread (lock held)
    def _service(self, now_s: float, wall_s: float) -> None:
        if not self._connected or self._peer is None:
            return
        if self._state == OffboardState.ACTIVE and self._last_sent_wall_s is not None:
            gap = wall_s - self._last_sent_wall_s
            if gap > STREAM_GAP_FRACTION * self._of_loss_t_s:
                self._lose(f"our set-point stream stalled for {gap:.2f} s (GUID_TIMEOUT {self._of_loss_t_s:.2f} s: "
                           "it stopped by itself); holding, then landing")
                self._stall_hold_since_s = now_s - gap
        if self._state == OffboardState.LOST and self._stall_hold_since_s is not None:
            if now_s - self._stall_hold_since_s >= self._link.context.land_after_s:
                log.warning("%s: held %.1f s in GUIDED after our stream stalled: landing (link watchdog)",
                            self.agent_id, now_s - self._stall_hold_since_s)
                self._stall_hold_since_s = None
                self._start_landing(wall_s)
                return
            self._send_velocity((0.0, 0.0, 0.0), None)  # hold where it stopped
            return
        super()._service(now_s, wall_s)

    def _send_velocity(self, v: tuple[float, float, float], yaw: float | None) -> None:
        mask = _VEL_YAW_MASK | (_IGNORE_YAW if yaw is None else 0)
        boot_ms = int((time.monotonic() - self._link.started_wall_s) * 1000) & 0xFFFFFFFF
        self._send(self._link.mav.set_position_target_local_ned_encode(
            boot_ms, self.options.system_id, self.options.component_id, mavlink.MAV_FRAME_LOCAL_NED, mask,
            0.0, 0.0, 0.0, v[0], v[1], v[2], 0.0, 0.0, 0.0, 0.0 if yaw is None else yaw, 0.0))

    def _send_land(self, wall_s: float) -> None:
        self._land_sent_wall_s = wall_s
        with contextlib.suppress(DriverError):
            self._send(self._mode_command("land"))

    def _mode_command(self, name: str) -> mavlink.MAVLink_message:
        return self._link.mav.command_long_encode(self.options.system_id, self.options.component_id,
                                                  mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                  mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_MODES[name],
                                                  0, 0, 0, 0, 0)

    # ----------------------------------------------------------- lifecycle
    def set_mode(self, name: str, timeout_s: float) -> None:
        """Switch to an ArduCopter mode (``guided``, ``loiter``, ``brake``, ...): ACCEPTED, then a heartbeat
        received after the request reports it. Raises DriverError (refused, or not seen within ``timeout_s``)."""
        self._need()
        if name not in COPTER_MODES:
            raise DriverError(f"{self._name()}: unknown ArduCopter mode {name!r}")
        end = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < end:
            t0 = time.monotonic()
            last = self._command_long(mavlink.MAV_CMD_DO_SET_MODE,
                                      (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_MODES[name]),
                                      max(0.3, end - time.monotonic()))
            if last == mavlink.MAV_RESULT_ACCEPTED and self._wait(
                    lambda t0=t0: self._hb_wall_s is not None and self._hb_wall_s > t0 and self.mode == name,
                    max(0.0, min(2.5, end - time.monotonic()))):
                return
            time.sleep(min(0.2, max(0.0, end - time.monotonic())))
        raise DriverError(f"{self._name()}: mode {name.upper()} not entered (last result {last}, mode {self.mode})")

    def arm(self, timeout_s: float) -> None:
        self._need()
        end = time.monotonic() + timeout_s
        if not self.armed and self.mode != "guided":
            self.set_mode("guided", max(0.3, (end - time.monotonic()) / 2))  # ArduCopter takes off in GUIDED only
        super().arm(max(0.2, end - time.monotonic()))

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        self._need()
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise DriverError(f"{self._name()}: bad take-off altitude {altitude_m!r}")
        if not self.armed:
            raise DriverError(f"{self._name()}: take-off refused, not armed")
        end = time.monotonic() + timeout_s
        if self.mode != "guided":
            self.set_mode("guided", max(0.3, (end - time.monotonic()) / 4))
        res = self._command_long(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan, altitude_m),
                                 max(0.3, end - time.monotonic()))
        if res != mavlink.MAV_RESULT_ACCEPTED:
            raise DriverError(f"{self._name()}: take-off refused (result {res}, mode {self.mode})")

        def climbed() -> bool:
            return self._landed is LandedState.IN_AIR and -self._z_ned >= altitude_m - 0.1 and self.mode == "guided"

        if not self._wait(climbed, max(0.0, end - time.monotonic())):
            raise DriverError(f"{self._name()}: take-off did not finish within {timeout_s:.1f} s "
                              f"(mode {self.mode}, {self._landed})")
        with self._link.lock:
            # still in GUIDED (the last heartbeat says so): the stream is ours. No DO_SET_MODE here: a failsafe's or
            # a pilot's mode chosen meanwhile is never overridden (a later heartbeat out of GUIDED loses it to them)
            if self.mode != "guided":
                raise DriverError(f"{self._name()}: left GUIDED during the take-off (mode {self.mode})")
            self._state, self._cmd, self._yaw_sp, self._detail = OffboardState.ACTIVE, None, None, ""
            self._last_sent_wall_s, self._stall_hold_since_s = None, None
            self._active_since_wall_s = time.monotonic()
            self._hold_since_s = self._link.context.clock()  # the watchdog lands it if no command ever comes

    def _enter_offboard(self, end_wall_s: float) -> None:
        """GUIDED, confirmed from a heartbeat received after the request; then the stream is ours (ACTIVE).
        Only for :meth:`resume_offboard` (an explicit decision); the take-off stays in the GUIDED it climbed in."""
        with self._link.lock:
            self._state, self._cmd, self._yaw_sp, self._detail = OffboardState.ENTERING, None, None, ""
            self._last_sent_wall_s, self._stall_hold_since_s = None, None
        try:
            self.set_mode("guided", max(0.3, end_wall_s - time.monotonic()))
        except DriverError:
            with self._link.lock:
                self._state = OffboardState.IDLE
            raise
        with self._link.lock:
            if self._state != OffboardState.ENTERING:
                raise DriverError(f"{self._name()}: GUIDED entry interrupted ({self._detail or self._state})")
            self._state, self._active_since_wall_s = OffboardState.ACTIVE, time.monotonic()
