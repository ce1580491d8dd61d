"""The SITL world on the bus: one Zenoh session, the world, and the ``sitl://`` links of its vehicles.

The world's clock (its simulated time) is the host clock of the links it serves.

Lockstep (``run_lockstep``), per tick k:

1. the world tells its SITL links the tick is ready; they push odometry and ranges of tick k,
   which the DriverHost publishes;
2. the world publishes ground truth ``<prefix>/sim/truth`` and ``<prefix>/clock`` (tick k);
3. it waits (at most ``lockstep_timeout_s`` of wall time) for the service's
   ``<prefix>/service/tick_done`` of tick k, and the tick-k command of every agent it names; with
   several service shards (``service.shards``), for the ``tick_done`` of tick k of every team that
   has a vehicle here (each shard's names its ``teams``; one without ``teams`` answers for all);
4. the hosts apply the commands (expiry is checked against simulated time) and
   the world advances to k + 1, paced to ``speed`` times real time unless unpaced.

Real time (``run_realtime``): physics substeps on the wall clock (scaled by
``speed``), telemetry once per tick; commands act as they arrive (the host applies them
on arrival, the SITL link's watchdog checks their deadline before every substep), and the
host's own loop (:meth:`DriverHost.run`, run by whoever runs the stack) does the rest.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

from groundstation.bus import Bus, shard_token
from groundstation.config import Config
from groundstation.core.failsafe import Command
from groundstation.drivers.fleet import Fleet
from groundstation.sitl.build import build_world
from groundstation.sitl.world import SimWorld

log = logging.getLogger("groundstation.sitl")

TRUTH_PART_ENTRIES = 150
"""Targets plus agents per ``truth`` message at most (~75 bytes each: ~11 KiB of the 16 KiB limit); a larger
world's truth of a tick goes in parts (docs/protocol.md, ``truth``)."""
CLOCK_PART_AGENTS = 300
"""Agents (with their ranges) per ``clock`` message at most (~35 bytes each: ~10 KiB)."""


def truth_parts(truth: dict[str, Any]) -> list[dict[str, Any]]:
    """A tick's truth (``SimWorld.truth()``) as the ``truth`` messages that carry it: one when it fits, else parts
    with a share of the targets and agents each (``jumped`` in the first), ``parts`` in every one."""
    entries = [("targets", k, v) for k, v in truth["targets"].items()] + [
        ("agents", k, v) for k, v in truth["agents"].items()]
    if len(entries) <= TRUTH_PART_ENTRIES:
        return [truth]
    chunks = [entries[i:i + TRUTH_PART_ENTRIES] for i in range(0, len(entries), TRUTH_PART_ENTRIES)]
    out = []
    for n, chunk in enumerate(chunks):
        part: dict[str, Any] = {"tick": truth["tick"], "targets": {}, "agents": {},
                                "jumped": truth["jumped"] if n == 0 else [], "parts": len(chunks)}
        for field_, k, v in chunk:
            part[field_][k] = v
        out.append(part)
    return out


def clock_parts(agents: list[str], ranges: dict[str, list[str]]) -> list[dict[str, Any]]:
    """The ``agents`` and ``ranges`` of a tick's clock as the clock messages' shares (one when they fit)."""
    if len(agents) <= CLOCK_PART_AGENTS:
        return [{"agents": agents, "ranges": ranges}]
    chunks = [agents[i:i + CLOCK_PART_AGENTS] for i in range(0, len(agents), CLOCK_PART_AGENTS)]
    return [{"agents": c, "ranges": {a: ranges[a] for a in c if a in ranges}, "parts": len(chunks)} for c in chunks]


class SimRunner:
    """Runs a :class:`SimWorld` against the bus. Create, :meth:`start`, then run one of the loops.

    ``fleet``: the links and host serving the world's vehicles; by default the config's
    ``sitl://`` links on ``bus``, with the world's clock.
    """

    def __init__(self, cfg: Config, bus: Bus, world: SimWorld | None = None, fleet: Fleet | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.world = world or build_world(cfg)
        self.fleet = fleet or Fleet.from_config(cfg, bus, clock=lambda: self.world.t_s,
                                                resources={"sitl_world": self.world}, schemes={"sitl"})
        self.host = self.fleet.host
        n = cfg.service.shards
        self.host.max_services = max(self.host.max_services, n)  # each shard signs as its own session
        if n > 1:  # the team at place j of [[targets]] is shard j % n's (groundstation.config.owned_teams)
            self.host.shard_of = {a: j % n for j, t in enumerate(cfg.targets) for a in t.agents
                                  if a in self.host.agent_ids}
        self.wait_shards_s = 30.0
        """With ``service.shards`` > 1, how long :meth:`start` waits for every shard's token [s, wall]."""
        vehicles = set(self.world.vehicles)
        self._teams_here = frozenset(t.id for t in cfg.targets if vehicles & set(t.agents))
        """The teams with a vehicle in this world: a tick is answered once every one of them is."""
        self._done: dict[int, tuple[set[str], list[str], bool]] = {}
        """Per tick: (the teams answered, the agents commanded, whether a tick_done without ``teams`` came)."""
        self._parts_left: dict[int, dict[tuple[str, ...] | None, int]] = {}
        """Per tick, per sender (its ``teams``; None: all teams) of a ``tick_done`` in ``parts``: the parts still
        to come (the tick is not answered before they are: their agents' commands are to be waited for too)."""
        self._cond = threading.Condition()
        self._seq = 0
        self._truth_seq = 0
        self.stop_event = threading.Event()
        self.timeouts = 0
        self._ticks_run: int | None = None
        self.drive_host = True
        """Whether the world's loop runs the host's :meth:`DriverHost.tick` (off when the host runs its own loop)."""
        self.land_on_exit = True
        """Whether the loops end by landing every vehicle (``groundstation fly`` lands them itself, world running)."""
        self.on_tick: Callable[[int], None] | None = None
        # Instrumentation (benchmarks): called as on_published(tick, t) once a tick's telemetry, truth and clock
        # are published, with t = time.perf_counter() taken just before the tick's first odometry was published.
        self.on_published: Callable[[int, float], None] | None = None
        self.extra_truth: Callable[[], dict[str, dict[str, float]]] | None = None
        """Vehicles the world does not step (emulated ones, stepped by their emulators): agent id -> their true
        ``{"x", "y", "z"}`` [m, world], added to every tick's ``truth.agents``."""

    def start(self, takeoff: bool = True) -> None:
        """Presence, subscriptions; with ``takeoff`` also open the links, connect and take off (instant in SITL)."""
        keys = self.bus.keys
        self.wait_for_shards(self.wait_shards_s)
        self.bus.declare_token(keys.alive_sim())
        self.bus.subscribe(keys.tick_done(), self._on_tick_done)
        self.host.on_command = self._on_cmd_seen  # wakes the lockstep wait when a command lands
        self.host.start()
        if takeoff:
            fl = self.cfg.flight
            self.fleet.open(fl.connect_timeout_s)
            for phase, res in (("connect", self.host.connect_all(fl.connect_timeout_s)),
                               ("takeoff", self.host.takeoff_all(self.cfg.limits.altitude_m, fl.takeoff_timeout_s))):
                bad = [r for r in res.values() if not r.ok]
                if bad:
                    raise RuntimeError(f"SITL {phase} failed: " + "; ".join(f"{r.agent_id}: {r.detail}" for r in bad))

    def wait_for_shards(self, timeout_s: float) -> None:
        """With ``service.shards`` > 1: wait until every shard's token ``<p>/alive/shard/<i>`` is on the bus, so
        that no team's first ticks go unanswered; RuntimeError naming the missing ones after ``timeout_s``."""
        n = self.cfg.service.shards
        if n <= 1:
            return
        deadline = time.monotonic() + timeout_s
        missing = list(range(n))
        while missing:
            i = missing[0]
            if self.bus.wait_for_presence(shard_token(self.bus.keys, i), max(0.0, deadline - time.monotonic())):
                missing.pop(0)
            elif time.monotonic() >= deadline:
                raise RuntimeError(f"service shard(s) {', '.join(map(str, missing))} of {n} not on the bus after "
                                   f"{timeout_s:g} s (groundstation service --shard I/{n}, for each I)")
        log.info("all %d service shards are on the bus", n)

    def _on_tick_done(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        tick = int(msg["tick"])
        with self._cond:
            if tick < self.world.tick - 1:
                return  # late: that tick is over
            teams, agents, everyone = self._done.setdefault(tick, (set(), [], False))
            agents.extend(a for a in msg.get("agents", []) if a in self.world.vehicles)
            parts = int(msg.get("parts", 1))
            if parts > 1:  # (a large swarm's tick_done: its parts come one after the other)
                sender = tuple(msg["teams"]) if "teams" in msg else None
                left = self._parts_left.setdefault(tick, {})
                left[sender] = left.get(sender, parts) - 1
            if "teams" in msg:
                teams.update(msg["teams"])
            elif not everyone:
                self._done[tick] = (teams, agents, True)
            for old in [t for t in self._done if t < tick - 8]:  # (bounded: a few ticks are in flight at most)
                del self._done[old]
                self._parts_left.pop(old, None)
            self._cond.notify_all()

    def _on_cmd_seen(self, agent_id: str, cmd: Command) -> None:
        with self._cond:
            self._cond.notify_all()

    def _covered(self, tick: int) -> bool:
        """The tick_done messages of ``tick`` answer for every team with a vehicle here."""
        rec = self._done.get(tick)
        if rec is None or any(n > 0 for n in self._parts_left.get(tick, {}).values()):
            return False
        return rec[2] or self._teams_here <= rec[0]

    def _tick_answered(self, tick: int) -> bool:
        """The tick_done(tick) of every team arrived and so did the tick-``tick`` command of every agent they
        name (or a later tick is already answered for every team)."""
        if not self._covered(tick):
            return any(t > tick and self._covered(t) for t in self._done)
        return (all(self.host.last_command_tick(a) == tick for a in self._done[tick][1])
                or any(t > tick and self._covered(t) for t in self._done))

    def _publish_tick(self) -> None:
        w = self.world
        keys = self.bus.keys
        t_pub = time.perf_counter()
        w.notify_tick()  # the SITL links push this tick's odometry and ranges; the host publishes them
        ranges = self.host.take_published_ranges()
        truth = w.truth()
        if self.extra_truth is not None:
            truth["agents"] = {**truth["agents"], **self.extra_truth()}  # type: ignore[dict-item]
        for part in truth_parts(truth):  # (seq: per message on the key)
            self.bus.publish("truth", keys.truth(), {"v": 1, "t": w.t_s, "seq": self._truth_seq, **part})
            self._truth_seq += 1
        # The clock names what was published for this tick: Zenoh orders samples per
        # subscriber, not across subscribers, so the service waits for exactly these.
        for part in clock_parts(list(w.vehicles), ranges):
            self.bus.publish("clock", keys.clock(), {"v": 1, "t": w.t_s, "seq": self._seq, "tick": w.tick,
                                                      "dt_s": w.dt_s, **part})
            self._seq += 1
        if self.on_published is not None:
            self.on_published(w.tick, t_pub)

    def wait_service(self, tick: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._tick_answered(tick):
                left = deadline - time.monotonic()
                if left <= 0 or self.stop_event.is_set():
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    def run_lockstep(self, steps: int, speed: float = math.inf) -> None:
        """``steps`` ticks in lockstep; ``speed`` paces to that factor of real time (inf: as fast as possible)."""
        w = self.world
        timeout = self.cfg.service.lockstep_timeout_s
        t0 = time.monotonic()
        start_tick = w.tick
        waiting_logged = False
        try:
            while w.tick < start_tick + steps and not self.stop_event.is_set():
                k = w.tick
                self._publish_tick()
                if not self.wait_service(k, timeout):
                    self.timeouts += 1
                    if not waiting_logged and not self.stop_event.is_set():
                        log.warning("tick %d: no answer from the service within %.1f s; advancing "
                                    "(vehicles run out their last command, then hold)", k, timeout)
                        waiting_logged = True
                else:
                    waiting_logged = False
                self.host.tick(w.t_s)
                w.advance()
                if self.on_tick is not None:
                    self.on_tick(k)
                if math.isfinite(speed):
                    due = t0 + (w.tick - start_tick) * w.dt_s / speed
                    delay = due - time.monotonic()
                    if delay > 0:
                        self.stop_event.wait(delay)
            if not self.stop_event.is_set():
                self._publish_tick()  # the final state, so that observers see tick `steps`
        finally:
            if self.land_on_exit:
                self.land_silently("simulation ended")

    @property
    def ticks_run(self) -> int:
        """The world's tick when its loop ended (the silent landing after it does not count)."""
        return self._ticks_run if self._ticks_run is not None else self.world.tick

    def land_silently(self, reason: str, max_sim_s: float = 60.0) -> dict[str, str]:
        """Hold and land every vehicle and advance the world (unpaced, publishing nothing) until all are down
        (at most ``max_sim_s`` of simulated time). The descent is in :meth:`SimWorld.landing_report`."""
        if self._ticks_run is None:
            self._ticks_run = self.world.tick
        self.host.shutdown(reason)
        w = self.world
        for _ in range(int(max_sim_s / w.dt_s)):
            if not any(v.flying for v in w.vehicles.values()):
                break
            w.advance()
        return self.host.final_states()

    def run_realtime(self, steps: int, speed: float = 1.0) -> None:
        """``steps`` ticks against the wall clock scaled by ``speed``; commands act as they arrive."""
        w = self.world
        sub_wall_s = w.dt_s / w.substeps / speed
        start_tick = w.tick
        # (the launcher's Stack keeps what exists by now out of the garbage collector's full passes: launcher.py,
        # _freeze_heap; at 1000 agents each pass over it took ~15 ms, every few ticks, in the middle of a publish)
        t0 = time.monotonic()
        n = 0
        try:
            self._publish_tick()
            while w.tick < start_tick + steps and not self.stop_event.is_set():
                completed = w.substep()
                n += 1
                if completed:
                    if self.on_tick is not None:
                        self.on_tick(w.tick - 1)
                    self._publish_tick()
                    if self.drive_host:
                        self.host.tick(w.t_s)
                delay = t0 + n * sub_wall_s - time.monotonic()
                if delay > 0:
                    self.stop_event.wait(delay)
                elif delay < -1.0:  # fell behind (a stalled machine): do not race to catch up
                    t0, n = time.monotonic(), 0
        finally:
            if self.land_on_exit:
                self.land_silently("simulation ended")  # the world steps on until every vehicle is down

    def close(self) -> None:
        self.fleet.close()
