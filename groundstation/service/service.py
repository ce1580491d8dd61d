"""The central service: presence, teams, one TPE per target, the DASC per agent, the safety filter.

It never touches a vehicle link: it reads ``odom``/``range``/``status`` from the
bus and publishes ``cmd`` per agent and ``estimate`` per target.

Teams: the config's ``[[targets]]`` list each team in formation order. With
``service.accept_new_agents`` (or its id in ``service.admit_agents``) an agent that is not
in the config joins, at run time, the team of the target it ranges to (or names in its
status ``target``), once it has sent odometry; at most ``service.max_unknown_agents`` such
agents are tracked (:mod:`groundstation.core.admission`). An agent whose liveliness token
disappears, or that stays silent for ``service.drop_after_s``, leaves its formation, which
re-spaces itself; with ``service.on_agent_lost = "hold"`` the rest of that team holds position
instead (event ``failsafe_agent_lost``) until an operator's ``control`` ``resume`` or ``start``
on ``<prefix>/control/request`` (signed when the service's bus has a key; answered on
``<prefix>/control/ack``, ``source = "service"``) or until the agent flies in the team again
(``failsafe_agent_lost_resume``).

Inputs that are valid but wrong (:mod:`groundstation.core.plausibility`): every ``odom`` and
``range`` is checked against the agent's learnt clock offset (real time: the service's clock;
lockstep: the latest ``clock``, and its tick), odometry against the distance the agent can fly
since its last accepted sample, ranges against ``[min_range_m, max_range_m]``. A rejected sample
never reaches the pose history, the estimator or the controller; it is counted
(:attr:`Service.rejected_by_reason`, and the bus's ``rejected_by_reason``), logged once per
(key, reason) and reported by an event once per (agent, reason). An agent whose odometry is
rejected goes stale and is held like any stale agent (docs/safety.md).

Virtual targets (``[[targets]] virtual = true``): the service runs the target's motion
itself (:class:`groundstation.core.virtual_target.VirtualTarget`), and at every step gives
each active member with new odometry its range from that odometry (position and time of
the sample), uses it in the estimator exactly as a sensor range, and publishes it on
``<prefix>/agent/<id>/vrange/<target>``; it publishes the target's true position on
``<prefix>/target/<target>/truth``. Sensor ranges to a virtual target are rejected
(``virtual_target``). The model's tick is the clock's in lockstep and, in real time,
``floor((t - t0) / dt_s)`` of the service's clock from the start of the loop; an odometry
sample's time (the agent's clock) is put on the service's clock with the smallest
``receipt - t`` seen from that agent (its clock offset plus the least latency).

Modes: ``lockstep`` answers each ``clock`` tick k with the commands of tick k
and then ``tick_done``; ``realtime`` runs a fixed-rate loop on the freshest data
(odometry and ranges older than ``service.stale_after_s`` are not used, and an
agent whose odometry is stale is told to hold).

Every exit path of :meth:`Service.run` ends in :meth:`Service.shutdown`, which
commands every known agent to hold and then to land.

Shards (``service.shards`` > 1, docs/scaling.md): this service owns only the teams
:func:`groundstation.config.owned_teams` gives it. The configured agents and the targets of the
other teams are another shard's: their messages and tokens are ignored here (not rejected, not
counted, not admitted as outside agents), and in lockstep its ``tick_done`` names its ``teams``. A shard
that admits no outside agents (``accept_new_agents`` off, no ``admit_agents``) subscribes to its own agents'
keys only, so the router does not forward it the others' telemetry (nor strangers': no shard counts those).

Events (an agent appeared, joined or left; a virtual target jumped; the estimator detected a
jump; the estimate became ambiguous or poorly observed, or the target was re-acquired; the
failsafe actions the service takes: hold on stale odometry, resume, hold and land at the end;
a lockstep timeout) are logged at INFO, kept in :attr:`Service.events`, passed to
:attr:`Service.on_event` and published on ``<prefix>/event`` (kind ``event``, ``source =
"service"``, with a ``code`` of :data:`groundstation.wire.protocol.EVENT_CODES`) at the end of
the step, or within 50 ms while the service waits for a clock.
"""

from __future__ import annotations

import inspect
import logging
import math
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from groundstation.bus import Bus, shard_token
from groundstation.config import Config, TargetConfig, owned_teams
from groundstation.core import admission
from groundstation.core.batch_control import batch_team_commands
from groundstation.core.batch_control import supports as batch_control_supports
from groundstation.core.batch_window import BatchPaperTpe, BatchTeamView, BatchWindowEstimator
from groundstation.core.encircle import BoostState, team_commands
from groundstation.core.estimator import Estimate, EstimateHealth
from groundstation.core.estimators import AnyEstimator
from groundstation.core.estimators import make_estimator as core_make_estimator
from groundstation.core.plausibility import POSITION_REANCHORED, AgentGate, PlausibilityLimits, Verdict
from groundstation.core.search import SearchState, search_yaw, sighting
from groundstation.core.timealign import PoseHistory
from groundstation.core.virtual_target import VirtualTarget
from groundstation.profiling import PROFILE, perf_ns
from groundstation.service.inbox import Inbox
from groundstation.wire.auth import ReplayGuard
from groundstation.wire.protocol import ProtocolError

log = logging.getLogger("groundstation.service.service")

REASON_EVENT: dict[str, str] = {
    "time_ahead": "implausible_time", "time_behind": "implausible_time",
    "tick_ahead": "implausible_time", "tick_behind": "implausible_time",
    "teleport": "implausible_position",
    "range_too_small": "implausible_range", "range_too_large": "implausible_range",
    "range_inconsistent": "implausible_range",
    "unknown_agent": "agent_refused", "too_many_agents": "agent_refused",
}
"""The event code published the first time an agent's input is rejected for a reason."""

OBSERVER_KINDS = frozenset({"estimate", "target_truth", "vrange"})
"""What a step publishes for observers: in one ``estimate_batch`` with ``zenoh.batch``."""
OBSERVER_BATCH_ITEMS = 1024
"""Items per ``estimate_batch`` at most (an estimate is ~300 bytes: ~0.3 MiB, under the 1 MiB of a batch)."""

MAX_REFUSED_REPORTED = 16
"""Refused outside agents reported by id (an event, a log line); further ones are only counted."""

BATCH_MIN_TEAMS: dict[str, int] = {"window": 2, "paper": 16}
"""From how many teams a service updates their estimators in one call (:mod:`groundstation.core.batch_window`)
by default. Window: the compiled kernel's loop over teams costs ~20 us a call plus ~2 us a team, a team's own
update ~15 us, so the batch pays from 2 teams (``python -m groundstation.app.bench_window_kernel``); the two
paths run the same compiled update, so the results are the same to the last bit. Paper (numpy): ~0.3 ms a
call against ~0.03 ms a team, from about 12 teams (``docs/benchmarks.md``, Estimators batched)."""

BATCH_MIN_TEAMS_CONTROL = 2
"""From how many teams of one size a step computes their commands in one call
(:func:`groundstation.core.batch_control.batch_team_commands`) when the controller and limits allow it (not
predictive, no acceleration limit, no polygon geofence, the agents on the central limits). Both that and
``team_commands`` run the compiled kernel of :mod:`groundstation.core.control_kernel`, so the results are the
same to the last bit; a batch call costs ~5 us for one team and ~0.2 ms for 500, ``team_commands`` ~8.5 us a
team (``python -m groundstation.app.bench_control_kernel``): the batch pays from 2 teams."""


@dataclass
class AgentTrack:
    """What the service knows of one agent. Times are the service's clock [s]."""

    id: str
    configured: bool
    team: str | None = None
    odom: dict[str, Any] | None = None
    odom_rx_s: float = -math.inf
    ranges: dict[str, tuple[dict[str, Any], float]] = field(default_factory=dict)
    used_range_seq: dict[str, int] = field(default_factory=dict)
    status: dict[str, Any] | None = None
    history: PoseHistory = field(default_factory=PoseHistory)
    alive: bool = False
    last_seen_s: float = -math.inf
    ever_seen: bool = False
    vrange_odom: dict[str, tuple[int, float]] = field(default_factory=dict)
    """Per virtual target, the (seq, t) of the odometry its last virtual range was computed from."""
    gate: AgentGate = field(default_factory=lambda: AgentGate(PlausibilityLimits()))
    """The plausibility checks of its odometry and ranges (times, positions, ranges)."""
    has_odometry: bool = False
    """It has sent odometry the gate accepted (an outside agent joins a team only then)."""
    wants: str | None = None
    """The team an outside agent asked for (its first range's target or ``status.target``)."""
    rx_odom_ticks: deque[int | None] = field(default_factory=lambda: deque(maxlen=16))
    """The ``tick`` of the latest odometry samples received, accepted or not, unless their tick
    itself was implausible (the lockstep barrier: a rejected sample must not keep it waiting)."""
    rx_range_ticks: dict[str, deque[int | None]] = field(default_factory=dict)
    """Per target, the same for ranges."""

    @property
    def clock_offset_s(self) -> float | None:
        """Smallest (receipt time - odometry ``t``) accepted: puts the agent's clock on the service's [s]."""
        return self.gate.offset_s


@dataclass
class Team:
    """A target and the agents encircling it, in formation order."""

    target: TargetConfig
    members: list[str]
    estimator: AnyEstimator | BatchTeamView
    estimate: Estimate | None = None
    k: int = 0
    boost: BoostState = field(default_factory=BoostState)
    estimate_agents: list[str] = field(default_factory=list)
    virtual: VirtualTarget | None = None
    """The service's own model of the target when it is virtual (``[[targets]] virtual``)."""
    announced_jump: int | None = None
    """The latest virtual-target jump tick published as an event."""
    jumps_detected: int = 0
    """The estimator's count of detected jumps at the last step."""
    jump_event_k: int | None = None
    """The controller tick of the latest ``jump_detected`` event."""
    ranged_s: float | None = None
    """The service time of the latest step with at least two usable ranges (None: none yet)."""
    ranges_lost: bool = False
    """True while the team holds position for want of ranges (``service.ranges_lost_hold_s``)."""
    lost_hold: set[str] = field(default_factory=set)
    """``service.on_agent_lost = "hold"``: the agents whose loss holds the team (until an operator
    resumes or they fly in it again); empty: the team flies."""
    search: dict[str, SearchState] = field(default_factory=dict)
    """While it holds for want of ranges (``service.search_yaw_rate_rad_s``): each agent's search."""

    batch_row: int | None = None
    """The team's row in the service's batched estimator (its ``estimator`` is then a
    :class:`~groundstation.core.batch_window.BatchTeamView` of that row); None: updated on its own."""

    @cached_property
    def takes_range_times(self) -> bool:
        """The estimator takes each range's measurement time (``range_t_s``: the window and track
        estimators; the paper's TPE has no notion of time)."""
        if isinstance(self.estimator, BatchTeamView):
            return self.estimator.takes_range_times
        return "range_t_s" in inspect.signature(self.estimator.update).parameters


@dataclass
class _TeamStep:
    """One team's part of a step, between its gathering (active agents, ranges) and its commands."""

    team: Team
    active: list[AgentTrack]
    pos: list[list[float]]
    """(n, 2) the active agents' latest positions [m, world xy]."""
    out: list[tuple[str, str, dict[str, Any]]]
    """The team's messages of the step (appended to in order)."""
    label: int
    tick_field: dict[str, int]
    pos_at_range: list[Any] | None = None
    """(n, 2) each agent where it was when its range was taken [m] (a batched update's input)."""
    rng: list[float] | None = None
    """(n,) ranges [m], NaN: none."""
    sigma_m: float = 0.0
    range_t_s: list[float] | None = None
    """(n,) each range's measurement time [s, service clock], or None (all at the step's time)."""
    batched: bool = False
    """Its estimator update is due and goes in the step's one batched call."""


TICK_DONE_PART_AGENTS = 1000
"""Agents per ``tick_done`` message at most (the id lists' limit is 1024)."""
TICK_DONE_PART_BYTES = 12 * 1024
"""Bytes of agent ids (with their quotes and commas) per ``tick_done`` message at most (a message's limit: 16 KiB)."""


def tick_done_parts(tick: int, commanded: list[str], teams: tuple[str, ...] | None) -> list[dict[str, Any]]:
    """The ``tick_done`` fields of lockstep tick ``tick`` (without ``v``, ``t``, ``seq``): ``agents`` = the agents
    commanded, in as many messages as :data:`TICK_DONE_PART_AGENTS` and :data:`TICK_DONE_PART_BYTES` need (each
    then with ``parts``, the count, and the same ``teams``: a shard's own, None: every team); one message, as
    before, for a swarm that fits."""
    chunks: list[list[str]] = [[]]
    size = 0
    for a in commanded:
        n = len(a.encode("utf-8")) + 3
        if chunks[-1] and (len(chunks[-1]) >= TICK_DONE_PART_AGENTS or size + n > TICK_DONE_PART_BYTES):
            chunks.append([])
            size = 0
        chunks[-1].append(a)
        size += n
    extra: dict[str, Any] = {} if teams is None else {"teams": list(teams)}  # a shard answers for its own teams
    if len(chunks) > 1:
        extra["parts"] = len(chunks)
    return [{"tick": tick, "agents": c, **extra} for c in chunks]


def make_estimator(cfg: Config, target: TargetConfig) -> AnyEstimator:
    """The estimator ``estimator.kind`` names, for one target."""
    e = cfg.estimator
    return core_make_estimator(e.kind, e, e.window, target.initial_estimate_m)


class Service:
    """The TPE/DASC service on one bus session. ``clock()`` is in seconds.

    batch: True: update the teams' estimators in one vectorized call per step (the ``window`` and
    ``paper`` estimators; :mod:`groundstation.core.batch_window`) and compute their commands in one
    (:mod:`groundstation.core.batch_control`, where the controller and limits allow it); False: team by
    team; None (the default): batched from :data:`BATCH_MIN_TEAMS` / :data:`BATCH_MIN_TEAMS_CONTROL`
    teams on, where that is the faster. The results are the same either way, to the last bit.
    """

    def __init__(self, cfg: Config, bus: Bus, clock: Callable[[], float] = time.monotonic,
                 batch: bool | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.clock = clock
        self._lock = threading.Lock()
        sc = cfg.service
        self.plausibility = PlausibilityLimits(
            max_lead_s=sc.max_clock_lead_s, max_lag_s=sc.max_clock_lag_s, reanchor_after_s=sc.reanchor_after_s,
            max_speed_mps=cfg.limits.max_horizontal_speed_mps, jump_margin_m=sc.jump_margin_m,
            min_range_m=sc.min_range_m, max_range_m=sc.max_range_m)
        self.admission = admission.AdmissionPolicy(
            frozenset(a.id for a in cfg.agents), sc.accept_new_agents, frozenset(sc.admit_agents),
            sc.max_unknown_agents)
        mine = owned_teams(cfg)
        owned = set(mine)
        self.owned_teams: tuple[str, ...] | None = mine if sc.shards > 1 else None
        """The target ids of the teams this shard owns (None: one service owns all)."""
        self._foreign_targets = frozenset(t.id for t in cfg.targets if t.id not in owned)
        self._foreign_agents = frozenset(a for t in cfg.targets if t.id not in owned for a in t.agents)
        """Another shard's targets and configured agents: ignored here."""
        self._had_outside = False
        """An outside (not configured) agent has been tracked: only then do teams check ranges against their
        estimate."""
        self.agents: dict[str, AgentTrack] = {a.id: self._new_track(a.id, True) for a in cfg.agents
                                              if a.id not in self._foreign_agents}
        self.rejected_by_reason: Counter[str] = Counter()
        """Valid inputs the service rejected (plausibility, admission), by reason."""
        self.rejected_by_agent: dict[str, Counter[str]] = {}
        """The same per tracked agent (forgotten agents' counts stay in :attr:`rejected_by_reason`)."""
        self._reported: set[tuple[str, str]] = set()
        self._refused_ids: set[str] = set()
        self._clock_ref: tuple[float, int] | None = None
        """(t, tick) of the latest lockstep ``clock`` received: the reference of the time checks."""
        self.teams: dict[str, Team] = {}
        self._limits = {a.id: cfg.limits_for(a.id) for a in cfg.agents}
        """Per configured agent, the central limits tightened by its own (others: the central ones)."""
        self._own_limits = frozenset(a for a, lim in self._limits.items() if lim != cfg.limits)
        """The configured agents whose limits are not the central ones (their teams' commands: team by team)."""
        for i, t in enumerate(cfg.targets):  # (i: the target's place in the config, which seeds a virtual one)
            if t.id not in owned:
                continue
            self.teams[t.id] = Team(t, list(t.agents), make_estimator(cfg, t), virtual=VirtualTarget(
                t.motion, cfg.dt_s, cfg.sim.seed, i, cfg.sim.range_noise_m, cfg.sim.dropout_probability)
                if t.virtual else None)
            for aid in t.agents:
                self.agents[aid].team = t.id
        self._batch_mode = batch
        self._sid = f"shard-{sc.shard}" if sc.shards > 1 else "service"
        """The id of this service's output batches (``<p>/batch/<sid>/estimate``)."""
        self._batch: BatchWindowEstimator | BatchPaperTpe | None = self._make_batch(batch)
        """Every team's estimator state as one batch (None: each team has its own estimator)."""
        self._clock_q: queue.Queue[dict[str, Any]] = queue.Queue()
        self._odom_cond = threading.Condition(self._lock)
        self._inbox = Inbox(self.clock)
        """Telemetry waiting for the real-time loop's thread (:mod:`groundstation.service.inbox`), while it runs."""
        self._inbox_on = False
        self._rx = threading.local()
        """``t``: the arrival time [s] of the inbox item the loop's thread is applying (else unset)."""
        self._odom_since_step: set[str] = set()
        self._round_ids: frozenset[str] | None = None
        """The agents a real-time round waits for (:meth:`_round_state`), None: to be worked out again (an agent
        came or went, joined or left a team, sent its first odometry)."""
        self._round_have = 0
        """How many of :attr:`_round_ids` are in :attr:`_odom_since_step`."""
        self._seq: dict[str, int] = {}
        self._cmd_host: dict[str, str] = {}
        """Agent -> the driver host whose telemetry batch brought its latest odometry: its commands go in that
        host's command batch (docs/protocol.md, Batches); an agent not here gets them one at a time."""
        self._last_velocity: dict[str, tuple[float, float, float]] = {}
        """Each agent's last commanded velocity [m/s, world], for ``limits.max_accel_mps2``."""
        self.stop_event = threading.Event()
        self.ticks_done = 0
        self.events: list[str] = []
        self.on_event: Callable[[dict[str, Any]], None] | None = None
        """Called with every event message (before it is published), from whichever thread raised it."""
        self._outbox: list[dict[str, Any]] = []
        self._ev_lock = threading.Lock()
        self._holding: set[str] = set()
        """Agents the service holds for stale odometry (a failsafe_hold event raised)."""
        self._shut = False
        self._t0: float | None = None  # real time: the service-clock instant of virtual tick 0
        self._control_replay = ReplayGuard()

    def _make_batch(self, wanted: bool | None) -> BatchWindowEstimator | BatchPaperTpe | None:
        """The batched estimator of every team (rows in team order), each team's ``estimator`` a view of its
        row; None when not wanted or the estimator has no batch form (``track``)."""
        e = self.cfg.estimator
        if wanted is False or e.kind not in BATCH_MIN_TEAMS or not self.teams:
            return None
        if wanted is None and len(self.teams) < BATCH_MIN_TEAMS[e.kind]:
            return None
        s0 = np.array([t.target.initial_estimate_m for t in self.teams.values()], dtype=float).reshape(-1, 2)
        n_agents = max(2, *(len(t.members) for t in self.teams.values()))
        batch: BatchWindowEstimator | BatchPaperTpe = (BatchWindowEstimator(e.window, s0, n_agents, tpe=e)
                                                       if e.kind == "window" else BatchPaperTpe(e, s0, n_agents))
        for row, team in enumerate(self.teams.values()):
            team.estimator = BatchTeamView(batch, row)
            team.batch_row = row
        return batch

    def _batch_update(self, steps: list[_TeamStep], now: float) -> None:
        """The estimator updates of ``steps`` (teams of the batch, each due) in one call; as each team's own
        update with the same arguments (its active agents' positions at their ranges, ranges, the step's
        time, the largest range sigma, the range times when its estimator takes them)."""
        batch = self._batch
        assert batch is not None
        batch.widen(max(len(p.active) for p in steps))  # (a team an outside agent joined)
        a_n = batch.n_agents
        k_n = len(steps)
        # each team's lists padded with NaN to the batch's width, then one array each (one conversion, not
        # one slice assignment a team)
        nan, no_pos = math.nan, [math.nan, math.nan]
        pos = np.array([p.pos_at_range + [no_pos] * (a_n - len(p.active)) for p in steps],  # type: ignore[operator]
                       dtype=float).reshape(k_n, a_n, 2)
        rng = np.array([p.rng + [nan] * (a_n - len(p.active)) for p in steps],  # type: ignore[operator]
                       dtype=float).reshape(k_n, a_n)
        rt = (np.array([(p.range_t_s if p.range_t_s is not None else [nan] * len(p.active))
                        + [nan] * (a_n - len(p.active)) for p in steps], dtype=float).reshape(k_n, a_n)
              if any(p.range_t_s is not None for p in steps) else None)  # (NaN: at the step's time)
        rows = [p.team.batch_row for p in steps]
        sigma = np.array([p.sigma_m for p in steps])
        if isinstance(batch, BatchWindowEstimator):
            res = batch.update(rows, pos, rng, now, sigma, range_t_s=rt)
        else:
            res = batch.update(rows, pos, rng, now, sigma)
        for p, est in zip(steps, res.estimates(), strict=True):
            p.team.estimate = est
            p.team.estimate_agents = [p.active[j].id for j in est.agents_used]

    def _batch_commands(self, plans: list[_TeamStep], k: int, step_s: float
                        ) -> dict[int, tuple[list[tuple[float, float, float]], list[float], bool | None]]:
        """The commands of the teams that can be batched (:func:`batch_team_commands`), by ``id`` of their
        step: (velocities [m/s, world], yaws [rad], boost change), as ``team_commands`` gives them; the
        teams of a size with fewer than :data:`BATCH_MIN_TEAMS_CONTROL` of them, or with an agent on its own
        limits, are not in it (team by team)."""
        cfg = self.cfg
        least = 1 if self._batch_mode else BATCH_MIN_TEAMS_CONTROL
        if (self._batch_mode is False or len(plans) < least
                or not batch_control_supports(cfg.controller, cfg.limits, step_s)):
            return {}
        groups: dict[int, list[_TeamStep]] = {}
        own = self._own_limits
        for p in plans:
            if not own or not any(tr.id in own for tr in p.active):
                groups.setdefault(len(p.active), []).append(p)
        got: dict[int, tuple[list[tuple[float, float, float]], list[float], bool | None]] = {}
        for n, group in groups.items():
            if len(group) < least:
                continue
            ests = [p.team.estimate for p in group]
            res = batch_team_commands(
                k, np.array([p.pos for p in group]).reshape(len(group), n, 2),
                np.array([[float(tr.odom["z"]) for tr in p.active] for p in group]).reshape(len(group), n),  # type: ignore[index]
                np.array([e.position_m for e in ests]), [e.health for e in ests],  # type: ignore[union-attr]
                [p.team.boost for p in group], cfg.controller, cfg.limits, step_s)
            vel = res.velocity_mps.tolist()
            yaw = res.yaw_rad.tolist()
            for j, p in enumerate(group):
                got[id(p)] = (vel[j], yaw[j], res.boost_changed[j])  # type: ignore[misc]
        return got

    def _new_track(self, agent_id: str, configured: bool) -> AgentTrack:
        if not configured:
            self._had_outside = True
        return AgentTrack(agent_id, configured=configured, gate=AgentGate(self.plausibility))

    def input_report(self) -> dict[str, Any]:
        """The valid-but-wrong inputs rejected so far: ``{"by_reason": {...}, "by_agent": {id: {...}}}``."""
        with self._lock:
            return {"by_reason": dict(self.rejected_by_reason),
                    "by_agent": {a: dict(c) for a, c in self.rejected_by_agent.items()}}

    # ------------------------------------------------------------------ setup
    def start(self) -> None:
        keys = self.bus.keys
        self.bus.declare_token(keys.alive_service())
        telemetry = frozenset({"odom", "range", "status"})
        sc = self.cfg.service
        if self.owned_teams is not None and not sc.accept_new_agents and not sc.admit_agents:
            # a shard that admits no outside agent: only its own agents' keys, so that the router forwards it
            # only their samples (not every agent's, decoded here to be ignored)
            for aid in self.agents:
                self.bus.subscribe(f"{keys.prefix}/agent/{aid}/**", self._on_agent_msg, kinds=telemetry,
                                   executor=self._receive)
        else:
            self.bus.subscribe(keys.all_agents(), self._on_agent_msg, kinds=telemetry, executor=self._receive)
        self.bus.subscribe(keys.all_batch_telemetry(), self._on_agent_msg, kinds=frozenset({"odom", "range", "status"}),
                           batch_handler=self._on_agent_batch, executor=self._receive)
        self.bus.watch_presence(keys.all_alive_agents(), self._on_presence)
        if self.cfg.service.mode == "lockstep":
            self.bus.subscribe(keys.clock(), self._on_clock)
        if self.cfg.service.on_agent_lost == "hold":  # an operator's resume releases a team held for a lost agent
            self.bus.subscribe(keys.control(), self._on_control,
                               require_signed=getattr(self.bus, "verifier", None) is not None)
        if self.cfg.service.shards > 1:  # its own token too, once it listens: the world waits for it before tick 0,
            self.bus.declare_token(shard_token(keys, self.cfg.service.shard))  # the hosts hold its agents without it

    def _event(self, text: str, code: str, level: str = "info", agent: str | None = None,
               target: str | None = None, tick: int | None = None) -> None:
        """Log an event, keep it, hand it to :attr:`on_event` and queue it for ``<prefix>/event``."""
        log.info("%s", text)
        msg: dict[str, Any] = {"v": 1, "t": self.clock(), "level": level, "source": "service", "text": text[:512],
                               "code": code}
        for name, value in (("agent", agent), ("target", target), ("tick", tick)):
            if value is not None:
                msg[name] = value
        with self._ev_lock:
            self.events.append(text)
            del self.events[:-100]
            self._outbox.append(msg)
        if self.on_event is not None:
            try:
                self.on_event(msg)
            except Exception:
                log.exception("the on_event callback failed")

    def flush_events(self) -> None:
        """Publish the queued events on ``<prefix>/event``. Never call it holding the service's lock."""
        with self._ev_lock:
            out, self._outbox = self._outbox, []
        for msg in out:
            key = self.bus.keys.event()
            try:
                self.bus.publish("event", key, {**msg, "seq": self._seq_for(key)})
            except Exception:
                log.exception("could not publish an event")

    # ------------------------------------------------------------------ bus callbacks
    def _reject(self, tr: AgentTrack, key: str, v: Verdict, what: str, target: str | None = None,
                tick: int | None = None) -> None:
        """A valid input that cannot be true: counted (here and as the bus's ``rejected_by_reason``),
        logged by the bus once per (key, reason), and an event the first time per (agent, reason)."""
        reason = v.reason or "implausible"
        self.bus.reject(key, reason, f"{what} from agent {tr.id!r}: {v.detail}")
        self.rejected_by_reason[reason] += 1
        self.rejected_by_agent.setdefault(tr.id, Counter())[reason] += 1
        tag = (tr.id, reason)
        if tag not in self._reported:
            self._reported.add(tag)
            self._event(f"agent {tr.id!r}: {what} rejected ({reason}): {v.detail}; further ones are counted",
                        REASON_EVENT.get(reason, "input_rejected"), level="warning", agent=tr.id, target=target,
                        tick=tick)

    def _refuse(self, agent_id: str, key: str, reason: str, detail: str) -> None:
        """An outside agent not admitted: counted; reported (event, log line) for the first
        :data:`MAX_REFUSED_REPORTED` ids, then once more, then only counted."""
        self.rejected_by_reason[reason] += 1
        new = agent_id not in self._refused_ids
        if new and len(self._refused_ids) < MAX_REFUSED_REPORTED:
            self._refused_ids.add(agent_id)
            self.bus.reject(key, reason, detail)
            self._event(f"agent {agent_id!r} refused ({reason}): {detail}", "agent_refused", level="warning",
                        agent=agent_id)
            return
        if agent_id in self._refused_ids:
            self.bus.reject(key, reason, detail)  # (logged once per key and reason by the bus)
            return
        # beyond the reported ids: one key for all of them, so the bus logs the first only
        self.bus.reject(f"{self.bus.keys.prefix}/agent/*", reason,
                        f"{detail} (and further outside agents like it: counted, not reported)")
        if len(self._refused_ids) == MAX_REFUSED_REPORTED:
            self._refused_ids.add("*")
            self._event(f"more than {MAX_REFUSED_REPORTED} outside agents refused: further ones are counted "
                        f"(rejected_by_reason {reason!r}), not reported", "agent_refused", level="warning")

    def _unknown_seen(self) -> dict[str, admission.Seen]:
        return {a: admission.Seen(tr.has_odometry, tr.alive, tr.last_seen_s, tr.team is not None)
                for a, tr in self.agents.items() if not tr.configured}

    def _track(self, agent_id: str, key: str, kind: str) -> AgentTrack | None:
        tr = self.agents.get(agent_id)
        if tr is None:
            d = admission.decide(self.admission, agent_id, kind == "odom", self._unknown_seen())
            if not d.admit:
                why = ("which is not in the config (service.accept_new_agents is false)" if d.reason == "unknown_agent"
                       else f"while {self.admission.max_unknown} outside agents are tracked "
                            "(service.max_unknown_agents)")
                self._refuse(agent_id, key, d.reason or "unknown_agent", f"{kind} from agent {agent_id!r}, {why}")
                return None
            if d.evict is not None:
                self._forget(d.evict, f"to make room for {agent_id!r}, which sends odometry")
            tr = self._new_track(agent_id, configured=False)
            self.agents[agent_id] = tr
            self._event(f"agent {agent_id!r} appeared on the bus", "agent_appeared", agent=agent_id)
        return tr

    def _forget(self, agent_id: str, why: str) -> None:
        """Stop tracking an outside agent that is in no team (it sent no odometry, or it left)."""
        tr = self.agents.pop(agent_id, None)
        if tr is None:
            return
        self.rejected_by_agent.pop(agent_id, None)
        self._reported = {t for t in self._reported if t[0] != agent_id}
        self._odom_since_step.discard(agent_id)
        self._round_ids = None
        log.info("agent %r forgotten (%s)", agent_id, why)

    def _forget_idle(self, now: float) -> None:
        """Forget the outside agents without odometry, without a token and silent for ``drop_after_s``."""
        for a in admission.to_forget(self._unknown_seen(), now, self.cfg.service.drop_after_s):
            self._forget(a, f"no odometry, silent for more than {self.cfg.service.drop_after_s} s")

    def _maybe_join(self, tr: AgentTrack) -> None:
        """An outside agent joins the team it asked for once it has sent odometry."""
        if tr.team is None and tr.has_odometry and tr.wants in self.teams:
            self._join(tr, tr.wants)  # type: ignore[arg-type]

    def _receive(self, work: Callable[[], None], nbytes: int) -> None:
        """A telemetry sample's work (decoding, handling; ``nbytes`` its payload), from Zenoh's thread: to the
        inbox while the real-time loop runs (its thread applies it between steps), else done at once, here."""
        if self._inbox_on:
            self._inbox.put(work, nbytes)
        else:
            work()

    def _apply_inbox(self) -> None:
        """Apply the telemetry queued in the inbox, oldest first, each at its arrival time (the loop's thread)."""
        for t_rx, work in self._inbox.take():
            self._rx.t = t_rx
            try:
                work()
            except Exception:  # the bus catches its handlers' errors: this is the bus's own
                log.exception("a queued telemetry sample failed")
            finally:
                self._rx.t = None

    def _rx_time(self) -> float:
        """When the sample being handled arrived [s, the service's clock]: its inbox stamp, else now."""
        t = getattr(self._rx, "t", None)
        return self.clock() if t is None else t

    def _reference(self) -> tuple[float | None, int | None, float | None]:
        """(receiver time [s], clock tick, tick length [s]) the time checks compare a sample with:
        the service's clock in real time (the sample's arrival); the latest lockstep clock (None before the
        first)."""
        if self.cfg.service.mode != "lockstep":
            return self._rx_time(), None, None
        ref = self._clock_ref
        return (ref[0], ref[1], self.cfg.dt_s) if ref is not None else (None, None, self.cfg.dt_s)

    def _on_agent_msg(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        """One telemetry message (odometry, a range, a status) of an agent, on its own key."""
        now = self._rx_time()
        with self._lock:
            self._take_agent_msg(kind, ids, msg, now)
            self._odom_cond.notify_all()

    def _on_agent_batch(self, items: list[tuple[str, dict[str, str], dict[str, Any]]]) -> None:
        """A telemetry batch's valid items, in its order: each as :meth:`_on_agent_msg` takes it alone, under one
        taking of the lock and with one wake-up of the loop (not one per item: 2000 at 1000 agents), all at the
        batch's receipt time."""
        now = self._rx_time()
        with self._lock:
            for kind, ids, msg in items:
                try:
                    self._take_agent_msg(kind, ids, msg, now)
                except Exception:  # one item's bug must not lose the rest of the batch
                    log.exception("telemetry item %s %s failed", kind, ids)
            self._odom_cond.notify_all()

    def _take_agent_msg(self, kind: str, ids: dict[str, str], msg: dict[str, Any], now: float) -> None:
        """:meth:`_on_agent_msg`'s work, under the lock, received at ``now`` [s, the service's clock]."""
        aid = ids["agent"]
        if aid in self._foreign_agents or (kind == "range" and ids["target"] in self._foreign_targets):
            return  # another shard's (for an outside agent: a range to another shard's target joins nothing here)
        keys = self.bus.keys
        key = keys.range(aid, ids["target"]) if kind == "range" else f"{keys.prefix}/agent/{aid}/{kind}"
        tr = self._track(aid, key, kind)
        if tr is None:
            return
        tr.last_seen_s = now
        tr.ever_seen = True
        ref_s, clock_tick, tick_s = self._reference()
        if kind == "odom":
            host = ids.get("host")  # answer in the form it was sent: a batch's agents get a command batch
            if host is None:
                self._cmd_host.pop(aid, None)
            elif self._cmd_host.get(aid) != host:
                self._cmd_host[aid] = host
            if aid not in self._odom_since_step:  # (rejected or not: the real-time round does not wait for it)
                self._odom_since_step.add(aid)
                if self._round_ids is not None and aid in self._round_ids:
                    self._round_have += 1
            v = tr.gate.odom(msg["t"], msg["x"], msg["y"], ref_s, msg.get("tick"), clock_tick, tick_s)
            if v.reason not in ("tick_ahead", "tick_behind"):
                tr.rx_odom_ticks.append(msg.get("tick"))
            if not v.ok:
                self._reject(tr, key, v, "odometry", target=tr.team, tick=msg.get("tick"))
                return
            if v.note is not None:
                if v.note != POSITION_REANCHORED:
                    tr.history.clear()  # the agent's clock changed: its old samples are on another
                if (aid, v.note) not in self._reported:  # (once per agent: later ones are logged only)
                    self._reported.add((aid, v.note))
                    self._event(f"agent {aid!r}: {v.detail}", v.note, level="warning", agent=aid,
                                target=tr.team, tick=msg.get("tick"))
                else:
                    log.debug("agent %r: %s", aid, v.detail)
            if tr.odom is None:
                self._round_ids = None  # its first odometry: the round waits for it from now on
            tr.odom, tr.odom_rx_s = msg, now
            tr.history.add(msg["t"], msg["x"], msg["y"], msg["vx"], msg["vy"])
            tr.has_odometry = True
            self._maybe_join(tr)
        elif kind == "range":
            tid = ids["target"]
            if tid not in self.teams:
                self.bus.reject(self.bus.keys.range(aid, tid), "unknown_target",
                                f"range from agent {aid!r} to target {tid!r}, which is not in the config")
                return
            if self.teams[tid].virtual is not None:
                self.bus.reject(self.bus.keys.range(aid, tid), "virtual_target",
                                f"range from agent {aid!r} to target {tid!r}, which is virtual: the service "
                                "computes its ranges from odometry (join its team with status.target)")
                return
            v = tr.gate.range(msg["t"], msg["range_m"], ref_s, msg.get("tick"), clock_tick, tick_s)
            if v.reason not in ("tick_ahead", "tick_behind"):
                tr.rx_range_ticks.setdefault(tid, deque(maxlen=16)).append(msg.get("tick"))
            if not v.ok:
                self._reject(tr, key, v, f"range to {tid!r}", target=tid, tick=msg.get("tick"))
                return
            tr.ranges[tid] = (msg, now)
            if tr.wants is None:
                tr.wants = tid
            self._maybe_join(tr)
        elif kind == "status":
            tr.status = msg
            want = msg.get("target")
            if want in self.teams and tr.team is None:
                tr.wants = want
            self._maybe_join(tr)

    def _join(self, tr: AgentTrack, target_id: str) -> None:
        team = self.teams[target_id]
        tr.team = target_id
        if tr.id not in team.members:
            team.members.append(tr.id)
            self._round_ids = None
        self._event(f"agent {tr.id!r} joined the team of target {target_id!r}", "agent_joined", agent=tr.id,
                    target=target_id)

    def _on_presence(self, key: str, alive: bool) -> None:
        aid = key.rsplit("/", 1)[-1]
        if aid in self._foreign_agents:
            return  # another shard's agent
        with self._lock:
            tr = self.agents.get(aid)
            if tr is None:
                if not alive:
                    return
                tr = self._track(aid, key, "liveliness token")
                if tr is None:
                    return
            was = tr.alive
            tr.alive = alive
            if alive != was:
                self._round_ids = None
            if alive and not was:
                tr.last_seen_s = self.clock()
                if tr.configured and tr.team is not None:
                    self._event(f"agent {aid!r} is present (configured, in the team of target {tr.team!r})",
                                "agent_joined", agent=aid, target=tr.team)
            if not alive and was:
                self._leave(tr, "its liveliness token is gone")

    def _leave(self, tr: AgentTrack, why: str, level: str = "info") -> None:
        team = self.teams.get(tr.team) if tr.team else None
        self._event(f"agent {tr.id!r} left" + (f" the team of target {team.target.id!r}" if team else "")
                    + f" ({why})", "agent_left", level=level, agent=tr.id,
                    target=team.target.id if team else None)
        if (team is not None and self.cfg.service.on_agent_lost == "hold" and tr.odom is not None
                and tr.id in team.members and tr.id not in team.lost_hold):
            team.lost_hold.add(tr.id)  # it was flying in the team: the others hold
            self._event(f"agent {tr.id!r} lost: the rest of the team of target {team.target.id!r} holds until an "
                        "operator resumes (control resume or start) or the agent returns "
                        "(service.on_agent_lost = 'hold')", "failsafe_agent_lost", level="warning", agent=tr.id,
                        target=team.target.id)
        self._holding.discard(tr.id)
        if team is not None and not tr.configured and tr.id in team.members:
            team.members.remove(tr.id)
            tr.team = None
            tr.wants = None
        tr.odom = None
        self._round_ids = None
        tr.ranges.clear()
        tr.gate.reset()
        tr.vrange_odom.clear()

    def _on_control(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        """An operator's request (``service.on_agent_lost = "hold"``): ``resume`` or ``start`` releases
        the teams held for a lost agent (those with an agent named in ``agents``, default all); the
        team then re-spaces without it. Answered on ``<prefix>/control/ack`` (``source = "service"``)."""
        action = msg["action"]
        if action not in ("resume", "start"):
            return
        wanted = set(msg["agents"]) if msg.get("agents") is not None else None
        with self._lock:
            sid = ids.get("sid")
            if sid is not None:
                try:
                    self._control_replay.check(sid, self.bus.keys.control(), int(msg["seq"]))
                except ProtocolError as exc:
                    log.warning("ignored an operator's request: %s", exc)
                    return
            released: list[str] = []
            for team in self.teams.values():
                if not team.lost_hold or (wanted is not None and not wanted & (set(team.members) | team.lost_hold)):
                    continue
                lost = sorted(team.lost_hold)
                team.lost_hold.clear()
                rest = [a for a in team.members if a not in lost and (tr := self.agents.get(a)) is not None
                        and tr.alive]
                released.extend(rest)
                self._event(f"an operator resumed the team of target {team.target.id!r} (held since "
                            f"{', '.join(lost)} left): it flies again, re-spaced", "failsafe_agent_lost_resume",
                            target=team.target.id)
            ack = {"v": 1, "t": self.clock(), "seq": self._seq_for(self.bus.keys.control_ack()), "id": msg["id"],
                   "action": action, "source": "service", "ok": bool(released), "agents": released,
                   "detail": (f"{action}: {', '.join(released)} fly again (their team was held for a lost agent)"
                              if released else f"{action}: no team is held for a lost agent")[:512]}

        def answer() -> None:  # not on Zenoh's thread
            self.flush_events()
            try:
                self.bus.publish("control_ack", self.bus.keys.control_ack(), ack)
            except Exception:
                log.exception("could not acknowledge the operator's %s", action)

        threading.Thread(target=answer, name=f"service-control-{action}", daemon=True).start()

    def _on_clock(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        self._clock_ref = (float(msg["t"]), int(msg["tick"]))  # (one assignment: read without the lock)
        self._clock_q.put(msg)

    # ------------------------------------------------------------------ the step
    def _seq_for(self, key: str) -> int:
        n = self._seq.get(key, 0)
        self._seq[key] = n + 1
        return n

    def _active(self, tr: AgentTrack, now: float, tick: int | None) -> bool:
        if tr.odom is None:
            return False
        if tick is not None:
            return tr.odom.get("tick") == tick
        return now - tr.odom_rx_s <= self.cfg.service.stale_after_s

    def _virtual_range(self, team: Team, tr: AgentTrack, tick: int | None) -> list[tuple[str, str, dict[str, Any]]]:
        """The virtual range of an active member from its latest odometry, if that is new; stored as its range."""
        vt, tid, odom = team.virtual, team.target.id, tr.odom
        assert vt is not None and odom is not None
        tag = (int(odom["seq"]), float(odom["t"]))
        if tr.vrange_odom.get(tid) == tag:
            return []  # this odometry has had its range
        tr.vrange_odom[tid] = tag
        if tick is not None:
            k = int(odom.get("tick", tick))  # lockstep: the odometry's tick (active: the clock's)
        else:
            t_ours = odom["t"] + tr.clock_offset_s if tr.clock_offset_s is not None else tr.odom_rx_s
            k = vt.tick_at(t_ours, self._t0 if self._t0 is not None else t_ours)
        r = vt.measure((odom["x"], odom["y"]), k)
        if r is None or r.range_m is None:
            return []  # outside the model's history, or a dropout: no reading, as a sensor's
        key = self.bus.keys.vrange(tr.id, tid)
        msg = {"v": 1, "t": odom["t"], "seq": self._seq_for(key), "range_m": r.range_m, "sigma_m": r.sigma_m,
               "virtual": True, "tick": r.tick}
        tr.ranges[tid] = (msg, tr.odom_rx_s)  # as fresh as the odometry it comes from
        return [("vrange", key, msg)]

    def step(self, k: int, now: float, tick: int | None = None, step_s: float | None = None,
             on_commanded: Callable[[list[str]], None] | None = None) -> list[str]:
        """Compute and publish one tick: estimates per target, commands per agent.

        k: the controller's tick index (zeta(k)). tick: in lockstep, the SITL tick whose
        observations must be used (others are ignored); None in real time (freshest data).
        step_s: the duration of one controller tick [s], which turns the DASC's displacement
        per tick into a velocity: ``dt_s`` in lockstep, ``1 / rate_hz`` in real time.
        on_commanded: called with the agents commanded as soon as the commands are published, before the
        outputs for observers (estimates, virtual truths and ranges) are built and published.
        Returns the agents commanded.
        """
        cfg = self.cfg
        keys = self.bus.keys
        step_s = step_s or cfg.dt_s
        outs: list[list[tuple[str, str, dict[str, Any]]]] = []
        """Each team's messages, in team order (the order of a team-by-team step)."""
        plans: list[_TeamStep] = []
        prof = PROFILE.on
        if prof:
            t_step = perf_ns()
            est_ns = 0
        with self._lock:
            if self._t0 is None and tick is None:
                self._t0 = now
            for team in self.teams.values():
                tid = team.target.id
                members = [self.agents[a] for a in team.members if a in self.agents]
                out: list[tuple[str, str, dict[str, Any]]] = []
                outs.append(out)
                is_active = [self._active(tr, now, tick) for tr in members]
                active = [tr for tr, a in zip(members, is_active, strict=True) if a]
                for tr, a in zip(members, is_active, strict=True):  # (a flag, not `tr in active`: a dataclass's
                    if not a and tr.odom is not None and tr.alive:  # __eq__ compares every field)
                        out.append(("cmd", keys.cmd(tr.id), self._hold_cmd(tr.id, now, tick)))
                        if tr.id not in self._holding:
                            self._holding.add(tr.id)
                            self._event(f"agent {tr.id!r}: no fresh odometry, commanding hold", "failsafe_hold",
                                        level="warning", agent=tr.id, target=tid, tick=tick)
                    elif a and tr.id in self._holding:
                        self._holding.discard(tr.id)
                        self._event(f"agent {tr.id!r}: fresh odometry again, flying it again", "failsafe_resume",
                                    agent=tr.id, target=tid, tick=tick)
                vtick: int | None = None
                if team.virtual is not None:
                    vt = team.virtual
                    vtick = tick if tick is not None else vt.tick_at(now, self._t0 if self._t0 is not None else now)
                    s_true = vt.position(vtick)
                    if s_true is not None:
                        jumped = vt.jumped(vtick)
                        last_jump = vtick if jumped else max(vt.jump_ticks, default=None)
                        if last_jump is not None and last_jump != team.announced_jump:
                            team.announced_jump = last_jump
                            self._event(f"tick {last_jump}: virtual target {tid!r} jumped", "target_jumped",
                                        target=tid, tick=last_jump)
                        out.append(("target_truth", keys.target_truth(tid), {
                            "v": 1, "t": now, "seq": self._seq_for(keys.target_truth(tid)), "tick": vtick,
                            "x": float(s_true[0]), "y": float(s_true[1]), "jumped": jumped, "virtual": True,
                            **({"last_jump_tick": last_jump} if last_jump is not None else {})}))
                    for tr in active:
                        out.extend(self._virtual_range(team, tr, tick))
                if team.lost_hold:  # a lost agent flying in the team again releases the hold
                    back = team.lost_hold & {tr.id for tr in active}
                    if back:
                        team.lost_hold -= back
                        if not team.lost_hold:
                            self._event(f"agent(s) {', '.join(sorted(back))} back in the team of target {tid!r}: "
                                        "it flies again", "failsafe_agent_lost_resume", target=tid, tick=tick)
                if not active:
                    continue
                # (plain lists here, arrays only where an estimator or the controller takes them: a few small
                # numpy arrays a team cost more than the rest of its gathering)
                pos = [[tr.odom["x"], tr.odom["y"]] for tr in active]  # type: ignore[index]
                # the tick the outputs answer: lockstep's, or in real time the newest SITL tick seen (if any)
                label = tick if tick is not None else max(
                    (tr.odom.get("tick", -1) for tr in active), default=-1)  # type: ignore[union-attr]
                if label < 0 and vtick is not None:
                    label = vtick  # no SITL tick: a virtual target's team is labelled with its tick
                tick_field = {"tick": label} if label is not None and label >= 0 else {}
                rng = [math.nan] * len(active)
                pos_at_range: list[Any] = list(pos)  # each agent where it was when its range was taken
                # real time: each range's measurement time on the service's clock (the sender's t plus the
                # offset its gate learnt: clock offset and least latency), so a late range (a camera's) is
                # used as of when it was taken, not as of now (issue 11 part 3); lockstep: all at the tick
                range_t = [now] * len(active) if tick is None and team.takes_range_times else None
                sigma = 0.0
                new_range = False
                # (only a team with an outside agent checks ranges against its estimate)
                trusted = (self._trusted_estimate(team) if team.virtual is None and self._had_outside
                           and not all(tr.configured for tr in active) else None)
                for i, tr in enumerate(active):
                    got = tr.ranges.get(tid)
                    if got is None:
                        continue
                    msg, rx = got
                    fresh = msg.get("tick") == tick if tick is not None else now - rx <= cfg.service.stale_after_s
                    if fresh:
                        at = tr.history.at(msg["t"])
                        if at is not None:
                            pos_at_range[i] = at
                        off_s = tr.gate.offset_s
                        if range_t is not None and off_s is not None:
                            range_t[i] = min(now, msg["t"] + off_s)
                        seen = tr.used_range_seq.get(tid) == msg["seq"]
                        tr.used_range_seq[tid] = msg["seq"]
                        if trusted is not None and not tr.configured and team.virtual is None:
                            resid_m = abs(msg["range_m"] - math.dist(pos_at_range[i], trusted))
                            gate_m = cfg.service.outside_range_gate_m + 3.0 * msg["sigma_m"]
                            if resid_m > gate_m:  # an outside agent's range the configured team contradicts
                                if not seen:
                                    self._reject(tr, keys.range(tr.id, tid), Verdict(
                                        "range_inconsistent", f"range {msg['range_m']:.3g} m disagrees by "
                                        f"{resid_m:.3g} m (more than {gate_m:.3g} m) with the estimate of the "
                                        "configured agents"), f"range to {tid!r}", target=tid, tick=msg.get("tick"))
                                continue
                        rng[i] = msg["range_m"]
                        sigma = max(sigma, msg["sigma_m"])
                        if not seen:
                            new_range = True
                # lockstep: once per tick, even when every range dropped out (the estimator then
                # predicts and its health figure falls); real time: only on new ranges, so that
                # a range is never counted twice
                if sum(map(math.isfinite, rng)) >= 2 or team.ranged_s is None:
                    team.ranged_s = now  # (from the first step: a team that never ranged starts its clock)
                due = bool(new_range or tick is not None or team.estimate is None)
                if due and team.batch_row is not None and self._batch is not None:  # updated with the others below
                    plans.append(_TeamStep(team, active, pos, out, label, tick_field, pos_at_range, rng, sigma,
                                           range_t, batched=True))
                    continue
                if due:
                    if prof:
                        t_est = perf_ns()
                    pos_a, rng_a = np.array(pos_at_range, dtype=float), np.array(rng, dtype=float)
                    if range_t is not None:
                        team.estimate = team.estimator.update(pos_a, rng_a, now, sigma,
                                                              range_t_s=np.array(range_t, dtype=float))
                    else:
                        team.estimate = team.estimator.update(pos_a, rng_a, now, sigma)
                    if prof:
                        est_ns += perf_ns() - t_est
                    # ids now: the indices refer to this step's list of active agents
                    team.estimate_agents = [active[i].id for i in team.estimate.agents_used]
                plans.append(_TeamStep(team, active, pos, out, label, tick_field))
            if any(p.batched for p in plans):
                if prof:
                    t_est = perf_ns()
                self._batch_update([p for p in plans if p.batched], now)
                if prof:
                    est_ns += perf_ns() - t_est
            batched_cmds = self._batch_commands(plans, k, step_s)
            for p in plans:  # the team's estimate is this step's: its events, estimate message and commands
                team, active, pos, out, label, tick_field = p.team, p.active, p.pos, p.out, p.label, p.tick_field
                tid = team.target.id
                est = team.estimate
                assert est is not None
                detected = int(getattr(team.estimator, "jumps_detected", 0))
                if detected > team.jumps_detected and (team.jump_event_k is None or k - team.jump_event_k >= 20):
                    team.jump_event_k = k  # at most one per 20 ticks (the paper's least jump interval)
                    self._event(f"target {tid!r}: the estimator detected a jump", "jump_detected", level="warning",
                                target=tid, tick=label if label >= 0 else None)
                team.jumps_detected = detected
                s_hat = est.position_m
                got = batched_cmds.get(id(p))
                if got is None:
                    tc = team_commands(k, np.array(pos, dtype=float),
                                       [float(tr.odom["z"]) for tr in active],  # type: ignore[index]
                                       s_hat, est.health, team.boost, cfg.controller,
                                       [self._limits.get(tr.id, cfg.limits) for tr in active], step_s,
                                       [self._last_velocity.get(tr.id) for tr in active], est.velocity_mps,
                                       [(float(tr.odom["vx"]), float(tr.odom["vy"])) for tr in active]  # type: ignore[index]
                                       if cfg.controller.lag_from_velocity else None)
                    velocities = [(f.vx_mps, f.vy_mps, f.vz_mps) for f in tc.commands]
                    yaws, boost_changed = tc.yaw_rad, tc.boost_changed
                else:
                    velocities, yaws, boost_changed = got
                if boost_changed is not None:
                    at = label if label >= 0 else None
                    if boost_changed:
                        self._event(f"target {tid!r} {est.health.value}: turning the formation faster",
                                    f"estimate_{est.health.value}", level="warning", target=tid, tick=at)
                    else:
                        self._event(f"target {tid!r} observed again", "target_reacquired", target=tid, tick=at)
                hold_s = cfg.service.ranges_lost_hold_s
                lost = hold_s > 0 and team.ranged_s is not None and now - team.ranged_s > hold_s
                if lost != team.ranges_lost:
                    team.ranges_lost = lost
                    at = label if label >= 0 else None
                    if lost:
                        looks = " and turns to look for it" if cfg.service.search_yaw_rate_rad_s else ""
                        self._event(f"target {tid!r}: fewer than two ranges for over {hold_s:g} s: the team holds "
                                    f"position{looks} until ranges return", "failsafe_ranges_lost", level="warning",
                                    target=tid, tick=at)
                    else:
                        self._event(f"target {tid!r}: ranges are back: the team circles again",
                                    "failsafe_ranges_back", target=tid, tick=at)
                if lost or team.lost_hold:
                    search = lost and not team.lost_hold and cfg.service.search_yaw_rate_rad_s != 0.0
                    seen = self._sightings(team, active, now, tick) if search else {}
                    for i, tr in enumerate(active):
                        hold = self._hold_cmd(tr.id, now, label if label >= 0 else None)
                        out.append(("cmd", keys.cmd(tr.id), self._search_cmd(team, tr, hold, est, i, seen, now)
                                    if search else hold))
                    team.k = k
                    continue
                team.search.clear()
                for tr, (vx, vy, vz), yaw in zip(active, velocities, yaws, strict=True):
                    self._last_velocity[tr.id] = (vx, vy, vz)
                    out.append(("cmd", keys.cmd(tr.id), {
                        "v": 1, "t": now, "seq": self._seq_for(keys.cmd(tr.id)), "mode": "velocity",
                        "vx": vx, "vy": vy, "vz": vz, "yaw": float(yaw),
                        "ttl_s": cfg.service.cmd_ttl_s, **tick_field,
                    }))
                team.k = k
        if prof:
            PROFILE.add("estimate", est_ns, len(self.teams))
            PROFILE.add("control", perf_ns() - t_step - est_ns)
        # the commands first (the vehicles wait for them; estimates and truths are for observers): each host's
        # command batch, then the single ones; then (on_commanded, lockstep's tick_done) the estimate messages
        # are built and the rest goes out in the order computed
        commanded: list[str] = []
        batches: dict[str, list[tuple[str, str, dict[str, Any]]]] = {}
        singles: list[tuple[str, str, dict[str, Any]]] = []
        skip = len(keys.prefix) + 1
        for kind, key, msg in (m for team_out in outs for m in team_out):
            if kind != "cmd":
                continue
            aid = key.split("/")[-2]
            host = self._cmd_host.get(aid)
            if host is None:
                singles.append((aid, key, msg))
            else:
                batches.setdefault(host, []).append((aid, key[skip:], msg))
        for host, items in batches.items():
            bkey = keys.batch_cmd(host)
            try:
                self.bus.publish("cmd_batch", bkey, {"v": 1, "t": now, "seq": self._seq_for(bkey),
                                                     "items": [{"key": k, "msg": m} for _a, k, m in items]})
                commanded.extend(a for a, _k, _m in items)
            except Exception:
                log.exception("could not publish the command batch on %s", bkey)
        for aid, key, msg in singles:
            try:
                self.bus.publish("cmd", key, msg)
                commanded.append(aid)
            except Exception:
                log.exception("could not publish cmd on %s", key)
        if on_commanded is not None:
            on_commanded(commanded)
        # each team's outputs for observers in the order of a team-by-team step (its virtual target's truth, its
        # virtual ranges, then its estimate), the estimates built only now: after the commands went out
        plan_of = {id(p.out): p for p in plans}
        rest: list[tuple[str, str, dict[str, Any]]] = []
        for team_out in outs:
            rest.extend(m for m in team_out if m[0] != "cmd")
            p = plan_of.get(id(team_out))
            if p is not None:
                rest.append(self._estimate_msg(p, now))
        if cfg.zenoh.batch:  # the estimates, truths and virtual ranges as one batch (docs/protocol.md, Batches)
            observed = [(k_, m) for kind, k_, m in rest if kind in OBSERVER_KINDS]
            rest = [r for r in rest if r[0] not in OBSERVER_KINDS]
            bkey = keys.batch_estimate(self._sid)
            for i in range(0, len(observed), OBSERVER_BATCH_ITEMS):  # (chunks: far below the 1 MiB of a batch)
                try:
                    self.bus.publish("estimate_batch", bkey, {
                        "v": 1, "t": now, "seq": self._seq_for(bkey),
                        "items": [{"key": k_[skip:], "msg": m} for k_, m in observed[i:i + OBSERVER_BATCH_ITEMS]]})
                except Exception:
                    log.exception("could not publish the estimate batch on %s", bkey)
        for kind, key, msg in rest:
            try:
                self.bus.publish(kind, key, msg)
            except Exception:
                log.exception("could not publish %s on %s", kind, key)
        self.flush_events()
        self.ticks_done += 1
        return commanded

    def _estimate_msg(self, p: _TeamStep, now: float) -> tuple[str, str, dict[str, Any]]:
        """The ``estimate`` message of a team's step (its estimate is this step's)."""
        team = p.team
        est = team.estimate
        assert est is not None
        key = self.bus.keys.estimate(team.target.id)
        s_hat = est.position_m
        return ("estimate", key, {
            "v": 1, "t": now, "seq": self._seq_for(key),
            "x": float(s_hat[0]), "y": float(s_hat[1]),
            "cov": est.covariance.tolist(), "min_info_eig": est.min_information_eig,
            "health": est.health.value,
            "agents": team.estimate_agents,
            "team": [tr.id for tr in p.active],
            "estimator": team.estimator.name,
            **p.tick_field,
        })

    def _trusted_estimate(self, team: Team) -> np.ndarray | None:
        """The team's estimate [m, world xy] when outside agents' ranges are checked against it: at
        least two configured agents' ranges made it (whatever its health: a jump of the target makes
        it poor for a while, and a phantom must not get in then); else None."""
        est = team.estimate
        if est is None or not math.isfinite(self.cfg.service.outside_range_gate_m):
            return None
        n = sum(1 for a in team.estimate_agents if (tr := self.agents.get(a)) is not None and tr.configured)
        return est.position_m if n >= 2 else None

    def _hold_cmd(self, agent_id: str, now: float, tick: int | None, mode: str = "hold") -> dict[str, Any]:
        self._last_velocity[agent_id] = (0.0, 0.0, 0.0)  # an agent told to hold starts again from rest
        return {"v": 1, "t": now, "seq": self._seq_for(self.bus.keys.cmd(agent_id)), "mode": mode,
                "vx": 0.0, "vy": 0.0, "vz": 0.0, "yaw": None, "ttl_s": self.cfg.service.cmd_ttl_s,
                **({"tick": tick} if tick is not None else {})}

    def _sightings(self, team: Team, active: list[AgentTrack], now: float,
                   tick: int | None) -> dict[str, tuple[float, float]]:
        """Per agent of ``active`` with a fresh range of its own to the team's target (lockstep: of ``tick``; real
        time: within ``service.stale_after_s``), where it sees it: :func:`groundstation.core.search.sighting`."""
        out: dict[str, tuple[float, float]] = {}
        for tr in active:
            got = tr.ranges.get(team.target.id)
            if tr.odom is None or got is None or not (got[0].get("tick") == tick if tick is not None
                                                      else now - got[1] <= self.cfg.service.stale_after_s):
                continue
            out[tr.id] = sighting((float(tr.odom["x"]), float(tr.odom["y"])), float(tr.odom["yaw"]),
                                  float(got[0]["range_m"]))
        return out

    def _search_cmd(self, team: Team, tr: AgentTrack, hold: dict[str, Any], est: Estimate, i: int,
                    seen: dict[str, tuple[float, float]], now: float) -> dict[str, Any]:
        """``hold`` (from :meth:`_hold_cmd`) as a searching hold: a ``velocity`` command of zero velocity with the
        yaw of :func:`groundstation.core.search.search_yaw`: the heading kept while the agent's own range is fresh
        (it is in ``seen``, the team's sightings); else facing another agent's sighting (the nearest), or the
        estimate ``est`` (unless it holds no information yet), then sweeping, the ``i``-th active agent of the team
        the other way round from the one before it. Zero velocity is what every driver's hold flies, and a vehicle
        without yaw control just holds."""
        odom = tr.odom
        assert odom is not None  # an active agent
        x, y = float(odom["x"]), float(odom["y"])
        s_hat = est.position_m
        bearing = None if est.health is EstimateHealth.NO_DATA else math.atan2(float(s_hat[1]) - y,
                                                                                float(s_hat[0]) - x)
        others = [p for a, p in seen.items() if a != tr.id]
        sight = min(others, key=lambda p: math.dist(p, (x, y)), default=None)
        rate = self.cfg.service.search_yaw_rate_rad_s * (-1.0 if i % 2 else 1.0)
        yaw, team.search[tr.id] = search_yaw(
            team.search.get(tr.id), now, float(odom["yaw"]), bearing, tr.id in seen, rate,
            None if sight is None else math.atan2(sight[1] - y, sight[0] - x))
        return {**hold, "mode": "velocity", "yaw": yaw}

    def _drop_silent(self, now: float) -> None:
        with self._lock:
            self._forget_idle(now)
            for tr in self.agents.values():
                if tr.ever_seen and tr.team and now - tr.last_seen_s > self.cfg.service.drop_after_s and (
                        tr.odom is not None):
                    self._leave(tr, f"silent for {now - tr.last_seen_s:.1f} s", level="warning")

    # ------------------------------------------------------------------ loops
    def _have_tick(self, tick: int, agent_ids: list[str], ranges: dict[str, list[str]]) -> bool:
        """Odometry of ``tick`` from every agent, and every range the clock announced."""
        for a in agent_ids:
            tr = self.agents.get(a)
            if tr is None:
                continue
            if tick not in tr.rx_odom_ticks:  # (received: a sample the gate rejected does not block the barrier)
                return False
            for tid in ranges.get(a, []):
                if tid in self.teams and self.teams[tid].virtual is None and tick not in tr.rx_range_ticks.get(tid, ()):
                    return False  # (a virtual target's range is computed in the step, not received)
        return True

    def _whole_clock(self, msg: dict[str, Any]) -> dict[str, Any]:
        """A tick's clock with all its ``parts`` (docs/protocol.md, ``clock``; they come one after the other): their
        agents and ranges merged. A part missing after ``lockstep_timeout_s``, or a part of another tick in
        its place (put back for the next round), ends the wait: the tick steps with what came."""
        parts = int(msg.get("parts", 1))
        if parts <= 1:
            return msg
        agents, ranges = list(msg["agents"]), dict(msg.get("ranges", {}))
        deadline = time.monotonic() + self.cfg.service.lockstep_timeout_s
        got = 1
        while got < parts and not self.stop_event.is_set():
            try:
                nxt = self._clock_q.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if nxt["tick"] != msg["tick"]:
                with self._clock_q.mutex:  # (the next tick's: first in the queue again)
                    self._clock_q.queue.appendleft(nxt)
                break
            agents.extend(nxt["agents"])
            ranges.update(nxt.get("ranges", {}))
            got += 1
        return {**msg, "agents": agents, "ranges": ranges}

    def run_lockstep(self) -> None:
        """Answer clock ticks until :attr:`stop_event`; ends in :meth:`shutdown`."""
        try:
            while not self.stop_event.is_set():
                try:
                    msg = self._clock_q.get(timeout=0.05)
                except queue.Empty:
                    with self._lock:
                        self._forget_idle(self.clock())
                    self.flush_events()  # joins and leaves while no clock comes
                    continue
                msg = self._whole_clock(msg)
                tick = int(msg["tick"])
                expected = [a for a in msg["agents"] if a in self.agents and self.agents[a].team]
                announced = msg.get("ranges", {})
                with self._odom_cond:
                    if not self._odom_cond.wait_for(
                            lambda t=tick, e=expected, r=announced: self._have_tick(t, e, r),
                            timeout=self.cfg.service.lockstep_timeout_s):
                        log.warning("tick %d: some observations the clock announced did not arrive within %.1f s",
                                    tick, self.cfg.service.lockstep_timeout_s)
                        self._event(f"tick {tick}: observations missing after {self.cfg.service.lockstep_timeout_s} s"
                                    ", stepping without them", "lockstep_timeout", level="warning", tick=tick)
                now = float(msg["t"])

                def done(commanded: list[str], tick: int = tick, now: float = now) -> None:
                    # as soon as the commands are out: the world waits for these, not for the estimates
                    for part in tick_done_parts(tick, commanded, self.owned_teams):
                        self.bus.publish("tick_done", self.bus.keys.tick_done(), {
                            "v": 1, "t": now, "seq": self._seq_for(self.bus.keys.tick_done()), **part})

                try:
                    self.step(tick, now, tick, on_commanded=done)
                except Exception:
                    # A bug in one tick must not end the service: log it; the world times out and
                    # the vehicles run out their last command, then hold.
                    log.exception("tick %d failed", tick)
        finally:
            self.shutdown("service stopped")

    def _new_round(self) -> None:
        """A real-time step is taking this round's odometry: the next round waits for new odometry again."""
        self._odom_since_step.clear()
        self._round_have = 0

    def _round_state(self) -> tuple[bool, bool]:
        """(anyone to wait for, round complete): the agents of the teams that are present (liveliness
        token) and have sent odometry, and whether every one of them has sent new odometry since the
        last step. O(1) between changes of who that is (the loop asks on every message: 2000 a tick at
        1000 agents sending one message each)."""
        ids = self._round_ids
        if ids is None:
            ids = self._round_ids = frozenset(
                tr.id for team in self.teams.values() for a in team.members
                if (tr := self.agents.get(a)) is not None and tr.alive and tr.odom is not None)
            self._round_have = len(ids & self._odom_since_step)
        return bool(ids), bool(ids) and self._round_have >= len(ids)

    def run_realtime(self, speed: float = 1.0) -> None:
        """Real-time loop until :attr:`stop_event`; ends in :meth:`shutdown`.

        The loop steps at about ``rate_hz`` (scaled by ``speed``): as soon as every agent of the
        teams has sent new odometry since the previous step (lowest latency) once 0.9 of a period
        has passed, and at the latest 1.5 periods after the previous step, so a silent agent delays
        nobody. (0.9, not 0: agents whose odometry comes faster than ``rate_hz`` would otherwise
        step the controller faster than its tick; 1.5, not 1: with odometry at exactly ``rate_hz``
        a one-period timer races each arrival and steps twice.) The controller's tick index is
        the time since the start in periods, so the formation turns at its rate in time whatever
        the step cadence.
        """
        period = 1.0 / (self.cfg.rate_hz * speed)
        last = time.monotonic()
        start = last
        k = 0
        with self._lock:
            if self._t0 is None:
                self._t0 = self.clock()  # virtual targets start moving now
        self._inbox_on = True  # from now on this thread applies the telemetry, between its steps
        try:
            while not self.stop_event.is_set():
                while not self.stop_event.is_set():
                    self._apply_inbox()
                    with self._lock:
                        waitable, complete = self._round_state()
                    t = time.monotonic()
                    # nobody to wait for (agents without liveliness tokens): a fixed period
                    latest = last + (1.5 if waitable else 1.0) * period
                    if (complete and t >= last + 0.9 * period) or t >= latest:
                        break
                    self._inbox.wait((last + 0.9 * period if complete else latest) - t)
                with self._lock:
                    self._new_round()
                if self.stop_event.is_set():
                    break
                last = time.monotonic()
                k = round((last - start) / period)
                now = self.clock()
                try:
                    self._drop_silent(now)
                    self.step(k, now, None, step_s=1.0 / self.cfg.rate_hz)
                except Exception:
                    log.exception("real-time step %d failed", k)
        finally:
            self._inbox_on = False
            self._inbox.close()
            self.shutdown("service stopped")

    def run(self, speed: float = 1.0) -> None:
        if self.cfg.service.mode == "lockstep":
            self.run_lockstep()
        else:
            self.run_realtime(speed)

    def shutdown(self, reason: str) -> None:
        """Command every known agent to hold, then to land. Idempotent."""
        if self._shut:
            return
        self._shut = True
        now = self.clock()
        ids = [a for a, tr in self.agents.items() if tr.ever_seen]
        self._event(f"{reason}: commanding {len(ids)} agent(s) to hold, then land", "failsafe_land",
                    level="warning" if ids else "info")
        self.flush_events()
        for mode in ("hold", "land"):
            for aid in ids:
                try:
                    self.bus.publish("cmd", self.bus.keys.cmd(aid), self._hold_cmd(aid, now, None, mode))
                except Exception:
                    log.exception("could not send %s to %s", mode, aid)
