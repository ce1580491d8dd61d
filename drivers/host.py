"""DriverHost: puts the vehicles of one or more links on the bus. The I/O edge between drivers and Zenoh.

Per vehicle it publishes what the vehicle pushes (odometry mapped to the ``world`` frame
through the agent's :class:`groundstation.core.frames.VehicleFrame`, ranges, status),
holds a liveliness token ``<prefix>/alive/agent/<id>``, and turns ``cmd`` messages, through
a :class:`groundstation.core.failsafe.CommandGate`, into vehicle calls **as they arrive**:
a velocity command goes down with its deadline (received + ``ttl_s``, host clock), which the
link's own watchdog enforces whatever this host does.

Lifecycle calls (connect, pre-flight, take off, land) run for all vehicles at once, each in
its own thread with a timeout; a vehicle's gate is armed (its failsafe clock starts) when
its own take-off ends. Commands for a vehicle whose gate is not armed are not flown.

:meth:`tick` (driven by the SITL world in lockstep, or by :meth:`run`, the free-running
loop on the wall clock) applies what the gates decide over time: hold when a command
expires or the service goes away, land after ``land_after_s``; and publishes status.
:meth:`shutdown` holds and then lands every vehicle, all at once; every exit path ends in it.

Commands are flown only from the service session the host is bound to (with a bus key:
:meth:`bind_service`, else the first signer). With several service shards
(:attr:`DriverHost.max_services` > 1, ``service.shards``) each agent is bound on its own, to the first
of at most ``max_services`` sessions that signs a command for it, so one host serves agents of
several shards; a further session, or another session for an agent already bound, is still refused
(``other_service``).
"""

from __future__ import annotations

import logging
import math
import secrets
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import msgspec
from msgspec import UNSET

from groundstation.bus import Bus, shard_of_token
from groundstation.core.failsafe import Action, Command, CommandGate
from groundstation.core.frames import IDENTITY, VehicleFrame, wrap_angle
from groundstation.drivers.base import (
    DriverError,
    LandedState,
    Odometry,
    PreflightCheck,
    RangeReading,
    Vehicle,
    VehicleStatus,
    VelocityCommand,
)
from groundstation.profiling import PROFILE, perf_ns
from groundstation.wire.auth import ReplayGuard
from groundstation.wire.protocol import (
    MAX_BATCH_BYTES,
    MAX_BATCH_ITEMS,
    ProtocolError,
    batch_item_size,
    decode,
    encode_message,
    prepare_batch,
    to_dict,
)
from groundstation.wire.schema import Odom as OdomMsg
from groundstation.wire.schema import Range as RangeMsg

log = logging.getLogger("groundstation.drivers")

_ENCODE = msgspec.json.Encoder().encode
_CHECK = {"odom": msgspec.json.Decoder(list[OdomMsg]), "range": msgspec.json.Decoder(list[RangeMsg])}
"""Check a tick's odometry (range) messages at once, as :func:`decode` checks each: the structs' constraints."""


_Pending = tuple[str, str, bytes, Any]
"""A message queued for the next telemetry batch: its key under the prefix, kind, bytes and struct."""


def _valid(kind: str, data: bytes) -> bool:
    try:
        decode(kind, data)
    except ProtocolError:
        return False
    return True

HOST_ACTIONS = frozenset({"hold", "resume", "land", "emergency_stop"})
"""The ``control`` actions a driver host answers (the others are a flight's: ``groundstation fly``)."""


@dataclass(frozen=True)
class PhaseResult:
    """How one vehicle's lifecycle phase ended: ``ok``, or the error; ``duration_s`` of wall time."""

    agent_id: str
    phase: str
    ok: bool
    detail: str
    duration_s: float


HOLD_SETTLE_S = 2.0
"""``land_all``: the longest wait between the hold and the landing for a vehicle still moving [s]."""
SETTLED_MPS = 0.5
"""``land_all``: slow enough to start the landing [m/s, horizontal]."""


@dataclass
class _Slot:
    vehicle: Vehicle
    frame: VehicleFrame
    gate: CommandGate
    seq: dict[str, int] = field(default_factory=dict)
    flight_armed: bool = False
    last_action: Action | None = None
    last_error: str | None = None
    errors: int = 0
    last_status_s: float = -1e18
    last_cmd_tick: int | None = None
    ignored_before_takeoff: int = 0
    preflight: tuple[PreflightCheck, ...] = ()
    last_status: VehicleStatus | None = None
    landing_on_its_own: bool = False
    """A landing the host did not order was reported (a ``failsafe_vehicle_landing`` event went out)."""
    speed_mps: float | None = None
    """Horizontal speed of the latest odometry [m/s, world frame], and when it came [s, ``time.monotonic``]."""
    speed_wall_s: float = -1e18
    identity: bool = False
    """``frame`` is the identity (vehicle frame = world frame)."""
    applied: Command | None = None
    """The gate's command the vehicle last took (its ``command`` returned): not handed to it again while the gate
    decides that same command (a vehicle flies a command until its deadline: once is enough)."""

    def __post_init__(self) -> None:
        self.identity = self.frame.is_identity


class _TelemetryKey(NamedTuple):
    """One telemetry key of one vehicle (:meth:`DriverHost.telemetry_tick`): its slot, the kind, the key, the key
    under the prefix (in a batch), the ``seq`` counter's name, the agent and the target ("" for odometry)."""

    slot: _Slot
    kind: str
    key: str
    rel_key: str
    seq_key: str
    agent_id: str
    target_id: str


class DriverHost:
    """Bridges vehicles to the bus. ``clock()`` returns seconds (wall or simulated): the host clock that every
    timestamp and deadline of its vehicles is on."""

    def __init__(self, bus: Bus, clock: Callable[[], float] = time.monotonic, land_after_s: float = 3.0,
                 status_period_s: float = 0.5, lost_after_s: float = 1.0,
                 land_below_battery_pct: float = 0.0) -> None:
        self.bus = bus
        self.clock = clock
        self.land_after_s = land_after_s
        self.lost_after_s = lost_after_s
        self.land_below_battery_pct = land_below_battery_pct
        """A flying vehicle whose status reports a battery below this [%] is landed (0: off)."""
        self.require_signed = bus.verifier is not None
        """With a bus key, only commands signed with it are accepted (:mod:`groundstation.wire.auth`)."""
        self._bound: dict[str, str] = {}
        """Agent -> the signing session id of the service whose commands it flies (:meth:`bind_service`, else the
        first signed command's; see :attr:`max_services`); commands of any other session are refused."""
        self.max_services = 1
        self.shard_of: dict[str, int] = {}
        """Agent -> the index of the service shard that owns it (``service.shards`` > 1; set before :meth:`start`):
        when that shard's token ``<p>/alive/shard/<i>`` goes, its agents hold as on a loss of the service."""
        """How many service sessions this host may be bound to at once (``service.shards``). 1: the first signed
        command binds every vehicle to its session; more: each vehicle is bound to the first session that signs
        a command for it, among at most this many."""
        self.refused: Counter[str] = Counter()
        """Commands refused, by reason (``other_service``, ``replayed``, ``service_lost``)."""
        self._refused_logged: set[str] = set()
        self._replay = ReplayGuard()
        self._ack_seq = 0
        self.status_period_s = status_period_s
        self._slots: dict[str, _Slot] = {}
        self._lock = threading.RLock()
        self._pub_lock = threading.Lock()
        self._published_ranges: dict[str, list[str]] = {}
        self.commands_received = 0
        self.on_command: Callable[[str, Command], None] | None = None
        """Called (on Zenoh's thread) after a valid command for an agent was accepted and applied."""
        self.on_phase: Callable[[PhaseResult], None] | None = None
        """Called after each vehicle's lifecycle phase (for a line per vehicle and phase)."""
        self.event_source = "drivers"
        """The ``source`` of the failsafe events this host publishes on ``<prefix>/event``."""
        self._ev_lock = threading.Lock()
        self._ev_outbox: list[dict[str, Any]] = []
        self._ev_seq = 0
        settings = getattr(bus, "settings", None)
        self.batch_telemetry = bool(getattr(settings, "batch", False))
        """Publish the vehicles' telemetry as batches (``<prefix>/batch/<host_id>/telemetry``: one per tick, flushed by
        :meth:`take_published_ranges` and :meth:`tick`) and take commands from ``<prefix>/batch/<host_id>/cmd``
        too (``zenoh.batch``; docs/protocol.md, Batches). Set before :meth:`start`."""
        self.batch_agents: set[str] | None = None
        """With :attr:`batch_telemetry`: only these agents' telemetry is batched (None: all); the others' goes
        out one message at a time, as without batching."""
        self.host_id = f"h{secrets.token_hex(6)}"
        """This host's id in batch keys (random per host)."""
        self._pending: list[tuple[str, str, bytes, Any]] = []
        self._rel_keys: dict[tuple[str, str], _TelemetryKey] = {}
        """(agent, target or "" for odometry) -> its telemetry key (:meth:`telemetry_tick`)."""
        self._batch_seq = 0
        self.batches_published = 0

    # ------------------------------------------------------------------ setup
    def add(self, vehicle: Vehicle, frame: VehicleFrame = IDENTITY) -> None:
        """Serve ``vehicle`` (before :meth:`start`), mapping its native frame to the world through ``frame``."""
        self._slots[vehicle.agent_id] = _Slot(vehicle, frame, CommandGate(self.land_after_s, self.lost_after_s))
        self._rel_keys.clear()

    def add_all(self, vehicles: Iterable[Vehicle], frames: dict[str, VehicleFrame] | None = None) -> None:
        for v in vehicles:
            self.add(v, (frames or {}).get(v.agent_id, IDENTITY))

    @property
    def agent_ids(self) -> list[str]:
        return list(self._slots)

    def vehicle(self, agent_id: str) -> Vehicle:
        return self._slots[agent_id].vehicle

    def gate(self, agent_id: str) -> CommandGate:
        return self._slots[agent_id].gate

    def last_command_tick(self, agent_id: str) -> int | None:
        """The ``tick`` of the last command applied for ``agent_id`` (lockstep), if any."""
        with self._lock:
            return self._slots[agent_id].last_cmd_tick

    def last_action(self, agent_id: str) -> Action | None:
        return self._slots[agent_id].last_action

    def start(self) -> None:
        """Declare presence, subscribe to commands and watch the service's presence."""
        keys = self.bus.keys
        for aid in self._slots:
            self.bus.declare_token(keys.alive_agent(aid))
            self.bus.subscribe(keys.cmd(aid), self._on_cmd, require_signed=self.require_signed)
        if self.batch_telemetry:  # the service answers a batching host with command batches
            self.bus.subscribe(keys.batch_cmd(self.host_id), self._on_cmd, kinds=frozenset({"cmd"}),
                               require_signed=self.require_signed, batch_handler=self._on_cmd_batch)
        self.bus.watch_presence(keys.alive_service(), self._on_service_presence)
        if self.shard_of:
            self.watch_shards()
        self.bus.subscribe(keys.control(), self._on_control, require_signed=self.require_signed)

    @property
    def bound_sid(self) -> str | None:
        """The one service session every bound vehicle takes commands from (None: none bound, or several)."""
        with self._lock:
            sids = set(self._bound.values())
        return next(iter(sids)) if len(sids) == 1 else None

    @bound_sid.setter
    def bound_sid(self, sid: str | None) -> None:
        self.bind_service(sid)

    def bound_sids(self) -> dict[str, str]:
        """Agent -> the service session it takes commands from (the bound agents only)."""
        with self._lock:
            return dict(self._bound)

    def bind_service(self, sid: str | None, agents: Iterable[str] | None = None) -> None:
        """Take commands only from the session signing as ``sid`` (the launcher knows its service's), for
        ``agents`` (default: every vehicle); ``sid`` None unbinds them (the next signer binds)."""
        with self._lock:
            for aid in (list(self._slots) if agents is None else [a for a in agents if a in self._slots]):
                if sid is None:
                    self._bound.pop(aid, None)
                else:
                    self._bound[aid] = sid

    def resume(self, reason: str = "operator", ids: Iterable[str] | None = None) -> list[str]:
        """An operator's decision: end an operator hold, and after a loss of the service fly the
        commands of the service that signs next (bind to it) again. Returns the agents that resume
        (landed ones, and ones neither held nor cut off from the service, do not)."""
        with self._lock:
            now = self.clock()
            slots = self._pick(ids)
            if self.max_services <= 1:
                if any(s.gate.lost for s in slots):
                    self._bound.clear()
            else:  # shards: the vehicles cut off from their service fly the next session that signs for them
                for s in slots:
                    if s.gate.lost:
                        self._bound.pop(s.vehicle.agent_id, None)
            out = [s.vehicle.agent_id for s in slots if s.flight_armed and (s.gate.lost or s.gate.on_operator_hold)
                   and s.gate.resume(now)]
            for aid in out:
                self._failsafe_event(aid, "operator_resume", f"flight resumed by an operator ({reason})", level="info")
        if out:
            log.warning("resuming %s (%s)", ", ".join(out), reason)
        self._flush_events()
        return out

    def operator_hold(self, reason: str = "operator", ids: Iterable[str] | None = None) -> list[str]:
        """Hover the flying vehicles (``ids``, default all) whatever the service commands, without
        landing, until :meth:`resume`. Returns the agents now held."""
        with self._lock:
            out = []
            for s in self._pick(ids):
                if s.flight_armed and not s.gate.landed:
                    s.gate.operator_hold()
                    self._failsafe_event(s.vehicle.agent_id, "operator_hold", f"holding on an operator's request "
                                         f"({reason}) until resumed", level="info")
                    self._act(s, self.clock())
                    out.append(s.vehicle.agent_id)
        if out:
            log.warning("operator hold of %s (%s)", ", ".join(out), reason)
        self._flush_events()
        return out

    def operator_land(self, reason: str = "operator", ids: Iterable[str] | None = None) -> list[str]:
        """Land the flying vehicles (``ids``, default all) now, without waiting. Returns the agents landing."""
        with self._lock:
            out = []
            for s in self._pick(ids):
                if s.flight_armed and not s.gate.landed:
                    s.gate.request_land(f"operator: {reason}")
                    self._failsafe_event(s.vehicle.agent_id, "operator_land", f"landing on an operator's request "
                                         f"({reason})")
                    self._act(s, self.clock())
                    out.append(s.vehicle.agent_id)
        self._flush_events()
        return out

    def _pick(self, ids: Iterable[str] | None) -> list[_Slot]:
        if ids is None:
            return list(self._slots.values())
        return [self._slots[a] for a in ids if a in self._slots]

    def _on_control(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        """An operator's request on ``<prefix>/control/request`` (signed when the host has a bus key)."""
        sid = ids.get("sid")
        if sid is not None:
            try:
                with self._lock:
                    self._replay.check(sid, self.bus.keys.control(), int(msg["seq"]))
            except ProtocolError as exc:
                self._refuse("replayed", str(exc))
                return
        if msg["action"] not in HOST_ACTIONS:
            return  # ``takeoff``, ``start``: phases of a flight, answered by ``groundstation fly``, not by a host
        wanted = msg.get("agents")
        mine = [a for a in (wanted if wanted is not None else self._slots) if a in self._slots]
        if not mine:
            return  # for another host's vehicles
        action, reason = msg["action"], msg.get("reason") or f"request {msg['id']}"
        threading.Thread(target=self._answer_control, args=(msg["id"], action, reason, mine),
                         name=f"control-{action}", daemon=True).start()  # never block Zenoh's thread

    def _answer_control(self, request_id: str, action: str, reason: str, agents: list[str]) -> None:
        if action == "hold":
            done = self.operator_hold(reason, agents)
        elif action == "resume":
            done = self.resume(reason, agents)
        elif action == "land":
            done = self.operator_land(reason, agents)
        else:
            res = self.emergency_stop_all(f"operator: {reason}", agents)
            done = [a for a, r in res.items() if r.ok]
        rest = [a for a in agents if a not in done]
        detail = f"{action}: {', '.join(done) or 'none'}"
        if rest:
            detail += f"; not applicable to {', '.join(rest)} (not flying, landed, or nothing to resume)"
        with self._ev_lock:
            seq = self._ack_seq
            self._ack_seq += 1
        try:
            self.bus.publish("control_ack", self.bus.keys.control_ack(),
                             {"v": 1, "t": self.clock(), "seq": seq, "id": request_id, "action": action,
                              "source": self.event_source, "ok": bool(done), "agents": done, "detail": detail[:512]})
        except Exception as exc:  # noqa: BLE001
            log.warning("could not acknowledge the operator's %s: %s", action, exc)

    def _refuse(self, reason: str, text: str) -> None:
        self.refused[reason] += 1
        if reason not in self._refused_logged:
            self._refused_logged.add(reason)
            log.warning("refused: %s (further ones like it are counted, not logged)", text)

    # ------------------------------------------------------------------ lifecycle, all vehicles at once
    def _parallel(self, phase: str, fn: Callable[[_Slot], Any], timeout_s: float,
                  ids: Iterable[str] | None = None) -> dict[str, PhaseResult]:
        """Run ``fn(slot)`` for every vehicle in its own thread; a vehicle still busy after ``timeout_s`` fails."""
        results: dict[str, PhaseResult] = {}
        lock = threading.Lock()
        t0 = time.monotonic()

        def one(slot: _Slot) -> None:
            aid = slot.vehicle.agent_id
            start = time.monotonic()
            try:
                fn(slot)
                res = PhaseResult(aid, phase, True, "ok", time.monotonic() - start)
            except DriverError as exc:
                res = PhaseResult(aid, phase, False, str(exc), time.monotonic() - start)
            except Exception as exc:
                log.exception("%s: %s raised", aid, phase)
                res = PhaseResult(aid, phase, False, f"{type(exc).__name__}: {exc}", time.monotonic() - start)
            with lock:
                results.setdefault(aid, res)

        chosen = [self._slots[a] for a in (ids if ids is not None else self._slots) if a in self._slots]
        threads = [threading.Thread(target=one, args=(s,), name=f"{phase}-{s.vehicle.agent_id}", daemon=True)
                   for s in chosen]
        for th in threads:
            th.start()
        for th in threads:
            th.join(max(0.0, t0 + timeout_s + 0.5 - time.monotonic()))
        with lock:
            for s in chosen:
                aid = s.vehicle.agent_id
                results.setdefault(aid, PhaseResult(aid, phase, False, f"timed out after {timeout_s:.1f} s",
                                                    time.monotonic() - t0))
            out = dict(results)
        for s in chosen:
            r = out[s.vehicle.agent_id]
            if not r.ok:
                self._note_error(s, f"{r.agent_id}: {phase} failed: {r.detail}")
            if self.on_phase is not None:
                self.on_phase(r)
        return out

    def connect_all(self, timeout_s: float, ids: Iterable[str] | None = None) -> dict[str, PhaseResult]:
        return self._parallel("connect", lambda s: s.vehicle.connect(timeout_s), timeout_s, ids)

    def preflight_all(self, timeout_s: float, ids: Iterable[str] | None = None) -> dict[str, PhaseResult]:
        def one(s: _Slot) -> None:
            checks = s.vehicle.preflight(timeout_s)
            s.preflight = tuple(checks)
            bad = [c for c in checks if not c.ok]
            if bad:
                raise DriverError("; ".join(f"{c.name}: {c.detail or 'failed'}" for c in bad))

        return self._parallel("preflight", one, timeout_s, ids)

    def takeoff_all(self, altitude_m: float, timeout_s: float,
                    ids: Iterable[str] | None = None, hold: str | None = None) -> dict[str, PhaseResult]:
        """Arm and take off every vehicle at once to ``altitude_m`` [m, world z]; each gate is armed when that
        vehicle's own take-off ends. With ``hold`` (a reason), each vehicle is put on an operator hold as its
        gate is armed, so it hovers until :meth:`resume` (``groundstation fly --operator``)."""

        def one(s: _Slot) -> None:
            s.vehicle.arm(timeout_s)
            # world altitude -> height above the vehicle frame's origin (frames rotate about z only)
            s.vehicle.takeoff(altitude_m - s.frame.params.origin_m[2], timeout_s)
            with self._lock:
                s.gate.arm(self.clock())
                s.flight_armed = True
                s.last_action = Action.HOLD
                s.landing_on_its_own = False
                if hold is not None:
                    s.gate.operator_hold()
                    self._failsafe_event(s.vehicle.agent_id, "operator_hold", f"holding on an operator's request "
                                         f"({hold}) until resumed", level="info")
                    self._act(s, self.clock())
            self._flush_events()

        return self._parallel("takeoff", one, timeout_s, ids)

    def land_all(self, reason: str, timeout_s: float, ids: Iterable[str] | None = None) -> dict[str, PhaseResult]:
        """Hold, then land every vehicle at once, and wait until each reports it is on the ground."""

        def one(s: _Slot) -> None:
            with self._lock:
                if s.flight_armed and not s.gate.landed:
                    self._failsafe_event(s.vehicle.agent_id, "failsafe_shutdown", f"holding, then landing ({reason})")
                s.gate.request_land(reason)
                s.last_action = Action.LAND
            self._flush_events()
            st = s.vehicle.status()
            if st.landed_state is not LandedState.ON_GROUND:
                try:
                    s.vehicle.hold()
                except DriverError as exc:
                    log.warning("%s: hold before landing failed: %s", s.vehicle.agent_id, exc)
                else:
                    self._settle(s, min(HOLD_SETTLE_S, timeout_s / 4))
                log.info("%s: landing (%s)", s.vehicle.agent_id, reason)
                s.vehicle.land()
            deadline = time.monotonic() + timeout_s
            while s.vehicle.status().landed_state is not LandedState.ON_GROUND:
                if time.monotonic() > deadline:
                    raise DriverError(f"still {s.vehicle.status().landed_state} after {timeout_s:.1f} s")
                time.sleep(0.02)

        return self._parallel("land", one, timeout_s, ids)

    @staticmethod
    def _settle(s: _Slot, max_s: float) -> None:
        """After the hold, wait (at most ``max_s``) while fresh odometry shows the vehicle still moving faster than
        :data:`SETTLED_MPS`: an autopilot's landing from speed flies on (a real PX4 went 15-25 m from 5 m/s when
        LAND followed the hold at once). No fresh odometry (a stopped world, a silent link): no wait."""
        end = time.monotonic() + max_s
        while time.monotonic() < end:
            fresh = time.monotonic() - s.speed_wall_s < 0.5
            if not fresh or s.speed_mps is None or s.speed_mps <= SETTLED_MPS:
                return
            time.sleep(0.02)

    def emergency_stop_all(self, reason: str, ids: Iterable[str] | None = None) -> dict[str, PhaseResult]:
        """Cut the motors of every vehicle at once (an operator's kill switch: the vehicles fall)."""
        log.critical("emergency stop (%s)", reason)

        def one(s: _Slot) -> None:
            with self._lock:
                s.gate.request_land(f"emergency stop: {reason}")
                s.last_action = Action.LAND
                self._failsafe_event(s.vehicle.agent_id, "emergency_stop", f"emergency stop: motors cut ({reason})",
                                     level="error")
            self._flush_events()
            s.vehicle.emergency_stop()

        return self._parallel("emergency_stop", one, 5.0, ids)

    # ------------------------------------------------------------------ telemetry sink (any thread)
    def _next_seq(self, slot: _Slot, key: str) -> int:
        n = slot.seq.get(key, 0)
        slot.seq[key] = n + 1
        return n

    def odometry(self, agent_id: str, odom: Odometry) -> None:
        slot = self._slots.get(agent_id)
        if slot is None:
            return
        f = slot.frame
        p = f.position_to_world(odom.position_m)
        v = f.velocity_to_world(odom.velocity_mps)
        slot.speed_mps, slot.speed_wall_s = math.hypot(v[0], v[1]), time.monotonic()
        with self._pub_lock:
            msg: dict[str, Any] = {
                "v": 1, "t": odom.t_s, "seq": self._next_seq(slot, "odom"), "frame": "world",
                "x": p[0], "y": p[1], "z": p[2], "yaw": f.yaw_to_world(odom.yaw_rad),
                "vx": v[0], "vy": v[1], "vz": v[2],
            }
            if odom.position_sigma_m is not None:
                msg["pos_sigma_m"] = odom.position_sigma_m
            if odom.position_source:
                msg["pos_source"] = odom.position_source[:32]
            if odom.tick is not None:
                msg["tick"] = odom.tick
            self._publish(slot, "odom", self.bus.keys.odom(agent_id), msg)

    def _batched(self, agent_id: str) -> bool:
        return self.batch_telemetry and (self.batch_agents is None or agent_id in self.batch_agents)

    def ranges(self, agent_id: str, readings: list[RangeReading]) -> None:
        slot = self._slots.get(agent_id)
        if slot is None:
            return
        with self._pub_lock:
            for r in readings:
                msg: dict[str, Any] = {"v": 1, "t": r.t_s, "seq": self._next_seq(slot, "range/" + r.target_id),
                                       "range_m": r.range_m, "sigma_m": r.sigma_m}
                if r.tick is not None:
                    msg["tick"] = r.tick
                if self._publish(slot, "range", self.bus.keys.range(agent_id, r.target_id), msg):
                    self._published_ranges.setdefault(agent_id, []).append(r.target_id)

    def telemetry_tick(self, t_s: float, agent_ids: Sequence[str], positions_m: Sequence[Sequence[float]],
                       yaws_rad: Sequence[float], velocities_mps: Sequence[Sequence[float]],
                       ranges: tuple[Sequence[int], Sequence[str], Sequence[float | None]], range_sigma_m: float,
                       tick: int | None = None, position_sigma_m: float | None = None,
                       position_source: str = "") -> None:
        """A tick of many vehicles pushed at once (a SITL link): exactly what :meth:`ranges` for every agent with
        readings, in order, then :meth:`odometry` for every agent do, with the same messages, checks and
        refusals, for less per agent (batched telemetry: each message is built as its struct, encoded once, and
        the tick's messages are checked against their schema in one decoding; a message that fails is
        published, or refused, by the one-by-one path, which names what is wrong).

        ``agent_ids[i]``'s odometry: ``positions_m[i]`` [m], ``yaws_rad[i]`` [rad], ``velocities_mps[i]`` [m/s],
        all floats in the vehicle's native frame, measured at ``t_s`` [s, host clock], with ``tick``,
        ``position_sigma_m`` and ``position_source`` (as :class:`Odometry`'s). ``ranges``: per reading, the index
        of its agent in ``agent_ids``, the target and the range [m] (None: none, skipped), with ``range_sigma_m``,
        ``t_s`` and ``tick``. Any thread."""
        who, tids, rngs = ranges
        if not (self.batch_telemetry and self.batch_agents is None):
            per_agent: dict[int, list[RangeReading]] = {}
            for i, tid, r in zip(who, tids, rngs, strict=True):
                if r is not None:
                    per_agent.setdefault(i, []).append(RangeReading(t_s, tid, r, range_sigma_m, tick))
            for i, readings in per_agent.items():
                self.ranges(agent_ids[i], readings)
            for aid, p, yaw, vel in zip(agent_ids, positions_m, yaws_rad, velocities_mps, strict=True):
                self.odometry(aid, Odometry(t_s, (p[0], p[1], p[2]), yaw, (vel[0], vel[1], vel[2]),
                                            position_sigma_m, position_source, tick))
            return
        prof = PROFILE.on
        if prof:
            t0 = perf_ns()
        rel = self._rel_keys
        tick_field: Any = UNSET if tick is None else tick
        wall = time.monotonic()
        with self._pub_lock:
            # per message: its _TelemetryKey and struct; the ranges first, then the odometry
            ks: list[_TelemetryKey] = []
            msgs: list[msgspec.Struct] = []
            add_k, add_m = ks.append, msgs.append
            for i, tid, r in zip(who, tids, rngs, strict=True):
                if r is None:
                    continue
                aid = agent_ids[i]
                k = rel.get((aid, tid)) or self._telemetry_key(aid, tid)
                if k is None:
                    continue
                seqs = k.slot.seq
                n = seqs.get(k.seq_key, 0)
                seqs[k.seq_key] = n + 1
                add_k(k)
                add_m(RangeMsg(v=1, t=t_s, seq=n, range_m=r, sigma_m=range_sigma_m, tick=tick_field))
            n_ranges = len(ks)
            sigma: Any = UNSET if position_sigma_m is None else position_sigma_m
            source: Any = position_source[:32] if position_source else UNSET
            hypot = math.hypot
            for aid, p, yaw, vel in zip(agent_ids, positions_m, yaws_rad, velocities_mps, strict=True):
                k = rel.get((aid, "")) or self._telemetry_key(aid, "")
                if k is None:
                    continue
                slot = k.slot
                if slot.identity:  # (what the frame's methods give for floats, without the calls)
                    pw, vw, yaw_w = p, vel, wrap_angle(yaw)
                else:
                    f = slot.frame
                    pw, vw, yaw_w = f.position_to_world(p), f.velocity_to_world(vel), f.yaw_to_world(yaw)
                slot.speed_mps, slot.speed_wall_s = hypot(vw[0], vw[1]), wall
                seqs = slot.seq
                n = seqs.get("odom", 0)
                seqs["odom"] = n + 1
                add_k(k)
                add_m(OdomMsg(v=1, t=t_s, seq=n, frame="world", x=pw[0], y=pw[1], z=pw[2], yaw=yaw_w, vx=vw[0],
                              vy=vw[1], vz=vw[2], tick=tick_field, pos_sigma_m=sigma, pos_source=source))
            enc = _ENCODE
            data = [enc(m) for m in msgs]
            try:  # every message against its schema at once (as each would be alone: the same decoder's checks)
                _CHECK["range"].decode(b"[" + b",".join(data[:n_ranges]) + b"]")
                _CHECK["odom"].decode(b"[" + b",".join(data[n_ranges:]) + b"]")
                ok = None
            except msgspec.MsgspecError:
                ok = [_valid(k.kind, d) for k, d in zip(ks, data, strict=True)]
            published = self._published_ranges
            if ok is None:
                self._pending.extend(zip([k.rel_key for k in ks], [k.kind for k in ks], data, msgs, strict=True))
                for k in ks[:n_ranges]:
                    published.setdefault(k.agent_id, []).append(k.target_id)
            else:
                for k, d, m, good in zip(ks, data, msgs, ok, strict=True):
                    if good:
                        self._pending.append((k.rel_key, k.kind, d, m))
                    elif not self._publish(k.slot, k.kind, k.key, to_dict(m)):
                        continue  # (the one-by-one path refused it, and said why)
                    if k.kind == "range":
                        published.setdefault(k.agent_id, []).append(k.target_id)
        if prof:
            PROFILE.add("publish", perf_ns() - t0)

    def _telemetry_key(self, agent_id: str, target_id: str) -> _TelemetryKey | None:
        """The :class:`_TelemetryKey` of ``agent_id``'s range to ``target_id`` ("": its odometry), kept; None
        for an agent this host does not serve."""
        slot = self._slots.get(agent_id)
        if slot is None:
            return None
        keys = self.bus.keys
        key = keys.range(agent_id, target_id) if target_id else keys.odom(agent_id)
        k = _TelemetryKey(slot, "range" if target_id else "odom", key, key[len(keys.prefix) + 1:],
                          "range/" + target_id if target_id else "odom", agent_id, target_id)
        self._rel_keys[(agent_id, target_id)] = k
        return k

    def status(self, agent_id: str, status: VehicleStatus) -> None:
        """A vehicle pushed a status change: publish it now."""
        slot = self._slots.get(agent_id)
        if slot is not None:
            self._publish_status(slot, status, self.clock())

    def take_published_ranges(self) -> dict[str, list[str]]:
        """Per agent, the targets a range was published to since the last call (the lockstep clock names them)."""
        self.flush_telemetry()  # the clock that names them is published next
        with self._pub_lock:
            out, self._published_ranges = self._published_ranges, {}
        return {aid: out.get(aid, []) for aid in self._slots}

    def flush_telemetry(self) -> int:
        """Publish the telemetry batched since the last flush (as one batch, or several beyond
        ``MAX_BATCH_BYTES``); returns the number of batches published. Any thread."""
        with self._pub_lock:
            pending, self._pending = self._pending, []
            if not pending:
                return 0
            # the items' batch_item_size summed (it is len(key) + len(data) + a constant)
            total = sum(len(item[0]) + len(item[2]) for item in pending) + len(pending) * batch_item_size("", b"")
            if total <= MAX_BATCH_BYTES - 256 and len(pending) <= MAX_BATCH_ITEMS:
                chunks = [pending]  # (what _chunks gives when everything fits in one batch)
            else:
                chunks = self._chunks(pending, [batch_item_size(item[0], item[2]) for item in pending])
            seqs = list(range(self._batch_seq, self._batch_seq + len(chunks)))
            self._batch_seq += len(chunks)
        key = self.bus.keys.batch_telemetry(self.host_id)
        now = self.clock()
        for seq, chunk in zip(seqs, chunks, strict=True):
            try:
                self.bus.publish("telemetry_batch", key, prepare_batch("telemetry_batch", now, seq, chunk))
                self.batches_published += 1
            except Exception as exc:  # noqa: BLE001 - a failed batch must not stop the host
                log.warning("not publishing a telemetry batch of %d messages: %s", len(chunk), exc)
        return len(chunks)

    @staticmethod
    def _chunks(pending: list[_Pending], sizes: list[int]) -> list[list[_Pending]]:
        """``pending`` in batches of at most ``MAX_BATCH_BYTES`` - 256 bytes and ``MAX_BATCH_ITEMS`` items."""
        chunks: list[list[_Pending]] = [[]]
        size = 0
        for item, n in zip(pending, sizes, strict=True):
            if chunks[-1] and (size + n > MAX_BATCH_BYTES - 256 or len(chunks[-1]) >= MAX_BATCH_ITEMS):
                chunks.append([])
                size = 0
            chunks[-1].append(item)
            size += n
        return chunks

    def _publish_status(self, slot: _Slot, st: VehicleStatus, now_s: float) -> None:
        slot.last_status = st
        slot.last_status_s = now_s
        low = self.land_below_battery_pct
        if (low > 0 and st.battery_pct is not None and st.battery_pct < low and slot.flight_armed
                and not slot.gate.landed):
            aid = slot.vehicle.agent_id
            with self._lock:
                slot.gate.request_land(f"low battery: {st.battery_pct:.0f} % (below {low:g} %)")
                self._failsafe_event(aid, "failsafe_low_battery", f"battery at {st.battery_pct:.0f} %, below "
                                     f"failsafe.land_below_battery_pct = {low:g} %: landing")
                self._act(slot, now_s)
            self._flush_events()
        if (slot.flight_armed and not slot.landing_on_its_own and not slot.gate.landed
                and st.landed_state in (LandedState.LANDING, LandedState.ON_GROUND)):
            slot.landing_on_its_own = True  # its link's watchdog or the autopilot: the host did not order it
            aid = slot.vehicle.agent_id
            log.warning("%s: the vehicle reports %s without a land from this host (its link's watchdog or "
                        "the autopilot)", aid, st.landed_state)
            self._failsafe_event(aid, "failsafe_vehicle_landing",
                                 f"the vehicle reports {st.landed_state} without a land from this host")
            self._flush_events()
        failed = [c for c in slot.preflight if not c.ok]
        with self._pub_lock:
            msg = {
                "v": 1, "t": now_s, "seq": self._next_seq(slot, "status"), "armed": st.armed, "flying": st.flying,
                "battery_pct": st.battery_pct, "mode": (st.mode or "unknown")[:64],
                "link_ok": st.link_ok and slot.last_error is None,
                "holding": slot.last_action is not Action.VELOCITY, "detail": (slot.last_error or st.detail)[:256],
                "landed_state": str(st.landed_state), "authority": str(st.authority),
                "preflight": ("ok" if not failed else "; ".join(f"{c.name}: {c.detail}" for c in failed))[:256]
                if slot.preflight else "",
            }
            self._publish(slot, "status", self.bus.keys.status(slot.vehicle.agent_id), msg)

    def _publish(self, slot: _Slot, kind: str, key: str, msg: dict[str, Any]) -> bool:
        """Publish (or, batching, validate and queue for the next batch) one message; False when refused.
        Called with ``_pub_lock`` held."""
        try:
            if self._batched(slot.vehicle.agent_id):
                prof = PROFILE.on
                if prof:
                    t0 = perf_ns()
                data, st = encode_message(kind, msg)  # validated once, here: the batch carries these bytes
                self._pending.append((key[len(self.bus.keys.prefix) + 1:], kind, data, st))
                if prof:
                    PROFILE.add("publish", perf_ns() - t0)
                return True
            self.bus.publish(kind, key, msg)
            return True
        except Exception as exc:  # noqa: BLE001 - bad driver data must not stop the others
            self._note_error(slot, f"{slot.vehicle.agent_id}: not publishing {kind}: {exc}")
            return False

    # ------------------------------------------------------------------ commands (Zenoh's thread)
    def _on_cmd(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        slot = self._slots.get(ids.get("agent", ""))
        if slot is None:
            return
        with self._lock:
            cmd = self._take_cmd(slot, ids, msg)
        self._flush_events()
        if cmd is not None and self.on_command is not None:
            self.on_command(slot.vehicle.agent_id, cmd)

    def _on_cmd_batch(self, items: list[tuple[str, dict[str, str], dict[str, Any]]]) -> None:
        """A command batch's valid items (``Bus.subscribe``'s ``batch_handler``): each as :meth:`_on_cmd` takes
        a single command, under one taking of the host's lock, with one flush of the events after; an item
        whose handling fails is logged and the others stand."""
        taken: list[tuple[str, Command]] = []
        with self._lock:
            for _kind, ids, msg in items:
                slot = self._slots.get(ids.get("agent", ""))
                if slot is None:
                    continue
                try:
                    cmd = self._take_cmd(slot, ids, msg)
                except Exception:  # a bug on one item must not lose the others
                    log.exception("%s: handling its command (in a batch) failed", slot.vehicle.agent_id)
                    continue
                if cmd is not None:
                    taken.append((slot.vehicle.agent_id, cmd))
        self._flush_events()
        if self.on_command is not None:
            for aid, cmd in taken:
                self.on_command(aid, cmd)

    def _take_cmd(self, slot: _Slot, ids: dict[str, str], msg: dict[str, Any]) -> Command | None:
        """One command for ``slot`` (the host lock is held): refused (None) when signed by another service than
        the bound one or replayed; else handed to the gate and acted on. Returns the command taken."""
        sid = ids.get("sid")
        if sid is not None:  # signed (the bus checked the signature): bound service only, no replays
            aid = slot.vehicle.agent_id
            bound = self._bound.get(aid)
            if bound is None:
                self._bind_first(slot, sid)
                bound = self._bound.get(aid)
            if sid != bound:
                self._refuse("other_service", f"{aid}: signed by session {sid}, not by the service this "
                                              f"vehicle is bound to ({bound}); a restarted service is flown "
                                              "only after an operator resumes")
                return None
            try:
                self._replay.check(sid, self.bus.keys.cmd(slot.vehicle.agent_id), int(msg["seq"]))
            except ProtocolError as exc:
                self._refuse("replayed", str(exc))
                return None
        cmd = Command(mode=msg["mode"], vx_mps=msg["vx"], vy_mps=msg["vy"], vz_mps=msg["vz"], yaw_rad=msg["yaw"],
                      ttl_s=msg["ttl_s"], received_s=self.clock(), tick=msg.get("tick"))
        self.commands_received += 1
        if not slot.flight_armed:
            slot.ignored_before_takeoff += 1
            if slot.ignored_before_takeoff == 1:
                log.info("%s: commands before its take-off ended are not flown", slot.vehicle.agent_id)
        else:
            was_lost = slot.gate.lost
            slot.gate.receive(cmd)
            if slot.gate.lost and not was_lost and not slot.gate.landed:
                aid = slot.vehicle.agent_id
                log.warning("%s: the service counts as lost (%s): holding, landing in %.1f s unless an operator "
                            "resumes", aid, slot.gate.lost, self.land_after_s)
                self._failsafe_event(aid, "failsafe_service_lost", f"the service counts as lost "
                                     f"({slot.gate.lost}): holding, landing in {self.land_after_s:g} s unless "
                                     "an operator resumes")
            self._act(slot, cmd.received_s)
        slot.last_cmd_tick = cmd.tick
        return cmd

    def _bind_first(self, slot: _Slot, sid: str) -> None:
        """The first signed command for an unbound vehicle (host lock held): one service (``max_services`` 1)
        binds every vehicle, while none has lost the service; shards: this vehicle, while it has not lost its
        service, to ``sid`` if that is a session already bound or there is room for one more."""
        if self.max_services <= 1:
            if not self._bound and not any(s.gate.lost for s in self._slots.values()):
                self._bound = dict.fromkeys(self._slots, sid)
                log.info("taking commands from the service signing as %s", sid)
            return
        sids = set(self._bound.values())
        if not slot.gate.lost and (sid in sids or len(sids) < self.max_services):
            self._bound[slot.vehicle.agent_id] = sid
            if sid not in sids:
                log.info("taking commands from the service signing as %s (a shard: %d of at most %d sessions)",
                         sid, len(sids) + 1, self.max_services)

    def _on_service_presence(self, key: str, alive: bool) -> None:
        if key != self.bus.keys.alive_service():
            # a token whose key expression only intersects the service's (``<p>/alive/**``): not the service
            self._refuse("foreign_token", f"ignored a liveliness token {key!r}: only "
                                          f"{self.bus.keys.alive_service()!r} is the service's")
            return
        self._service_presence(list(self._slots.values()), alive, "the service's")

    def watch_shards(self) -> None:
        """Watch the service shards' tokens ``<p>/alive/shard/*`` (:attr:`shard_of`; :meth:`start` does it when
        that is set)."""
        self.bus.watch_presence(f"{self.bus.keys.prefix}/alive/shard/*", self._on_shard_presence)

    def _on_shard_presence(self, key: str, alive: bool) -> None:
        """A service shard's token ``<p>/alive/shard/<i>``: only the agents that shard owns are concerned."""
        index = shard_of_token(self.bus.keys, key)
        if index is None:
            self._refuse("foreign_token", f"ignored a liveliness token {key!r}: not a service shard's")
            return
        slots = [s for a, s in self._slots.items() if self.shard_of.get(a) == index]
        if slots:
            self._service_presence(slots, alive, f"service shard {index}'s")

    def _service_presence(self, slots: list[_Slot], alive: bool, whose: str) -> None:
        """The service (or the shard) that commands ``slots`` came (``alive``) or went: gone, they void their
        command and hold at once, and land after ``land_after_s`` unless an operator resumes; back, nothing
        resumes by itself."""
        with self._lock:
            now = self.clock()
            for slot in slots:
                was_lost = slot.gate.lost is not None
                if alive:
                    slot.gate.service_back()
                else:
                    slot.gate.service_lost(now)
                if slot.flight_armed:
                    if not slot.gate.landed:
                        aid = slot.vehicle.agent_id
                        if not alive and not was_lost:  # once per loss: the command gap may have told it first
                            self._failsafe_event(aid, "failsafe_service_lost", f"{whose} liveliness token is "
                                                 f"gone: holding, landing in {self.land_after_s:g} s unless an "
                                                 "operator resumes")
                        elif slot.gate.lost is not None:
                            self._failsafe_event(aid, "failsafe_service_back", f"{whose} token is back: "
                                                 "its commands are not flown until an operator resumes",
                                                 level="info")
                    self._act(slot, now)
            after_loss = any(s.gate.lost is not None for s in slots)
        if not alive:
            log.warning("%s liveliness token is gone: holding, landing in %.1f s unless an operator resumes",
                        whose, self.land_after_s)
        elif after_loss:
            log.warning("%s liveliness token is back: its commands are not flown until an operator "
                        "resumes (motion never resumes by itself after a loss of the service)", whose)
        else:
            log.info("%s token is present", whose)
        self._flush_events()

    # ------------------------------------------------------------------ failsafe events
    def _failsafe_event(self, agent_id: str, code: str, text: str, level: str = "warning") -> None:
        """Queue a failsafe event (``code`` of EVENT_CODES) for ``<prefix>/event``; any lock may be held."""
        msg = {"v": 1, "t": self.clock(), "level": level, "source": self.event_source, "code": code,
               "agent": agent_id, "text": f"{agent_id}: {text}"[:512]}
        with self._ev_lock:
            self._ev_outbox.append(msg)

    def _flush_events(self) -> None:
        """Publish the queued failsafe events (call without the host's lock)."""
        with self._ev_lock:
            out, self._ev_outbox = self._ev_outbox, []
            for msg in out:
                msg["seq"] = self._ev_seq
                self._ev_seq += 1
        for msg in out:
            try:
                self.bus.publish("event", self.bus.keys.event(), msg)
            except Exception as exc:  # noqa: BLE001 - an event must never stop a failsafe
                log.debug("could not publish a failsafe event: %s", exc)

    # ------------------------------------------------------------------ applying decisions
    def _note_error(self, slot: _Slot, text: str) -> None:
        slot.errors += 1
        if text != slot.last_error:
            log.error("%s", text)
        slot.last_error = text

    def _call(self, slot: _Slot, what: str, fn: Callable[[], Any]) -> bool:
        try:
            fn()
        except DriverError as exc:
            self._note_error(slot, f"{slot.vehicle.agent_id}: {what} failed: {exc}")
            return False
        except Exception as exc:
            log.exception("%s: %s raised", slot.vehicle.agent_id, what)
            self._note_error(slot, f"{slot.vehicle.agent_id}: {what} raised {type(exc).__name__}: {exc}")
            return False
        if slot.last_error is not None and slot.last_error.startswith(f"{slot.vehicle.agent_id}: {what} "):
            log.info("%s: %s works again", slot.vehicle.agent_id, what)
            slot.last_error = None
        return True

    def _act(self, slot: _Slot, now: float) -> None:
        """Do what the gate decides now (the host lock is held)."""
        decision = slot.gate.decide(now)
        prev = slot.last_action
        slot.last_action = decision.action
        v = slot.vehicle
        if decision.action is Action.VELOCITY and decision.command is not None:
            c = decision.command
            if c is slot.applied and prev is Action.VELOCITY:
                return  # (the host's tick after the command's arrival: the vehicle has it)
            slot.applied = None
            vn = slot.frame.velocity_to_vehicle((c.vx_mps, c.vy_mps, c.vz_mps))
            yaw = None if c.yaw_rad is None else slot.frame.yaw_to_vehicle(c.yaw_rad)
            vc = VelocityCommand(vn[0], vn[1], vn[2], yaw, c.expires_s)
            if not self._call(slot, "command", lambda: v.command(vc)):
                self._call(slot, "hold", v.hold)  # refused: never leave the previous velocity standing
                slot.last_action = Action.HOLD
                self._failsafe_event(v.agent_id, "failsafe_refused", "the vehicle refused a command: holding")
            else:
                slot.applied = c
            return
        slot.applied = None
        if decision.action is Action.HOLD:
            if prev is not Action.HOLD:
                log.info("%s: holding (%s)", v.agent_id, decision.reason)
                self._call(slot, "hold", v.hold)
                if prev is Action.VELOCITY and decision.reason in ("command expired", "no command yet"):
                    self._failsafe_event(v.agent_id, "failsafe_expired", f"holding ({decision.reason})")
            if decision.command is not None:  # a fresh "hold" command: zero velocity with its deadline, so that
                stay = VelocityCommand(0.0, 0.0, 0.0, None, decision.command.expires_s)  # the link's watchdog
                self._call(slot, "command", lambda: v.command(stay))  # does not land a vehicle held on purpose
        elif decision.action is Action.LAND and prev is not Action.LAND:
            log.warning("%s: landing (%s)", v.agent_id, decision.reason)
            self._call(slot, "land", v.land)
            if not decision.reason.startswith("operator:"):  # an operator's land has its own event
                code = "failsafe_land_command" if decision.reason == "land command" else "failsafe_land_after"
                self._failsafe_event(v.agent_id, code, f"landing ({decision.reason})")

    def tick(self, now_s: float | None = None) -> None:
        """Apply what every gate decides at ``now_s`` (default: the clock) and publish status when due."""
        prof = PROFILE.on
        if prof:
            t0 = perf_ns()
        with self._lock:
            now = self.clock() if now_s is None else now_s
            for slot in self._slots.values():
                if slot.flight_armed:
                    self._act(slot, now)
            due = [s for s in self._slots.values() if now - s.last_status_s >= self.status_period_s]
        self._flush_events()
        if prof:
            PROFILE.add("apply", perf_ns() - t0)
        for slot in due:
            try:
                st = slot.vehicle.status()
            except Exception as exc:  # noqa: BLE001
                self._note_error(slot, f"{slot.vehicle.agent_id}: status failed: {exc}")
                continue
            self._publish_status(slot, st, now)
        if self._pending:  # batching: what the vehicles pushed since the last flush, and the statuses
            self.flush_telemetry()

    def stall(self, seconds: float) -> None:
        """Test hook: block this host (its loop and its command handling) for ``seconds`` of wall time."""
        with self._lock:
            time.sleep(seconds)

    def run(self, rate_hz: float, stop: threading.Event) -> None:
        """Free-running loop on the wall clock: :meth:`tick` at ``rate_hz`` until ``stop``. Does not land:
        the caller ends with :meth:`shutdown` (so that it can report the landing)."""
        period = 1.0 / rate_hz
        next_t = time.monotonic()
        while not stop.is_set():
            try:
                self.tick()
            except Exception:
                log.exception("driver host tick failed")
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                next_t = time.monotonic()

    def final_states(self) -> dict[str, str]:
        """Per agent, ``landed``, ``holding`` or ``flying``, as the vehicle itself reports it."""
        out: dict[str, str] = {}
        for aid, slot in self._slots.items():
            try:
                st = slot.vehicle.status()
            except Exception:  # noqa: BLE001
                out[aid] = "unknown"
                continue
            if st.landed_state is LandedState.ON_GROUND:
                out[aid] = "landed"
            elif st.landed_state is LandedState.UNKNOWN:
                out[aid] = "unknown"
            else:
                out[aid] = "holding" if slot.last_action is not Action.VELOCITY else "flying"
        return out

    def shutdown(self, reason: str, timeout_s: float = 30.0, wait: bool = False) -> dict[str, str]:
        """Hold, then land every vehicle not on the ground, all at once (idempotent). With ``wait``, wait up to
        ``timeout_s`` for each to report it is on the ground. Returns :meth:`final_states`."""
        todo = list(self._slots)
        if wait:
            self.land_all(reason, timeout_s, ids=todo)
        else:
            for aid in todo:
                s = self._slots[aid]
                with self._lock:
                    if s.flight_armed and not s.gate.landed:
                        self._failsafe_event(aid, "failsafe_shutdown", f"holding, then landing ({reason})")
                    s.gate.request_land(reason)
                    s.last_action = Action.LAND
                self._flush_events()
                self._call(s, "hold", s.vehicle.hold)
                log.info("%s: landing (%s)", aid, reason)
                self._call(s, "land", s.vehicle.land)
        return self.final_states()

    def close(self) -> None:
        """Nothing to release here: the links own the sockets (close them with their ``close``)."""
