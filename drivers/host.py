"""DriverHost: puts one or more drivers on the bus. The I/O edge between drivers and Zenoh.

For each driver it publishes odometry, ranges and status, holds a liveliness
token ``<prefix>/alive/agent/<id>``, receives ``cmd`` messages and, through a
:class:`groundstation.core.failsafe.CommandGate`, turns them into ``send_velocity``,
``hold`` or ``land`` calls. The same host runs in two ways:

- driven: the caller (the SITL world in lockstep) calls :meth:`publish_telemetry`
  and :meth:`apply` at the instants it chooses, with its own clock;
- free-running: :meth:`run` loops at a fixed rate on the wall clock until stopped.

A driver that raises is logged (once per message), its status reports the link as
bad, and the other vehicles carry on. :meth:`shutdown` holds and then lands every
vehicle; it is what every exit path ends in.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from groundstation.drivers.base import Driver, DriverError

from groundstation.bus import Bus
from groundstation.core.failsafe import Action, Command, CommandGate

log = logging.getLogger("groundstation.drivers")


@dataclass
class _Slot:
    driver: Driver
    gate: CommandGate
    seq: dict[str, int] = field(default_factory=dict)
    last_action: Action | None = None
    last_error: str | None = None
    errors: int = 0
    last_status_s: float = -1e18


class DriverHost:
    """Bridges drivers to the bus. ``clock()`` returns seconds (wall or simulated)."""

    def __init__(
        self,
        bus: Bus,
        drivers: Iterable[Driver],
        clock: Callable[[], float] = time.monotonic,
        land_after_s: float = 3.0,
        status_period_s: float = 0.5,
    ) -> None:
        self.bus = bus
        self.clock = clock
        self.status_period_s = status_period_s
        self._slots: dict[str, _Slot] = {d.agent_id: _Slot(d, CommandGate(land_after_s)) for d in drivers}
        self._lock = threading.Lock()
        self._started = False
        self.commands_received = 0
        self.on_command: Callable[[str, Command], None] | None = None
        """Called (on Zenoh's thread) after a valid command for an agent was accepted."""

    @property
    def agent_ids(self) -> list[str]:
        return list(self._slots)

    def gate(self, agent_id: str) -> CommandGate:
        return self._slots[agent_id].gate

    def last_command_tick(self, agent_id: str) -> int | None:
        """The ``tick`` of the last command received for ``agent_id`` (lockstep), if any."""
        with self._lock:
            cmd = self._slots[agent_id].gate.command
        return cmd.tick if cmd is not None else None

    def last_action(self, agent_id: str) -> Action | None:
        return self._slots[agent_id].last_action

    # ------------------------------------------------------------------ setup
    def start(self, connect: bool = True) -> None:
        """Connect the drivers, declare presence, subscribe to commands and the service's presence."""
        keys = self.bus.keys
        for aid, slot in self._slots.items():
            if connect:
                slot.driver.connect()
            self.bus.declare_token(keys.alive_agent(aid))
            self.bus.subscribe(keys.cmd(aid), self._on_cmd)
        self.bus.watch_presence(keys.alive_service(), self._on_service_presence)
        self._started = True

    def takeoff_all(self, altitude_m: float) -> None:
        now = self.clock()
        for slot in self._slots.values():
            self._call(slot, "arm", slot.driver.arm)
            self._call(slot, "takeoff", lambda s=slot: s.driver.takeoff(altitude_m))
            with self._lock:
                slot.gate.arm(now)

    # ------------------------------------------------------------------ bus callbacks
    def _on_cmd(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        slot = self._slots.get(ids.get("agent", ""))
        if slot is None:
            return
        cmd = Command(
            mode=msg["mode"], vx_mps=msg["vx"], vy_mps=msg["vy"], vz_mps=msg["vz"], yaw_rad=msg["yaw"],
            ttl_s=msg["ttl_s"], received_s=self.clock(), tick=msg.get("tick"),
        )
        with self._lock:
            slot.gate.receive(cmd)
            self.commands_received += 1
        if self.on_command is not None:
            self.on_command(slot.driver.agent_id, cmd)

    def _on_service_presence(self, key: str, alive: bool) -> None:
        now = self.clock()
        with self._lock:
            for slot in self._slots.values():
                if alive:
                    slot.gate.service_back()
                else:
                    slot.gate.service_lost(now)
        if not alive:
            log.warning("the service's liveliness token is gone: holding, landing in %.1f s unless it returns",
                        next(iter(self._slots.values())).gate.land_after_s if self._slots else 0.0)

    # ------------------------------------------------------------------ driving
    def _call(self, slot: _Slot, what: str, fn: Callable[[], Any]) -> Any:
        try:
            result = fn()
        except DriverError as exc:
            slot.errors += 1
            text = f"{slot.driver.agent_id}: {what} failed: {exc}"
            if text != slot.last_error:
                log.error("%s", text)
            slot.last_error = text
        except Exception as exc:
            slot.errors += 1
            text = f"{slot.driver.agent_id}: {what} raised {type(exc).__name__}: {exc}"
            if text != slot.last_error:
                log.exception("%s", text)
            slot.last_error = text
        else:
            if slot.last_error is not None and slot.last_error.startswith(f"{slot.driver.agent_id}: {what} "):
                log.info("%s: %s works again", slot.driver.agent_id, what)
                slot.last_error = None
            return result
        return None

    def _next_seq(self, slot: _Slot, key: str) -> int:
        n = slot.seq.get(key, 0)
        slot.seq[key] = n + 1
        return n

    def publish_telemetry(self, now_s: float | None = None) -> dict[str, list[str]]:
        """Publish each driver's odometry, new ranges and (every ``status_period_s``) status.

        Returns, per agent, the targets it published a range to (lockstep announces them).
        """
        now = self.clock() if now_s is None else now_s
        keys = self.bus.keys
        published: dict[str, list[str]] = {}
        for aid, slot in self._slots.items():
            published[aid] = []
            odom = self._call(slot, "odometry", slot.driver.odometry)
            if odom is not None:
                msg: dict[str, Any] = {
                    "v": 1, "t": odom.t_s, "seq": self._next_seq(slot, "odom"), "frame": "world",
                    "x": odom.position_m[0], "y": odom.position_m[1], "z": odom.position_m[2], "yaw": odom.yaw_rad,
                    "vx": odom.velocity_mps[0], "vy": odom.velocity_mps[1], "vz": odom.velocity_mps[2],
                }
                if odom.tick is not None:
                    msg["tick"] = odom.tick
                self._publish(slot, "odom", keys.odom(aid), msg)
            for r in self._call(slot, "ranges", slot.driver.ranges) or []:
                rmsg: dict[str, Any] = {"v": 1, "t": r.t_s, "seq": self._next_seq(slot, "range/" + r.target_id),
                                        "range_m": r.range_m, "sigma_m": r.sigma_m}
                if r.tick is not None:
                    rmsg["tick"] = r.tick
                if self._publish(slot, "range", keys.range(aid, r.target_id), rmsg):
                    published[aid].append(r.target_id)
            if now - slot.last_status_s >= self.status_period_s:
                slot.last_status_s = now
                self.publish_status(aid, now)
        return published

    def publish_status(self, agent_id: str, now_s: float) -> None:
        slot = self._slots[agent_id]
        st = self._call(slot, "status", slot.driver.status)
        if st is None:
            return
        msg = {
            "v": 1, "t": now_s, "seq": self._next_seq(slot, "status"), "armed": st.armed, "flying": st.flying,
            "battery_pct": st.battery_pct, "mode": st.mode[:64], "link_ok": st.link_ok and slot.last_error is None,
            "holding": slot.last_action is not Action.VELOCITY, "detail": (slot.last_error or st.detail)[:256],
        }
        self._publish(slot, "status", self.bus.keys.status(agent_id), msg)

    def _publish(self, slot: _Slot, kind: str, key: str, msg: dict[str, Any]) -> bool:
        try:
            self.bus.publish(kind, key, msg)
            return True
        except Exception as exc:  # noqa: BLE001 - bad driver data must not stop the others
            slot.errors += 1
            text = f"{slot.driver.agent_id}: not publishing {kind}: {exc}"
            if text != slot.last_error:
                log.error("%s", text)
            slot.last_error = text
            return False

    def apply(self, now_s: float | None = None) -> None:
        """Ask every gate what to do now and do it."""
        now = self.clock() if now_s is None else now_s
        for slot in self._slots.values():
            with self._lock:
                decision = slot.gate.decide(now)
            prev = slot.last_action
            slot.last_action = decision.action
            if decision.action is Action.VELOCITY and decision.command is not None:
                c = decision.command
                errors_before = slot.errors
                self._call(slot, "send_velocity",
                           lambda s=slot, c=c: s.driver.send_velocity(c.vx_mps, c.vy_mps, c.vz_mps, c.yaw_rad))
                if slot.errors > errors_before:  # refused: never leave the previous velocity standing
                    self._call(slot, "hold", slot.driver.hold)
            elif decision.action is Action.HOLD:
                if prev is not Action.HOLD:
                    log.info("%s: holding (%s)", slot.driver.agent_id, decision.reason)
                self._call(slot, "hold", slot.driver.hold)
            elif decision.action is Action.LAND and prev is not Action.LAND:
                log.warning("%s: landing (%s)", slot.driver.agent_id, decision.reason)
                self._call(slot, "land", slot.driver.land)

    def run(self, rate_hz: float, stop: threading.Event) -> None:
        """Free-running loop on the wall clock: telemetry and commands at ``rate_hz`` until ``stop``."""
        period = 1.0 / rate_hz
        next_t = time.monotonic()
        try:
            while not stop.is_set():
                self.publish_telemetry()
                self.apply()
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
                else:
                    next_t = time.monotonic()
        finally:
            self.shutdown("host loop ended")

    def shutdown(self, reason: str) -> None:
        """Hold, then land every vehicle (idempotent)."""
        for slot in self._slots.values():
            with self._lock:
                already = slot.gate.landed
                slot.gate.request_land(reason)
            if not already:
                self._call(slot, "hold", slot.driver.hold)
                log.info("%s: landing (%s)", slot.driver.agent_id, reason)
                self._call(slot, "land", slot.driver.land)
            slot.last_action = Action.LAND

    def close(self) -> None:
        for slot in self._slots.values():
            try:
                slot.driver.close()
            except Exception:
                log.exception("%s: close failed", slot.driver.agent_id)
