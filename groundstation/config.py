"""Configuration: one TOML file, validated once at start. Pure (parsing only, no I/O but reading the file).

The built-in default is the paper's numerical example (``groundstation config``
prints it as TOML; ``docs/config.md`` explains every key). Every
error names the key and says what is wrong, for example::

    config error in 'my.toml': service.rate_hz: must be > 0, got -5.0

Units: SI, with the unit in each key's name (``_m``, ``_s``, ``_mps``, ``_hz``,
``_rad``); per-tick quantities say ``per_tick``.
"""

from __future__ import annotations

import dataclasses
import difflib
import ipaddress
import json
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from groundstation.core.controller import DascParams
from groundstation.core.estimator import TpeParams
from groundstation.core.frames import FrameParams
from groundstation.core.safety import SafetyLimits
from groundstation.core.target import GAP_DISTRIBUTIONS, TargetParams
from groundstation.core.window_estimator import WindowParams
from groundstation.wire.protocol import ID_RE, MAX_ABS_SPEED_MPS


class ConfigError(ValueError):
    """A configuration problem; the message names the key."""


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class TlsSettings:
    """TLS on the bus's links (endpoints ``tls/<host>:<port>``; docs/security.md).

    root_ca_certificate: the CA (PEM) that signed the other side's certificate.
    certificate / private_key: this session's own certificate and key (PEM), used both when it
        listens and when it connects; the certificate's common name is its identity in
        ``zenoh.access_control``.
    mutual: a listener demands a client certificate signed by the CA (mutual TLS); without it
        anyone can connect (the link is only encrypted).
    verify_name: a connecting session checks that the listener's certificate names the address
        it connects to (a SAN ``IP:`` or ``DNS:`` entry).
    """

    root_ca_certificate: str = ""
    certificate: str = ""
    private_key: str = ""
    mutual: bool = True
    verify_name: bool = True

    @property
    def enabled(self) -> bool:
        return bool(self.root_ca_certificate or self.certificate or self.private_key)


@dataclass(frozen=True)
class AccessControlSettings:
    """Zenoh access control generated from our roles, enforced by ``groundstation router``
    (docs/security.md). Identities are certificate common names (mutual TLS) and/or user names
    (``zenoh.users_file``); everything not allowed here is denied.

    service: may put ``<p>/agent/*/cmd`` (and the service's other outputs) and declare
        ``<p>/alive/service``.
    agents: agent id -> the identity that speaks for it (a driver host flying several agents: the
        same identity for each). That identity may put only ``<p>/agent/<id>/{odom,status,range/*}``,
        ``<p>/control/ack`` and ``<p>/event`` (the host's failsafe events), and declare only
        ``<p>/alive/agent/<id>``, for its own agents.
    sim: the SITL runner: ``<p>/clock``, ``<p>/sim/**``, ``<p>/alive/sim``.
    operators: ``<p>/control/request`` (``groundstation control``).
    mocap: a motion-capture bridge: ``<p>/mocap/*/odom``, the external poses a Tello with
        ``position_source = "external"`` flies on (docs/drivers/tello.md).
    observers: read only (every listed identity may read everything under ``<p>``).
    """

    enabled: bool = False
    service: tuple[str, ...] = ()
    agents: dict[str, str] = field(default_factory=dict)
    sim: tuple[str, ...] = ()
    operators: tuple[str, ...] = ()
    mocap: tuple[str, ...] = ()
    observers: tuple[str, ...] = ()


@dataclass(frozen=True)
class ZenohSettings:
    """How a session joins the bus.

    mode: ``peer`` (default, no router needed) or ``client`` (through a router: every session
        behind ``groundstation router`` must be a client; a router does not route between peers
        without gossip).
    listen / connect: explicit endpoints such as ``tcp/127.0.0.1:7447`` (``tls/...`` with ``tls``).
    multicast_scouting / gossip_scouting: off by default: with them on, Zenoh
        listens on every interface and multicasts to the LAN. Refused with TLS, user/password or
        access control: scouting can bypass the node that enforces them.
    prefix: the first chunk of every key expression.
    bus_key_file: the swarm's bus key (``groundstation keygen FILE``), for a service and drivers
        that run in separate processes: commands are signed with it and a driver host flies only
        signed ones (docs/security.md). Empty (default): a run in one process makes a fresh key
        per run; separate processes then send unsigned commands.
    config_file: a Zenoh JSON5 config file applied first; the keys here are applied on top (mode,
        endpoints and scouting always). Empty: the file named by the ``ZENOH_CONFIG`` environment
        variable, if set; else none.
    tls: TLS of the links (:class:`TlsSettings`).
    user / password_file: this session's user/password authentication when it connects; the
        password is read from the file (mode 600, one line), never from the TOML.
    users_file: a listener's user/password dictionary (``user:password`` lines, mode 600): only
        sessions that present one of them may connect.
    access_control: :class:`AccessControlSettings` (applied by ``groundstation router``).
    allow_insecure_network: listening on an address beyond loopback without mutual TLS or a
        ``users_file`` is refused unless this is true.
    batch: a driver host publishes its vehicles' telemetry as one batch per tick
        (``<prefix>/batch/<host>/telemetry``) and gets their commands as one batch per tick from the
        service (``<prefix>/batch/<host>/cmd``) instead of one message per vehicle and kind; the service
        takes both forms and answers in the form it was sent (docs/protocol.md, Batches).
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    prefix: str = "gs"
    bus_key_file: str = ""
    config_file: str = ""
    tls: TlsSettings = field(default_factory=TlsSettings)
    user: str = ""
    password_file: str = ""
    users_file: str = ""
    access_control: AccessControlSettings = field(default_factory=AccessControlSettings)
    allow_insecure_network: bool = False
    batch: bool = False

    @property
    def secured(self) -> bool:
        """TLS, user/password or access control is configured."""
        return bool(self.tls.enabled or self.user or self.users_file or self.access_control.enabled)


from groundstation.core.estimators import ESTIMATORS  # noqa: E402 - kept beside EstimatorConfig


@dataclass(frozen=True)
class EstimatorConfig(TpeParams):
    """The target estimator: ``kind`` picks it; the paper TPE's parameters sit at the top
    of ``[estimator]`` (they also anchor the window estimator), ``[estimator.window]`` holds
    the window estimator's.

    kind: ``window`` (default: sliding-window range-only least squares with jump detection,
        ``groundstation/core/window_estimator.py``; the best measured, see docs/benchmarks.md) or
        ``paper`` (the paper's RLS TPE, eqs. 6-8, for reproduction) or ``track`` (a coordinated-turn
        EKF with memory and latency-aware ranges, the window estimator for re-acquisition,
        ``groundstation/core/track_estimator.py``; its parameters are its defaults).
    """

    kind: str = "window"
    window: WindowParams = field(default_factory=WindowParams)


@dataclass(frozen=True)
class ServiceConfig:
    """The central service.

    mode: ``lockstep`` (tick k observations in, tick k commands out, then the SITL
        world advances) or ``realtime`` (a fixed-rate loop on the freshest data).
    rate_hz: loop rate in real-time mode; 0 means ``1 / dt_s``.
    accept_new_agents: agents that appear on the bus but are not in the config join
        the team of the target they range to (or name in ``status.target``) once they send
        odometry. Off by default: only configured agents (and ``admit_agents``) take part.
    admit_agents: ids of outside agents (not in ``[[agents]]``) admitted even when
        ``accept_new_agents`` is false.
    max_unknown_agents: how many outside agents the service tracks at once (docs/safety.md).
    max_clock_lead_s, max_clock_lag_s: a sample whose ``t`` is further ahead of / behind the
        sender's clock as the service learnt it is rejected [s] (in lockstep, a tick further
        ahead / behind the clock's, in ticks of ``dt_s``).
    reanchor_after_s: after this long [s] of only rejected times or positions, the agent's clock
        or position is learnt again.
    jump_margin_m: odometry further than ``limits.max_horizontal_speed_mps * dt + jump_margin_m``
        from the last accepted position is a teleport and rejected [m].
    min_range_m, max_range_m: ranges outside this interval are rejected [m].
    outside_range_gate_m: a range of an outside agent further than this (+ 3 sigma) from what the
        configured agents' estimate predicts is left out of the estimate [m]; ``inf``: never.
    stale_after_s: odometry or a range older than this is not used; an agent with
        stale odometry is commanded to hold.
    cmd_ttl_s: every command expires this long after the driver received it.
    drop_after_s: an agent silent (or whose liveliness token is gone) this long leaves its team.
    lockstep_timeout_s: in lockstep, how long (wall clock) the world waits for the
        service before it advances anyway (the agents then run out their last command).
    ranges_lost_hold_s: a team with fewer than two usable ranges to its target for this long
        stops circling the aging estimate and holds position until ranges return [s] (0: never).
    search_yaw_rate_rad_s: while it holds for want of ranges, each agent turns in place to look for
        the target (a camera's field of view): it faces the estimate, then sweeps round at this rate
        [rad/s, counter-clockwise; negative: clockwise; the team's agents alternately both ways]; an agent
        with a fresh range of its own keeps its heading, and the others face its sighting
        (groundstation/core/search.py). 0: a plain hold (the heading kept).
    on_agent_lost: what the rest of a team does when one of its agents leaves (liveliness token
        gone, or silent for ``drop_after_s``): ``respace`` (carry on, evenly re-spaced) or ``hold``
        (hold position until an operator's ``control`` ``resume`` or ``start``, or the agent returns).
    shards, shard: the teams are split over ``shards`` service processes (docs/scaling.md); this one
        is number ``shard`` (0-based) and owns the teams ``[[targets]]`` lists at positions ``j`` with
        ``j % shards == shard`` (:func:`owned_teams`). Everyone reads ``shards``: a driver host then
        takes commands from up to that many service sessions, each agent from one.
    """

    mode: str = "lockstep"
    rate_hz: float = 0.0
    accept_new_agents: bool = False
    stale_after_s: float = 0.5
    cmd_ttl_s: float = 0.25
    drop_after_s: float = 2.0
    lockstep_timeout_s: float = 2.0
    ranges_lost_hold_s: float = 3.0
    search_yaw_rate_rad_s: float = 0.0
    admit_agents: tuple[str, ...] = ()
    max_unknown_agents: int = 16
    max_clock_lead_s: float = 1.0
    max_clock_lag_s: float = 30.0
    reanchor_after_s: float = 1.0
    jump_margin_m: float = 1.0
    min_range_m: float = 0.05
    max_range_m: float = 10_000.0
    outside_range_gate_m: float = 1.0
    on_agent_lost: str = "respace"
    shards: int = 1
    shard: int = 0


@dataclass(frozen=True)
class FailsafeConfig:
    """Driver-side failsafe.

    land_after_s: with no fresh command for this long (or the service gone this long), land.
    service_lost_after_s: a command arriving this long after the last fresh one expired means the
        service was lost (stalled, restarted, or an impostor): the vehicle holds and then lands, and
        flies again only when an operator resumes. Shorter gaps (a late tick) are not a loss.
    land_below_battery_pct: a flying vehicle reporting a battery below this [%] is landed by its
        driver host (0: off).
    """

    land_after_s: float = 3.0
    service_lost_after_s: float = 1.0
    land_below_battery_pct: float = 15.0


@dataclass(frozen=True)
class SimConfig:
    """The SITL world.

    steps: ticks to run. seed: the random seed of target jumps and sensor noise.
    range_noise_m: standard deviation of the Gaussian range noise [m].
    dropout_probability: probability that one range reading is lost.
    response_lag_s: first-order velocity response time constant [s] (0: none).
    max_axis_speed_mps: the simulated vehicle's own per-axis speed limit [m/s].
    substeps: physics substeps per tick (velocity commands take effect on arrival).
    """

    steps: int = 300
    seed: int = 0
    range_noise_m: float = 0.0
    dropout_probability: float = 0.0
    response_lag_s: float = 0.0
    max_axis_speed_mps: float = 5.0
    substeps: int = 10


@dataclass(frozen=True)
class LinkConfig:
    """One vehicle link (``[[links]]``): a connection that serves one or more vehicles.

    id: how agents name it (``[[agents]] link = "<id>"``).
    uri: the link by scheme: ``sitl://`` (the SITL world), later ``tello://<ip>``,
        ``mavlink+udpin://0.0.0.0:14540``; see docs/drivers.md.
    options: the link's own typed options (each driver documents them; an unknown key is an error).
    """

    id: str
    uri: str
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class AgentLimits:
    """Per-agent overrides of ``[limits]`` speeds [m/s] (unset: the central value). The tighter one wins."""

    max_axis_speed_mps: float | None = None
    max_horizontal_speed_mps: float | None = None
    max_vertical_speed_mps: float | None = None


@dataclass(frozen=True)
class AgentConfig:
    """One agent: its id, the link that serves it, its frame and where it starts.

    link: the ``[[links]]`` id serving this vehicle (default ``sitl``, the built-in SITL link).
    vehicle: the vehicle's options on that link (typed by the driver: a MAVLink system id,
        a Tello's address, a SITL vehicle's native frame).
    frame: how the vehicle's own frame sits in the world (origin, yaw, ``enu`` or ``ned``).
    limits: per-agent speed limits, applied by the service and by the vehicle's driver.
    initial_position_m: start position [m, world xy] (SITL) on the ground.
    """

    id: str
    link: str = "sitl"
    vehicle: dict[str, Any] = field(default_factory=dict)
    frame: FrameParams = field(default_factory=FrameParams)
    limits: AgentLimits = field(default_factory=AgentLimits)
    initial_position_m: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class FlightConfig:
    """The phases of ``groundstation fly`` (connect -> pre-flight -> take off -> encircle -> land).

    on_failure: ``abort`` (a vehicle failing a phase lands every vehicle) or ``continue``
        (the run goes on without that vehicle).
    *_timeout_s: how long each vehicle may take for each phase [s].
    duration_s: how long to encircle before landing [s] (0: until Ctrl-C); ``--duration`` overrides.
    operator: operator-driven phases (``fly --operator`` sets it too): after pre-flight, wait for an
        operator's take-off (key ``t`` or ``control takeoff``), hover until ``start`` (key ``s`` or
        ``control start``), then encircle for ``duration_s``.
    """

    on_failure: str = "abort"
    connect_timeout_s: float = 15.0
    preflight_timeout_s: float = 10.0
    takeoff_timeout_s: float = 20.0
    land_timeout_s: float = 30.0
    duration_s: float = 30.0
    operator: bool = False


@dataclass(frozen=True)
class TargetConfig:
    """One target and the team that encircles it.

    agents: the team, in formation order (agent i gets offset R(2 pi i / N) zeta).
    initial_estimate_m: ``s_hat(0)`` [m, world xy].
    motion: the SITL target's motion (ignored with real hardware), or the virtual target's.
    virtual: the service runs ``motion`` itself (``groundstation/core/virtual_target.py``, seeded
        from ``sim.seed`` exactly as the SITL world seeds its targets, so both follow the same
        path) and gives every team member its range from the member's own odometry, with
        ``sim.range_noise_m`` and ``sim.dropout_probability`` (streams of their own). It publishes
        them on ``<prefix>/agent/<id>/vrange/<target>`` and the target's true position on
        ``<prefix>/target/<target>/truth``; sensor ranges to a virtual target are rejected
        (``virtual_target``) and SITL vehicles do not range to it. For real vehicles with no range
        sensor and for external agents; see docs/protocol.md.
    """

    id: str
    agents: tuple[str, ...] = ()
    initial_estimate_m: tuple[float, float] = (0.0, 0.0)
    motion: TargetParams = field(default_factory=TargetParams)
    virtual: bool = False


@dataclass(frozen=True)
class Config:
    """The whole configuration. ``dt_s`` is one control tick [s].

    ranging: the raw ``[ranging]`` table (camera ranging: marker bodies, intrinsics, video fps), kept as read;
    the vision layer validates it where it is used (``groundstation.vision.settings.ranging_from_dict``, errors
    naming the key; ``groundstation --sitl --driver tello --ranging vision``, docs/ranging.md)."""

    dt_s: float = 0.1
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    service: ServiceConfig = field(default_factory=ServiceConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    controller: DascParams = field(default_factory=DascParams)
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    flight: FlightConfig = field(default_factory=FlightConfig)
    links: tuple[LinkConfig, ...] = (LinkConfig(id="sitl", uri="sitl://"),)
    agents: tuple[AgentConfig, ...] = ()
    targets: tuple[TargetConfig, ...] = ()
    ranging: dict[str, Any] = field(default_factory=dict)

    @property
    def rate_hz(self) -> float:
        """The real-time loop rate [Hz]."""
        return self.service.rate_hz if self.service.rate_hz > 0 else 1.0 / self.dt_s

    def agent(self, agent_id: str) -> AgentConfig | None:
        return next((a for a in self.agents if a.id == agent_id), None)

    def link(self, link_id: str) -> LinkConfig | None:
        return next((ln for ln in self.links if ln.id == link_id), None)

    def agents_on(self, scheme: str) -> list[AgentConfig]:
        """The agents served by links whose URI has this scheme (``sitl``, ...)."""
        schemes = {ln.id: ln.uri.split("://", 1)[0] for ln in self.links}
        return [a for a in self.agents if schemes.get(a.link) == scheme]

    def limits_for(self, agent_id: str) -> SafetyLimits:
        """The central ``[limits]`` tightened by the agent's own ``limits`` (an unknown agent: the central ones)."""
        a = self.agent(agent_id)
        if a is None:
            return self.limits
        over = {k: min(v, getattr(self.limits, k)) for k, v in dataclasses.asdict(a.limits).items() if v is not None}
        return dataclasses.replace(self.limits, **over) if over else self.limits

    def replace(self, **changes: Any) -> Config:
        return dataclasses.replace(self, **changes)


def paper_scenario() -> Config:
    """The paper's numerical example: two agents, one escaping target."""
    return Config(
        agents=(
            AgentConfig(id="a1", initial_position_m=(0.0, 1.2)),
            AgentConfig(id="a2", initial_position_m=(0.0, 2.4)),
        ),
        targets=(TargetConfig(id="target", agents=("a1", "a2")),),
    )


def owned_teams(cfg: Config) -> tuple[str, ...]:
    """The target ids of the teams this service process owns: every ``shards``-th of ``[[targets]]``
    from position ``shard`` (round robin in config order: the same answer in every process that
    reads the same config; all teams when ``service.shards`` is 1)."""
    s = cfg.service
    return tuple(t.id for j, t in enumerate(cfg.targets) if j % s.shards == s.shard)


def multi_team_scenario(n_teams: int, agents_per_team: int = 2, spacing_m: float = 30.0) -> Config:
    """``n_teams`` copies of the paper scenario side by side (benchmarks)."""
    base = paper_scenario()
    agents: list[AgentConfig] = []
    targets: list[TargetConfig] = []
    for t in range(n_teams):
        ox = spacing_m * t
        ids = []
        for i in range(agents_per_team):
            aid = f"t{t}a{i}"
            ids.append(aid)
            agents.append(AgentConfig(id=aid, initial_position_m=(ox, 1.2 * (i + 1))))
        motion = dataclasses.replace(base.targets[0].motion, initial_m=(ox, 0.0))
        targets.append(TargetConfig(id=f"target{t}", agents=tuple(ids), initial_estimate_m=(ox, 0.0), motion=motion))
    return base.replace(agents=tuple(agents), targets=tuple(targets))


# --------------------------------------------------------------------------- loading


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _key_text(key: object) -> str:
    """A TOML key as it goes into an error's key path: bare if it can be, else quoted (one line, always)."""
    if isinstance(key, str) and _BARE_KEY.fullmatch(key) and len(key) <= 64:
        return key
    text = str(key)
    return json.dumps(text if len(text) <= 64 else text[:61] + "...")


def _short(value: Any) -> str:
    """``repr(value)`` cut to one reasonable line for an error message."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _convert(value: Any, tp: Any, path: str) -> Any:
    """Convert a TOML value to annotation ``tp``; raise ConfigError naming ``path``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for alt in args:
            try:
                return _convert(value, alt, path)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{path}: got {value!r}, which fits none of {' | '.join(_type_name(a) for a in args)}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: must be a table, got {type(value).__name__}")
        return _build(tp, value, path)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: must be a number, got {value!r}")
        try:
            f = float(value)
        except OverflowError:
            raise ConfigError(f"{path}: must be a number, got an integer too large ({_short(value)})") from None
        if math.isnan(f):
            raise ConfigError(f"{path}: must be a number, got nan")
        return f
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: must be a string, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list):
            raise ConfigError(f"{path}: must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: must have {len(args)} elements, got {len(value)}")
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: must be a table, got {value!r}")
        return dict(value)
    raise ConfigError(f"{path}: unsupported type {tp!r}")  # pragma: no cover - a bug in this module


def _build(cls: Any, data: dict[str, Any], path: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        where = f"{path}.{_key_text(key)}" if path else _key_text(key)
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else f"; known keys: {', '.join(fields)}"
            raise ConfigError(f"{where}: unknown key{hint}")
        kwargs[key] = _convert(value, hints[key], where)
    missing = [
        n for n, f in fields.items()
        if n not in kwargs and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ConfigError(f"{path or 'top level'}: missing required key {missing[0]!r}")
    try:
        return cls(**kwargs)
    except ValueError as exc:  # a section's own checks (FrameParams, ...)
        raise ConfigError(f"{path or 'top level'}: {exc}") from None


def build_section(cls: Any, data: dict[str, Any], path: str) -> Any:
    """``data`` (a TOML table) as the dataclass ``cls``; raises ConfigError naming the key under ``path``."""
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: must be a table, got {type(data).__name__}")
    return _build(cls, data, path)


def _require(cond: bool, path: str, what: str, value: Any) -> None:
    if not cond:
        raise ConfigError(f"{path}: {what}, got {_short(value)}")


# --------------------------------------------------------------------------- ranges
# Bounds of every numeric key (SI units). A value outside them is a mistake, not a setting: these are
# what issue 9 found getting through (``land_after_s = inf``, ``dt_s = 1e-9``, a start 1e308 m away).

DT_MIN_S = 1e-3
"""The shortest control tick [s] (1 kHz)."""
DT_MAX_S = 10.0
"""The longest control tick [s]."""
MAX_CONFIG_POSITION_M = 1.0e4
"""|x|, |y|, |z| of every position in a config [m, world]: a swarm within 10 km, so that every range
stays far below the protocol's ``MAX_RANGE_M`` (1e5 m)."""
MAX_CONFIG_SPEED_MPS = MAX_ABS_SPEED_MPS
"""Every speed limit [m/s]: the protocol's own bound on a velocity (1000 m/s)."""
CMD_TTL_MIN_S = 1e-3
"""The shortest ``ttl_s`` the protocol's ``cmd`` schema accepts [s] (``SCHEMAS['cmd']['ttl_s']``)."""
CMD_TTL_MAX_S = 10.0
"""The longest ``ttl_s`` the protocol's ``cmd`` schema accepts [s]."""
MAX_LAND_AFTER_S = 600.0
"""failsafe.land_after_s at most [s]: a vehicle left alone lands within 10 minutes."""
MAX_WAIT_S = 3600.0
"""Every timeout and staleness bound at most [s]."""
MAX_RATE_HZ = 1000.0
MAX_ANGLE_RAD = 100.0
"""|angle| [rad]: any wrap is accepted, a larger value is garbage (as in the protocol)."""
MAX_TURN_RAD_PER_TICK = math.pi
"""|rotation per tick| [rad/tick]: more than half a turn per tick aliases."""
MAX_STEPS = 100_000_000
MAX_SEED = 2**63 - 1
"""Seeds are 0..2**63-1 (what a TOML integer holds, so ``groundstation config`` can print it)."""
MAX_DURATION_S = 86_400.0
ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls")
_ENDPOINT_RE = re.compile(
    r"(?P<proto>[A-Za-z0-9_-]+)/(?P<host>\[[^\]]*\]|[^:/\[\]]*):(?P<port>[0-9]{1,5})(?P<meta>[?#].*)?")
_HOSTNAME_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")


def _interval(lo: float, hi: float, lo_open: bool, hi_open: bool) -> str:
    def num(x: float) -> str:
        return f"{x:g}" if isinstance(x, float) else str(x)

    return f"{'(' if lo_open else '['}{num(lo)}, {num(hi)}{')' if hi_open else ']'}"


def _in_range(path: str, value: float, lo: float, hi: float, unit: str = "", *, lo_open: bool = False,
              hi_open: bool = False, allow_inf: bool = False) -> None:
    """``value`` is a finite number in the interval (``allow_inf``: or +inf); else a ConfigError naming ``path``."""
    if allow_inf and value == math.inf:
        return
    ok = (math.isfinite(value) and (lo < value if lo_open else lo <= value)
          and (value < hi if hi_open else value <= hi))
    if not ok:
        what = "a finite number" if not allow_inf else "a number"
        tail = f" {unit}" if unit else ""
        extra = " or inf" if allow_inf else ""
        raise ConfigError(f"{path}: must be {what} in {_interval(lo, hi, lo_open, hi_open)}{tail}{extra}, "
                          f"got {_short(value)}")


def _int_in(path: str, value: int, lo: int, hi: int, unit: str = "") -> None:
    if not lo <= value <= hi:
        tail = f" {unit}" if unit else ""
        raise ConfigError(f"{path}: must be a whole number in [{lo}, {hi}]{tail}, got {_short(value)}")


def _positions(path: str, values: tuple[float, ...]) -> None:
    for i, v in enumerate(values):
        _in_range(f"{path}[{i}]", v, -MAX_CONFIG_POSITION_M, MAX_CONFIG_POSITION_M, "m")


def check_endpoint(path: str, endpoint: str) -> None:
    """A Zenoh endpoint ``tcp/``, ``udp/`` or ``tls/<host>:<port>`` (host: IPv4, ``[IPv6]`` or a name;
    port 1..65535; Zenoh's ``?``/``#`` metadata allowed after it). Raises ConfigError naming ``path``."""
    like = "an endpoint like 'tcp/127.0.0.1:7447' (tcp/, udp/ or tls/<host>:<port>)"
    m = _ENDPOINT_RE.fullmatch(endpoint)
    if m is None:
        raise ConfigError(f"{path}: must be {like}, got {_short(endpoint)}")
    if m["proto"] not in ENDPOINT_PROTOCOLS:
        raise ConfigError(f"{path}: protocol {m['proto']!r} is not supported (use {' or '.join(ENDPOINT_PROTOCOLS)}), "
                          f"got {_short(endpoint)}")
    port = int(m["port"])
    if not 1 <= port <= 65535:
        raise ConfigError(f"{path}: port must be in 1..65535, got {_short(endpoint)}")
    host = m["host"]
    if host.startswith("["):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise ConfigError(f"{path}: {host} is not an IPv6 address, got {_short(endpoint)}") from None
        return
    if host and all(c.isdigit() or c == "." for c in host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise ConfigError(f"{path}: {host!r} is not an IPv4 address, got {_short(endpoint)}") from None
        return
    if not (0 < len(host) <= 253 and all(_HOSTNAME_LABEL.fullmatch(lab) for lab in host.split("."))):
        raise ConfigError(f"{path}: {host!r} is not a host name or address, got {_short(endpoint)}")


def is_loopback_endpoint(endpoint: str) -> bool:
    """The endpoint's host is a loopback address (127.0.0.0/8, ``[::1]``) or ``localhost``."""
    m = _ENDPOINT_RE.fullmatch(endpoint)
    if m is None:
        return False
    host = m["host"].strip("[]")
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_zenoh_security(z: ZenohSettings) -> None:
    """TLS, user/password, access control and the loopback rule of ``[zenoh]`` (docs/security.md);
    raises ConfigError naming the key. Files are only named here: they are read when a session opens."""
    t = z.tls
    if t.enabled:
        _require(bool(t.root_ca_certificate), "zenoh.tls.root_ca_certificate",
                 "must name the CA certificate (PEM) when zenoh.tls is used", t.root_ca_certificate)
        _require(bool(t.certificate) == bool(t.private_key), "zenoh.tls.private_key" if t.certificate else
                 "zenoh.tls.certificate", "zenoh.tls.certificate and zenoh.tls.private_key go together",
                 t.private_key if t.certificate else t.certificate)
        if t.mutual:
            _require(bool(t.certificate), "zenoh.tls.certificate",
                     "must name this session's certificate (PEM) with zenoh.tls.mutual = true", t.certificate)
        if z.listen:
            _require(bool(t.certificate), "zenoh.tls.certificate",
                     "must name this session's certificate (PEM): it listens on a tls/ endpoint", t.certificate)
    for name in ("listen", "connect"):
        for i, ep in enumerate(getattr(z, name)):
            proto = ep.split("/", 1)[0]
            if proto == "tls":
                _require(t.enabled, f"zenoh.{name}[{i}]", "a tls/ endpoint needs zenoh.tls "
                         "(root_ca_certificate, certificate, private_key)", ep)
            elif t.enabled:
                _require(False, f"zenoh.{name}[{i}]", "with zenoh.tls set, every endpoint must be tls/ "
                         "(this one would carry the bus unencrypted)", ep)
    _require(bool(z.user) == bool(z.password_file), "zenoh.password_file" if z.user else "zenoh.user",
             "zenoh.user and zenoh.password_file go together (the password is read from the file, never "
             "written in the TOML)", z.password_file if z.user else z.user)
    _require(":" not in z.user and z.user.strip() == z.user, "zenoh.user",
             "must not contain ':' or surrounding spaces", z.user)
    a = z.access_control
    if a.enabled:
        _require((t.enabled and t.mutual) or bool(z.users_file), "zenoh.access_control.enabled",
                 "needs mutual TLS (zenoh.tls) or zenoh.users_file: the rules match the identity a session "
                 "authenticated with", a.enabled)
        _require(bool(a.service), "zenoh.access_control.service", "must name the service's identity", a.service)
        _require(not z.batch, "zenoh.batch", "must be false with zenoh.access_control: the router checks the key a "
                 "batch is put on, not its items' keys, so the generated rules allow no batches (docs/protocol.md, "
                 "Batches); every batch would be denied and the vehicles would hold, then land", z.batch)
    seen: dict[str, str] = {}
    for role in ("service", "sim", "operators", "mocap", "observers"):
        for i, ident in enumerate(getattr(a, role)):
            where = f"zenoh.access_control.{role}[{i}]"
            _require(bool(ident) and ident.strip() == ident and ":" not in ident, where,
                     "must be a certificate common name or user name (no ':', no surrounding spaces)", ident)
            seen[ident] = where
    for aid, ident in a.agents.items():
        where = f"zenoh.access_control.agents.{_key_text(aid)}"
        _require(bool(ID_RE.fullmatch(aid)), where, "the key must be an agent id matching [A-Za-z0-9_-]{1,64}", aid)
        _require(isinstance(ident, str) and bool(ident) and ident.strip() == ident and ":" not in ident, where,
                 "must be the identity (certificate common name or user name) that speaks for this agent", ident)
    if z.secured:
        for name in ("multicast_scouting", "gossip_scouting"):
            _require(not getattr(z, name), f"zenoh.{name}", "must be false with TLS, user/password or access "
                     "control: scouting can bypass the node that enforces them", True)
    if not z.allow_insecure_network:
        for i, ep in enumerate(z.listen):
            if is_loopback_endpoint(ep):
                continue
            _require((t.enabled and t.mutual) or bool(z.users_file), f"zenoh.listen[{i}]",
                     "listens beyond loopback without authentication: set zenoh.tls (mutual) or "
                     "zenoh.users_file, or zenoh.allow_insecure_network = true (docs/security.md)", ep)


def _check_finite_everywhere(obj: Any, path: str, allow_inf: frozenset[str]) -> None:
    """Every float anywhere in the config is finite (a key without a range of its own too); ``allow_inf``:
    the key paths where ``inf`` means "off"."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            _check_finite_everywhere(getattr(obj, f.name), f"{path}.{f.name}" if path else f.name, allow_inf)
    elif isinstance(obj, tuple):
        for i, v in enumerate(obj):
            _check_finite_everywhere(v, f"{path}[{i}]", allow_inf)
    elif isinstance(obj, float) and not math.isfinite(obj) and not (obj == math.inf and path in allow_inf):
        raise ConfigError(f"{path}: must be a finite number, got {obj!r}")


def check_ranges(cfg: Config) -> Config:
    """Every numeric key finite and within its bounds, and the keys consistent with each other
    (docs/config.md lists the ranges); raises ConfigError naming the key."""
    _in_range("dt_s", cfg.dt_s, DT_MIN_S, DT_MAX_S, "s")
    for name in ("listen", "connect"):
        for i, ep in enumerate(getattr(cfg.zenoh, name)):
            check_endpoint(f"zenoh.{name}[{i}]", ep)
    s = cfg.service
    if s.rate_hz != 0:
        _in_range("service.rate_hz", s.rate_hz, 0.0, MAX_RATE_HZ, "Hz (0: 1/dt_s)", lo_open=True)
    _in_range("service.stale_after_s", s.stale_after_s, 0.0, MAX_WAIT_S, "s", lo_open=True)
    _in_range("service.drop_after_s", s.drop_after_s, 0.0, MAX_WAIT_S, "s", lo_open=True)
    _in_range("service.lockstep_timeout_s", s.lockstep_timeout_s, 0.0, MAX_LAND_AFTER_S, "s", lo_open=True)
    _in_range("service.cmd_ttl_s", s.cmd_ttl_s, CMD_TTL_MIN_S, CMD_TTL_MAX_S,
              "s (what the protocol's cmd.ttl_s accepts)")
    period_s = 1.0 / cfg.rate_hz
    _require(s.cmd_ttl_s >= period_s, "service.cmd_ttl_s",
             f"must be at least one command period, {period_s:g} s (1 / {'service.rate_hz' if s.rate_hz else 'dt_s'}),"
             " or every command expires before the next one", s.cmd_ttl_s)
    _in_range("failsafe.land_after_s", cfg.failsafe.land_after_s, 0.0, MAX_LAND_AFTER_S, "s", lo_open=True)
    _require(s.stale_after_s >= cfg.dt_s, "service.stale_after_s",
             f"must be at least one tick, dt_s = {cfg.dt_s:g} s (odometry comes once a tick), or every agent is "
             "held between two", s.stale_after_s)
    _require(s.drop_after_s >= s.stale_after_s, "service.drop_after_s",
             f"must be at least service.stale_after_s = {s.stale_after_s:g} s (an agent leaves its team only after "
             "its data went stale)", s.drop_after_s)
    _in_range("failsafe.service_lost_after_s", cfg.failsafe.service_lost_after_s, 0.0, cfg.failsafe.land_after_s,
              "s (at most failsafe.land_after_s)", lo_open=True)
    _in_range("service.ranges_lost_hold_s", cfg.service.ranges_lost_hold_s, 0.0, MAX_WAIT_S, "s (0: never)")
    _in_range("service.search_yaw_rate_rad_s", cfg.service.search_yaw_rate_rad_s, -math.pi, math.pi,
              "rad/s (0: a plain hold)")
    _require(cfg.service.on_agent_lost in ("respace", "hold"), "service.on_agent_lost", "must be 'respace' or 'hold'",
             cfg.service.on_agent_lost)
    _in_range("failsafe.land_below_battery_pct", cfg.failsafe.land_below_battery_pct, 0.0, 100.0, "% (0: off)")
    _require(1 <= s.shards <= 1024, "service.shards", "must be an integer in [1, 1024]", s.shards)
    _require(0 <= s.shard < s.shards, "service.shard", f"must be in [0, service.shards - 1 = {s.shards - 1}]", s.shard)
    e = cfg.estimator
    _in_range("estimator.excitation_threshold_m2", e.excitation_threshold_m2, 0.0, 1e12, "m^2")
    _in_range("estimator.min_baseline_m", e.min_baseline_m, 0.0, MAX_CONFIG_POSITION_M, "m")
    info = e.initial_information
    for i, v in enumerate(info if isinstance(info, tuple) else ((info,),)):
        for j, x in enumerate(v):
            where = f"estimator.initial_information[{i}][{j}]" if isinstance(info, tuple) else \
                "estimator.initial_information"
            _in_range(where, x, -1e12, 1e12)
    w = e.window
    _int_in("estimator.window.window_ticks", w.window_ticks, 2, 10_000, "ticks")
    _int_in("estimator.window.iterations", w.iterations, 1, 1000)
    _in_range("estimator.window.sigma_m", w.sigma_m, 0.0, 1e3, "m", lo_open=True)
    _in_range("estimator.window.sigma_v_mps", w.sigma_v_mps, 0.0, MAX_CONFIG_SPEED_MPS, "m/s", lo_open=True)
    _in_range("estimator.window.jump_gate", w.jump_gate, 0.0, 1e9, lo_open=True)
    _in_range("estimator.window.jump_min_m", w.jump_min_m, 0.0, MAX_CONFIG_POSITION_M, "m")
    _in_range("estimator.window.ambiguity_chi2", w.ambiguity_chi2, 0.0, 1e9, lo_open=True)
    _in_range("estimator.window.excitation_threshold_m2", w.excitation_threshold_m2, 0.0, 1e12, "1/m^2")
    c = cfg.controller
    _in_range("controller.radius_m", c.radius_m, 0.0, MAX_CONFIG_POSITION_M, "m", lo_open=True)
    _in_range("controller.omega_rad_per_tick", c.omega_rad_per_tick, -MAX_TURN_RAD_PER_TICK, MAX_TURN_RAD_PER_TICK,
              "rad/tick")
    _in_range("controller.phase_rad", c.phase_rad, -MAX_ANGLE_RAD, MAX_ANGLE_RAD, "rad")
    _in_range("controller.max_step_m", c.max_step_m, 0.0, MAX_CONFIG_POSITION_M, "m per tick", lo_open=True,
              allow_inf=True)
    _in_range("controller.excitation_boost_rad_per_tick", c.excitation_boost_rad_per_tick, -MAX_TURN_RAD_PER_TICK,
              MAX_TURN_RAD_PER_TICK, "rad/tick")
    _in_range("controller.command_latency_s", c.command_latency_s, 0.0, 60.0, "s")
    _in_range("controller.response_lag_s", c.response_lag_s, 0.0, 60.0, "s")
    lim = cfg.limits
    for name in ("max_axis_speed_mps", "max_horizontal_speed_mps", "max_vertical_speed_mps"):
        _in_range(f"limits.{name}", getattr(lim, name), 0.0, MAX_CONFIG_SPEED_MPS, "m/s", lo_open=True)
    _positions("limits.geofence_min_m", lim.geofence_min_m)
    _positions("limits.geofence_max_m", lim.geofence_max_m)
    sim = cfg.sim
    _int_in("sim.steps", sim.steps, 0, MAX_STEPS, "ticks")
    _int_in("sim.seed", sim.seed, 0, MAX_SEED)
    _in_range("sim.range_noise_m", sim.range_noise_m, 0.0, 1e3, "m")
    _in_range("sim.response_lag_s", sim.response_lag_s, 0.0, 60.0, "s")
    _in_range("sim.max_axis_speed_mps", sim.max_axis_speed_mps, 0.0, MAX_CONFIG_SPEED_MPS, "m/s", lo_open=True)
    _int_in("sim.substeps", sim.substeps, 1, 1000)
    f = cfg.flight
    for name in ("connect_timeout_s", "preflight_timeout_s", "takeoff_timeout_s", "land_timeout_s"):
        _in_range(f"flight.{name}", getattr(f, name), 0.0, MAX_WAIT_S, "s", lo_open=True)
    _in_range("flight.duration_s", f.duration_s, 0.0, MAX_DURATION_S, "s (0: until Ctrl-C)")
    schemes = {ln.id: ln.uri.split("://", 1)[0] for ln in cfg.links}
    for i, a in enumerate(cfg.agents):
        _positions(f"agents[{i}].initial_position_m", a.initial_position_m)
        if schemes.get(a.link) == "sitl":
            for k in range(2):
                _require(lim.geofence_min_m[k] <= a.initial_position_m[k] <= lim.geofence_max_m[k],
                         f"agents[{i}].initial_position_m[{k}]", "must lie inside the geofence (limits.geofence_*_m)",
                         a.initial_position_m[k])
        _positions(f"agents[{i}].frame.origin_m", a.frame.origin_m)
        _in_range(f"agents[{i}].frame.yaw_rad", a.frame.yaw_rad, -MAX_ANGLE_RAD, MAX_ANGLE_RAD, "rad")
        for name, v in dataclasses.asdict(a.limits).items():
            if v is not None:
                _in_range(f"agents[{i}].limits.{name}", v, 0.0, MAX_CONFIG_SPEED_MPS, "m/s", lo_open=True)
    for i, t in enumerate(cfg.targets):
        _positions(f"targets[{i}].initial_estimate_m", t.initial_estimate_m)
        m = t.motion
        where = f"targets[{i}].motion"
        _positions(f"{where}.initial_m", m.initial_m)
        _in_range(f"{where}.drift_m", m.drift_m, -100.0, 100.0, "m per tick")
        _in_range(f"{where}.drift_rad_per_tick", m.drift_rad_per_tick, -MAX_TURN_RAD_PER_TICK, MAX_TURN_RAD_PER_TICK,
                  "rad/tick")
        _in_range(f"{where}.jump_m", m.jump_m, -MAX_CONFIG_POSITION_M, MAX_CONFIG_POSITION_M, "m")
        _int_in(f"{where}.first_jump_tick", m.first_jump_tick, 0, MAX_STEPS, "ticks")
        _int_in(f"{where}.min_gap_ticks", m.min_gap_ticks, 1, MAX_STEPS, "ticks")
        _in_range(f"{where}.extra_gap_mean_ticks", m.extra_gap_mean_ticks, 0.0, float(MAX_STEPS), "ticks")
    _check_finite_everywhere(cfg, "", frozenset({"controller.max_step_m"}))
    return cfg


def check(cfg: Config) -> Config:
    """Cross-field validation; raises ConfigError naming the key."""
    _require(math.isfinite(cfg.dt_s) and cfg.dt_s > 0, "dt_s", "must be a positive number of seconds", cfg.dt_s)
    z = cfg.zenoh
    _require(z.mode in ("peer", "client"), "zenoh.mode", "must be 'peer' or 'client'", z.mode)
    _require(bool(ID_RE.fullmatch(z.prefix)), "zenoh.prefix", "must match [A-Za-z0-9_-]+", z.prefix)
    for name in ("listen", "connect"):
        for i, ep in enumerate(getattr(z, name)):
            _require("/" in ep, f"zenoh.{name}[{i}]", "must be an endpoint like 'tcp/127.0.0.1:7447'", ep)
            check_endpoint(f"zenoh.{name}[{i}]", ep)
    check_zenoh_security(z)
    s = cfg.service
    _require(s.mode in ("lockstep", "realtime"), "service.mode", "must be 'lockstep' or 'realtime'", s.mode)
    for name in ("stale_after_s", "cmd_ttl_s", "drop_after_s", "lockstep_timeout_s"):
        v = getattr(s, name)
        _require(math.isfinite(v) and v > 0, f"service.{name}", "must be > 0", v)
    _require(s.cmd_ttl_s <= 10.0, "service.cmd_ttl_s", "must be at most 10 s", s.cmd_ttl_s)
    _require(math.isfinite(s.rate_hz) and s.rate_hz >= 0, "service.rate_hz", "must be >= 0 (0: 1/dt_s)", s.rate_hz)
    e = cfg.estimator
    _require(e.kind in ESTIMATORS, "estimator.kind", f"must be one of {list(ESTIMATORS)}", e.kind)
    w = e.window
    _require(w.window_ticks >= 2, "estimator.window.window_ticks", "must be >= 2", w.window_ticks)
    for name in ("sigma_m", "sigma_v_mps", "jump_gate", "ambiguity_chi2"):
        v = getattr(w, name)
        _require(math.isfinite(v) and v > 0, f"estimator.window.{name}", "must be > 0", v)
    _require(w.iterations >= 1, "estimator.window.iterations", "must be >= 1", w.iterations)
    _require(0 < e.gamma1 <= 1, "estimator.gamma1", "must be in (0, 1]", e.gamma1)
    _require(0 < e.gamma2 <= 1, "estimator.gamma2", "must be in (0, 1]", e.gamma2)
    _require(e.excitation_threshold_m2 >= 0, "estimator.excitation_threshold_m2", "must be >= 0",
             e.excitation_threshold_m2)
    try:
        import numpy as np

        with np.errstate(all="ignore"):  # inf * 0 in the identity: refused below, not warned about
            info0 = e.information0()
            ok = bool(np.all(np.isfinite(info0)) and np.allclose(info0, info0.T)
                      and np.linalg.eigvalsh(info0)[0] >= 0)
    except Exception:  # noqa: BLE001
        ok = False
    _require(ok, "estimator.initial_information", "must be a number >= 0 or a symmetric PSD 2x2 array",
             e.initial_information)
    c = cfg.controller
    _require(-2 < c.alpha < 0, "controller.alpha", "must be in (-2, 0) for the loop to converge", c.alpha)
    _require(c.radius_m > 0, "controller.radius_m", "must be > 0", c.radius_m)
    _require(c.max_step_m > 0, "controller.max_step_m", "must be > 0 (inf disables it)", c.max_step_m)
    if c.lag_from_velocity:
        _require(c.command_latency_s < cfg.dt_s, "controller.command_latency_s", "must be below dt_s with "
                 "controller.lag_from_velocity (the last command covers the latency; the measured velocity the lag)",
                 c.command_latency_s)
    else:
        _require(c.command_latency_s + c.response_lag_s < cfg.dt_s, "controller.command_latency_s",
                 "plus controller.response_lag_s must be below dt_s (the predictive controller predicts the agents "
                 "with their last command only)", c.command_latency_s + c.response_lag_s)
    lim = cfg.limits
    for name in ("max_axis_speed_mps", "max_horizontal_speed_mps", "max_vertical_speed_mps"):
        v = getattr(lim, name)
        _require(v > 0 and math.isfinite(v), f"limits.{name}", "must be a positive finite speed", v)
    for i in range(3):
        _require(lim.geofence_min_m[i] < lim.geofence_max_m[i], f"limits.geofence_min_m[{i}]",
                 "must be below limits.geofence_max_m", lim.geofence_min_m[i])
    _require(lim.geofence_min_m[2] <= lim.altitude_m <= lim.geofence_max_m[2], "limits.altitude_m",
             "must lie inside the geofence's z range", lim.altitude_m)
    if lim.geofence_polygon_m:
        from groundstation.core.swarm_safety import polygon_ok

        why = polygon_ok(lim.geofence_polygon_m)
        _require(why is None, "limits.geofence_polygon_m", f"must be a simple polygon of [x, y] vertices ({why})",
                 lim.geofence_polygon_m)
        for k, (x, y) in enumerate(lim.geofence_polygon_m):
            _positions(f"limits.geofence_polygon_m[{k}]", (x, y, 0.0))
    _in_range("limits.min_separation_m", lim.min_separation_m, 0.0, 100.0, "m")
    _in_range("limits.max_accel_mps2", lim.max_accel_mps2, 0.0, 1000.0, "m/s^2 (0: off)")
    _require(cfg.failsafe.land_after_s > 0, "failsafe.land_after_s", "must be > 0", cfg.failsafe.land_after_s)
    sim = cfg.sim
    _require(sim.steps >= 0, "sim.steps", "must be >= 0", sim.steps)
    _require(sim.range_noise_m >= 0, "sim.range_noise_m", "must be >= 0", sim.range_noise_m)
    _require(0 <= sim.dropout_probability <= 1, "sim.dropout_probability", "must be in [0, 1]",
             sim.dropout_probability)
    _require(sim.response_lag_s >= 0, "sim.response_lag_s", "must be >= 0", sim.response_lag_s)
    _require(sim.max_axis_speed_mps > 0, "sim.max_axis_speed_mps", "must be > 0", sim.max_axis_speed_mps)
    _require(sim.substeps >= 1, "sim.substeps", "must be >= 1", sim.substeps)

    link_ids: set[str] = set()
    for i, ln in enumerate(cfg.links):
        _require(bool(ID_RE.fullmatch(ln.id)), f"links[{i}].id", "must match [A-Za-z0-9_-]{1,64}", ln.id)
        _require(ln.id not in link_ids, f"links[{i}].id", "is a duplicate", ln.id)
        link_ids.add(ln.id)
        _require("://" in ln.uri, f"links[{i}].uri", "must be a URI like 'sitl://' or 'tello://192.168.10.1'",
                 ln.uri)
    f = cfg.flight
    _require(f.on_failure in ("abort", "continue"), "flight.on_failure", "must be 'abort' or 'continue'",
             f.on_failure)
    for name in ("connect_timeout_s", "preflight_timeout_s", "takeoff_timeout_s", "land_timeout_s"):
        v = getattr(f, name)
        _require(math.isfinite(v) and v > 0, f"flight.{name}", "must be > 0", v)
    _require(math.isfinite(f.duration_s) and f.duration_s >= 0, "flight.duration_s", "must be >= 0 (0: until Ctrl-C)",
             f.duration_s)
    seen: set[str] = set()
    for i, a in enumerate(cfg.agents):
        _require(bool(ID_RE.fullmatch(a.id)), f"agents[{i}].id", "must match [A-Za-z0-9_-]{1,64}", a.id)
        _require(a.id not in seen, f"agents[{i}].id", "is a duplicate", a.id)
        seen.add(a.id)
        _require(a.link in link_ids, f"agents[{i}].link", f"names no [[links]] id (have {sorted(link_ids)})", a.link)
        for name, v in dataclasses.asdict(a.limits).items():
            if v is not None:
                _require(math.isfinite(v) and v > 0, f"agents[{i}].limits.{name}", "must be a positive finite speed", v)
    tseen: set[str] = set()
    member: dict[str, str] = {}
    for i, t in enumerate(cfg.targets):
        _require(bool(ID_RE.fullmatch(t.id)), f"targets[{i}].id", "must match [A-Za-z0-9_-]{1,64}", t.id)
        _require(t.id not in tseen, f"targets[{i}].id", "is a duplicate", t.id)
        tseen.add(t.id)
        for j, aid in enumerate(t.agents):
            _require(aid in seen, f"targets[{i}].agents[{j}]", "names no agent in [[agents]]", aid)
            _require(aid not in member, f"targets[{i}].agents[{j}]",
                     f"is already in the team of target {member.get(aid)!r}", aid)
            member[aid] = t.id
        m = t.motion
        _require(m.gap_distribution in GAP_DISTRIBUTIONS, f"targets[{i}].motion.gap_distribution",
                 f"must be one of {list(GAP_DISTRIBUTIONS)}", m.gap_distribution)
        _require(m.min_gap_ticks >= 1, f"targets[{i}].motion.min_gap_ticks", "must be >= 1", m.min_gap_ticks)
        _require(m.extra_gap_mean_ticks >= 0, f"targets[{i}].motion.extra_gap_mean_ticks", "must be >= 0",
                 m.extra_gap_mean_ticks)
    _require(len(cfg.targets) > 0, "targets", "at least one [[targets]] entry is needed", [])
    return check_ranges(cfg)


def from_dict(data: dict[str, Any]) -> Config:
    """A config from a parsed TOML document; keys absent take the paper defaults (agents and
    targets only if neither is given)."""
    base = paper_scenario()
    for i, a in enumerate(data.get("agents", []) if isinstance(data.get("agents"), list) else []):
        for old, use in (("driver", "`link`, the id of a [[links]] entry (the SITL world is link 'sitl')"),
                         ("options", "`vehicle`, the options of the vehicle on its link")):
            if isinstance(a, dict) and old in a:
                raise ConfigError(f"agents[{i}].{old}: removed in driver contract v2; use {use} (see docs/config.md)")
    cfg = _build(Config, data, "")
    if "agents" not in data and "targets" not in data:
        cfg = cfg.replace(agents=base.agents, targets=base.targets)
    return check(cfg)


def load(path: str | Path) -> Config:
    """Read and validate a TOML config file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config file {str(p)!r}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {str(p)!r} is not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {str(p)!r} is not valid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"config file {str(p)!r} is not valid TOML: nested too deeply") from None
    try:
        return from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"config error in {str(p)!r}: {exc}") from None
