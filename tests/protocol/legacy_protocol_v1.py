"""FROZEN: the hand-written validator of the bus contract v1 as it was before the msgspec structs (issue 10),
kept unchanged as the reference that tests/protocol/test_schema.py compares the new decoder with: every
payload it rejected must still be rejected, with the same reason and message, and what it accepted must
decode to the same dict. Do not edit (except to fix the reference itself, saying why).

The bus contract, version 1: key expressions and JSON payloads. Pure, no I/O.

This module knows nothing of Zenoh: it builds key expressions, encodes message
dicts to bytes and decodes/validates bytes to dicts. :mod:`groundstation.bus`
is the only module that imports zenoh. ``docs/protocol.md`` is the human copy
of this contract; keep the two in step.

Every payload is a UTF-8 JSON object with ``"v": 1``, a timestamp ``t``
[s, the sender's clock] and a per-sender sequence number ``seq``. Units are SI,
angles radians, positions in the common ``world`` frame (x east, y north, z up).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 16 * 1024
MAX_ID_LEN = 64
ID_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")  # always used with fullmatch
# Coordinates beyond this are certainly garbage (an SI-unit swarm spans metres to kilometres).
MAX_ABS_POSITION_M = 1.0e6
MAX_ABS_SPEED_MPS = 1.0e3
MAX_RANGE_M = 1.0e5
LANDED_STATES = ("on_ground", "taking_off", "in_air", "landing", "unknown")
"""A vehicle's landed state as it reports it (status ``landed_state``)."""
AUTHORITIES = ("ours", "pilot", "none")
"""Who controls the vehicle (status ``authority``): this ground station, a pilot (RC), or nobody."""
CONTROL_ACTIONS = ("hold", "resume", "land", "emergency_stop", "takeoff", "start")
"""An operator's requests (``control.action``). The driver hosts answer ``hold``, ``resume``, ``land`` and
``emergency_stop`` (they act on vehicles); an operator-driven ``groundstation fly`` answers ``takeoff`` and
``start`` (phases of the flight); the service answers ``resume`` and ``start`` when
``service.on_agent_lost = "hold"`` (a team held for a lost agent flies again). docs/protocol.md."""


class ProtocolError(ValueError):
    """A payload or key that breaks the contract. ``reason`` is a short stable tag for counting."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# --------------------------------------------------------------------------- keys


@dataclass(frozen=True)
class Keys:
    """Key expressions under a configurable prefix (default ``gs``)."""

    prefix: str = "gs"

    def odom(self, agent: str) -> str:
        return f"{self.prefix}/agent/{agent}/odom"

    def range(self, agent: str, target: str) -> str:
        return f"{self.prefix}/agent/{agent}/range/{target}"

    def status(self, agent: str) -> str:
        return f"{self.prefix}/agent/{agent}/status"

    def cmd(self, agent: str) -> str:
        return f"{self.prefix}/agent/{agent}/cmd"

    def estimate(self, target: str) -> str:
        return f"{self.prefix}/target/{target}/estimate"

    def vrange(self, agent: str, target: str) -> str:
        """An agent's range to a virtual target, computed and published by the service."""
        return f"{self.prefix}/agent/{agent}/vrange/{target}"

    def target_truth(self, target: str) -> str:
        """A virtual target's true position, published by the service."""
        return f"{self.prefix}/target/{target}/truth"

    def clock(self) -> str:
        return f"{self.prefix}/clock"

    def tick_done(self) -> str:
        return f"{self.prefix}/service/tick_done"

    def truth(self) -> str:
        return f"{self.prefix}/sim/truth"

    def event(self) -> str:
        return f"{self.prefix}/event"

    def alive_agent(self, agent: str) -> str:
        return f"{self.prefix}/alive/agent/{agent}"

    def alive_service(self) -> str:
        return f"{self.prefix}/alive/service"

    def alive_sim(self) -> str:
        return f"{self.prefix}/alive/sim"

    def control(self) -> str:
        """An operator's request (hold, resume, land, emergency stop) to every driver host."""
        return f"{self.prefix}/control/request"

    def control_ack(self) -> str:
        """A driver host's answer to an operator's request."""
        return f"{self.prefix}/control/ack"

    # wildcards
    def all_agents(self) -> str:
        return f"{self.prefix}/agent/**"

    def all_estimates(self) -> str:
        return f"{self.prefix}/target/*/estimate"

    def all_target_truths(self) -> str:
        return f"{self.prefix}/target/*/truth"

    def all_vranges(self) -> str:
        return f"{self.prefix}/agent/*/vrange/*"

    def all_alive_agents(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    def classify(self, key: str) -> tuple[str, dict[str, str]]:
        """Split a concrete key into (kind, ids). Raises ProtocolError for keys outside the contract.

        kinds: odom, range, vrange, status, cmd, estimate, target_truth, clock, tick_done, truth,
        event, control, control_ack, alive_agent, alive_service, alive_sim.
        """
        pre = self.prefix + "/"
        if not key.startswith(pre):
            raise ProtocolError("bad_key", f"key {key!r} is not under prefix {self.prefix!r}")
        parts = key[len(pre) :].split("/")
        fixed = {
            ("clock",): "clock",
            ("service", "tick_done"): "tick_done",
            ("sim", "truth"): "truth",
            ("event",): "event",
            ("alive", "service"): "alive_service",
            ("alive", "sim"): "alive_sim",
            ("control", "request"): "control",
            ("control", "ack"): "control_ack",
        }
        if tuple(parts) in fixed:
            return fixed[tuple(parts)], {}
        if len(parts) >= 3 and parts[0] == "agent":
            agent = parts[1]
            check_id(agent, "agent id in key " + repr(key))
            if len(parts) == 3 and parts[2] in ("odom", "status", "cmd"):
                return parts[2], {"agent": agent}
            if len(parts) == 4 and parts[2] in ("range", "vrange"):
                check_id(parts[3], "target id in key " + repr(key))
                return parts[2], {"agent": agent, "target": parts[3]}
        if len(parts) == 3 and parts[0] == "target" and parts[2] in ("estimate", "truth"):
            check_id(parts[1], "target id in key " + repr(key))
            return ("estimate" if parts[2] == "estimate" else "target_truth"), {"target": parts[1]}
        if len(parts) == 3 and parts[:2] == ["alive", "agent"]:
            check_id(parts[2], "agent id in key " + repr(key))
            return "alive_agent", {"agent": parts[2]}
        raise ProtocolError("bad_key", f"key {key!r} is not part of the v{SCHEMA_VERSION} contract")


def check_id(value: object, where: str) -> str:
    """An agent or target id: ``[A-Za-z0-9_-]{1,64}``."""
    if not isinstance(value, str) or not ID_RE.fullmatch(value):
        raise ProtocolError("bad_id", f"{where}: {value!r} is not an id matching [A-Za-z0-9_-]{{1,{MAX_ID_LEN}}}")
    return value


# --------------------------------------------------------------------------- field checks

Check = Callable[[str, Any], Any]


def _number(lo: float, hi: float) -> Check:
    def check(name: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProtocolError("bad_type", f"field {name!r} must be a number, got {type(value).__name__}")
        try:
            f = float(value)
        except OverflowError:
            raise ProtocolError("out_of_range", f"field {name!r} is an integer too large for a number") from None
        if not math.isfinite(f):
            raise ProtocolError("not_finite", f"field {name!r} is {value!r}")
        if not lo <= f <= hi:
            raise ProtocolError("out_of_range", f"field {name!r} = {f} is outside [{lo}, {hi}]")
        return f

    return check


def _optional(inner: Check) -> Check:
    def check(name: str, value: Any) -> Any:
        return None if value is None else inner(name, value)

    return check


def _integer(lo: int, hi: int) -> Check:
    def check(name: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProtocolError("bad_type", f"field {name!r} must be an integer, got {type(value).__name__}")
        if not lo <= value <= hi:
            raise ProtocolError("out_of_range", f"field {name!r} = {value} is outside [{lo}, {hi}]")
        return value

    return check


def _boolean(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ProtocolError("bad_type", f"field {name!r} must be true or false, got {type(value).__name__}")
    return value


def _string(max_len: int = 64) -> Check:
    def check(name: str, value: Any) -> str:
        if not isinstance(value, str):
            raise ProtocolError("bad_type", f"field {name!r} must be a string, got {type(value).__name__}")
        if len(value) > max_len:
            raise ProtocolError("out_of_range", f"field {name!r} is longer than {max_len} characters")
        return value

    return check


def _choice(*allowed: str) -> Check:
    def check(name: str, value: Any) -> str:
        if value not in allowed:
            raise ProtocolError("bad_value", f"field {name!r} = {value!r} is not one of {list(allowed)}")
        return value

    return check


def _id(name: str, value: Any) -> str:
    return check_id(value, f"field {name!r}")


def _id_list(max_len: int = 1024) -> Check:
    def check(name: str, value: Any) -> list[str]:
        if not isinstance(value, list) or len(value) > max_len:
            raise ProtocolError("bad_type", f"field {name!r} must be a list of at most {max_len} ids")
        return [check_id(v, f"field {name!r}[{i}]") for i, v in enumerate(value)]

    return check


def _id_lists(max_items: int = 1024) -> Check:
    lists = _id_list()

    def check(name: str, value: Any) -> dict[str, list[str]]:
        if not isinstance(value, dict) or len(value) > max_items:
            raise ProtocolError("bad_type", f"field {name!r} must be an object of at most {max_items} entries")
        return {check_id(k, f"field {name!r} key"): lists(f"{name}.{k}", v) for k, v in value.items()}

    return check


def _matrix2(name: str, value: Any) -> list[list[float]]:
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(r, list) and len(r) == 2 for r in value)):
        raise ProtocolError("bad_type", f"field {name!r} must be a 2x2 list of numbers")
    num = _number(-1e12, 1e12)
    return [[num(f"{name}[{i}][{j}]", value[i][j]) for j in range(2)] for i in range(2)]


def _point_map(max_items: int = 1024, with_z: bool = False) -> Check:
    pos = _number(-MAX_ABS_POSITION_M, MAX_ABS_POSITION_M)

    def check(name: str, value: Any) -> dict[str, dict[str, float]]:
        if not isinstance(value, dict) or len(value) > max_items:
            raise ProtocolError("bad_type", f"field {name!r} must be an object of at most {max_items} entries")
        out: dict[str, dict[str, float]] = {}
        for ident, point in value.items():
            check_id(ident, f"field {name!r} key")
            if not isinstance(point, dict):
                raise ProtocolError("bad_type", f"field {name}.{ident} must be an object")
            axes = ("x", "y", "z") if with_z else ("x", "y")
            for a in axes:
                if a not in point:
                    raise ProtocolError("missing_field", f"field {name}.{ident}.{a} is missing")
            out[ident] = {a: pos(f"{name}.{ident}.{a}", point[a]) for a in axes}
        return out

    return check


_POS = _number(-MAX_ABS_POSITION_M, MAX_ABS_POSITION_M)
_SPEED = _number(-MAX_ABS_SPEED_MPS, MAX_ABS_SPEED_MPS)
_ANGLE = _number(-100.0, 100.0)  # radians; any wrap is accepted, a huge value is garbage
_TIME = _number(-1e12, 1e12)
_SEQ = _integer(0, 2**63 - 1)
_TICK = _integer(0, 2**53)

# name -> (check, required)
Schema = Mapping[str, tuple[Check, bool]]

_COMMON: dict[str, tuple[Check, bool]] = {"v": (_integer(0, 2**31), True), "t": (_TIME, True), "seq": (_SEQ, True)}

SCHEMAS: dict[str, Schema] = {
    "odom": {
        **_COMMON,
        "x": (_POS, True),
        "y": (_POS, True),
        "z": (_POS, True),
        "yaw": (_ANGLE, True),
        "vx": (_SPEED, True),
        "vy": (_SPEED, True),
        "vz": (_SPEED, True),
        "frame": (_choice("world"), False),
        "tick": (_TICK, False),
        # position quality (optional, v1-compatible additions of contract v2)
        "pos_sigma_m": (_optional(_number(0.0, MAX_RANGE_M)), False),
        "pos_source": (_string(32), False),
    },
    "range": {
        **_COMMON,
        "range_m": (_number(0.0, MAX_RANGE_M), True),
        "sigma_m": (_number(0.0, MAX_RANGE_M), True),
        "tick": (_TICK, False),
    },
    # a range to a virtual target, computed by the service from the agent's odometry: t is the
    # odometry sample's (the agent's clock), tick the virtual target's tick whose position was used
    # (in lockstep: the odometry's tick); virtual is always true
    "vrange": {
        **_COMMON,
        "range_m": (_number(0.0, MAX_RANGE_M), True),
        "sigma_m": (_number(0.0, MAX_RANGE_M), True),
        "virtual": (_boolean, True),
        "tick": (_TICK, False),
    },
    "status": {
        **_COMMON,
        "armed": (_boolean, True),
        "flying": (_boolean, True),
        "battery_pct": (_optional(_number(0.0, 100.0)), False),
        "mode": (_string(), True),
        "link_ok": (_boolean, True),
        "holding": (_boolean, False),
        "target": (_optional(_id), False),
        "detail": (_string(256), False),
        # driver contract v2 (optional, v1-compatible additions)
        "landed_state": (_choice(*LANDED_STATES), False),
        "authority": (_choice(*AUTHORITIES), False),
        "preflight": (_string(256), False),
    },
    "cmd": {
        **_COMMON,
        "mode": (_choice("velocity", "hold", "land"), True),
        "vx": (_SPEED, True),
        "vy": (_SPEED, True),
        "vz": (_SPEED, True),
        "yaw": (_optional(_ANGLE), True),
        "ttl_s": (_number(1e-3, 10.0), True),
        "tick": (_TICK, False),
    },
    "estimate": {
        **_COMMON,
        "x": (_POS, True),
        "y": (_POS, True),
        "cov": (_matrix2, True),
        "min_info_eig": (_number(0.0, 1e12), True),
        "health": (_choice("ok", "unexcited", "no_baseline", "no_data", "ambiguous"), True),
        "agents": (_id_list(), True),
        "team": (_id_list(), False),
        "tick": (_TICK, False),
        "estimator": (_string(), False),
    },
    "clock": {
        **_COMMON,
        "tick": (_TICK, True),
        "dt_s": (_number(1e-6, 3600.0), True),
        "agents": (_id_list(), True),
        "ranges": (_id_lists(), False),
        "parts": (_integer(1, 1024), False),  # (optional, added within v1 for worlds too large for one message)
    },
    "tick_done": {**_COMMON, "tick": (_TICK, True), "agents": (_id_list(), False),
                  "teams": (_id_list(), False),  # (optional, added within v1 for sharded services)
                  "parts": (_integer(1, 1024), False)},  # (optional, added within v1 for > 1024 agents)
    "truth": {
        **_COMMON,
        "tick": (_TICK, True),
        "targets": (_point_map(), True),
        "agents": (_point_map(with_z=True), True),
        "jumped": (_id_list(), True),
        "parts": (_integer(1, 1024), False),  # (optional, added within v1 for worlds too large for one message)
    },
    # a virtual target's true position s(tick), published by the service every step; jumped: the
    # displacement of this tick includes a jump (the paper's k_m); last_jump_tick: the latest k_m <= tick
    # (real-time steps can skip a tick, this still names its jump)
    "target_truth": {
        **_COMMON,
        "tick": (_TICK, True),
        "x": (_POS, True),
        "y": (_POS, True),
        "jumped": (_boolean, True),
        "virtual": (_boolean, True),
        "last_jump_tick": (_TICK, False),
    },
    # a human-readable event; code, agent, target: optional (added within v1) so that a program can act on it
    # (the service's codes: EVENT_CODES)
    "event": {
        **_COMMON,
        "level": (_choice("info", "warning", "error"), True),
        "source": (_string(), True),
        "text": (_string(512), True),
        "tick": (_TICK, False),
        "code": (_string(), False),
        "agent": (_id, False),
        "target": (_id, False),
    },
    "control": {
        **_COMMON,
        "id": (_string(), True),
        "action": (_choice(*CONTROL_ACTIONS), True),
        "agents": (_id_list(), False),
        "reason": (_string(256), False),
    },
    "control_ack": {
        **_COMMON,
        "id": (_string(), True),
        "action": (_choice(*CONTROL_ACTIONS), True),
        "source": (_string(), True),
        "ok": (_boolean, True),
        "agents": (_id_list(), True),
        "detail": (_string(512), True),
    },
}


EVENT_CODES: dict[str, str] = {
    "agent_appeared": "an agent not in the config sent its first message (or liveliness token)",
    "agent_joined": "an agent joined the team of a target (``target``)",
    "agent_left": "an agent left its team (liveliness token gone, or silent for service.drop_after_s)",
    "target_jumped": "a virtual target's true displacement at ``tick`` includes a jump (the paper's k_m)",
    "jump_detected": "the estimator of a target detected a jump in its ranges",
    "estimate_ambiguous": "two mirror-image positions fit the ranges: the formation turns faster",
    "estimate_unexcited": "one axis of the target is unobserved: the formation turns faster",
    "estimate_no_baseline": "no two agents with ranges apart: the formation turns faster",
    "target_reacquired": "the target is observed again after one of the three above",
    "failsafe_hold": "an agent's odometry is stale: the service commands it to hold",
    "failsafe_resume": "an agent on hold sends fresh odometry again and is flown again",
    "failsafe_land": "the service stops: it commands every agent it has heard from to hold, then land",
    "lockstep_timeout": "a lockstep tick's observations did not all arrive in service.lockstep_timeout_s",
    # a driver host's failsafe actions (source "drivers", ``agent`` the vehicle; docs/safety.md)
    "failsafe_expired": "a driver host: the agent's last command expired with no fresh one: the vehicle holds",
    "failsafe_service_lost": "a driver host: the service is lost (its liveliness token is gone, or its commands "
                             "stopped for failsafe.service_lost_after_s): the vehicle holds, and lands "
                             "failsafe.land_after_s later unless an operator resumes",
    "failsafe_service_back": "a driver host: the service's liveliness token is back: its commands are not flown "
                             "until an operator resumes",
    "operator_resume": "a driver host: an operator resumed flight (after an operator hold or a loss of the service)",
    "failsafe_ranges_lost": "a team had fewer than two usable ranges for service.ranges_lost_hold_s: it holds "
                            "position (after circling the aging estimate until then)",
    "failsafe_ranges_back": "ranges to a target that had been lost are back: its team circles again",
    "failsafe_low_battery": "a driver host: the vehicle's battery is below failsafe.land_below_battery_pct: it lands",
    "operator_hold": "a driver host: an operator's hold: the vehicle hovers, flies no command and does not land",
    "operator_land": "a driver host: an operator's land request: the vehicle lands",
    "failsafe_land_after": "a driver host: no fresh command for failsafe.land_after_s: the vehicle lands",
    "failsafe_land_command": "a driver host: a land command from the service: the vehicle lands",
    "failsafe_shutdown": "a driver host stops (end of a run, Ctrl-C, SIGTERM): the vehicle holds, then lands",
    "failsafe_refused": "a driver host: the vehicle refused a command: it is told to hold",
    "failsafe_vehicle_landing": "a driver host: the vehicle reports landing or on the ground without a land from the "
                                "host (its link's watchdog, or the autopilot)",
    "emergency_stop": "a driver host: an operator's emergency stop (a second Ctrl-C or SIGTERM): the motors are cut",
    "implausible_time": "an agent's odom or range is stamped far from its clock (t) or the lockstep clock (tick): "
                        "rejected",
    "implausible_position": "an agent's odometry jumped further than it can fly (a teleport): rejected, the agent "
                            "goes stale and is held",
    "implausible_range": "an agent's range is below service.min_range_m or above service.max_range_m, or (an outside "
                         "agent's) contradicts the configured agents' estimate: rejected",
    "clock_resynced": "an agent sent only implausible timestamps for service.reanchor_after_s: its clock is learnt "
                      "again",
    "position_reanchored": "an agent's odometry has been consistent at a new place for service.reanchor_after_s: "
                           "accepted there",
    "agent_refused": "an agent not in the config was refused (not admitted, or service.max_unknown_agents reached)",
    "input_rejected": "another valid input of an agent was rejected as implausible",
    "failsafe_agent_lost": "an agent left its team and service.on_agent_lost = \"hold\": the rest of the team "
                           "holds until an operator resumes (control resume or start) or the agent returns",
    "failsafe_agent_lost_resume": "a team held for a lost agent flies again: an operator resumed (the team "
                                  "re-spaces without it) or the agent returned",
    "operator_takeoff": "groundstation fly --operator: an operator's take-off request: the vehicles take off and "
                        "hover on an operator hold until start",
    "operator_start": "groundstation fly --operator: an operator's start request: the hovering vehicles encircle",
}
"""The ``code`` values the service publishes in ``event`` messages, with their meaning (docs/protocol.md).
Receivers must accept codes they do not know (new ones may be added within v1)."""


def validate(kind: str, msg: object) -> dict[str, Any]:
    """Validate a decoded payload against ``SCHEMAS[kind]``; returns the cleaned dict (numbers as float).

    Unknown extra fields are dropped (forward compatible within v1).
    """
    schema = SCHEMAS.get(kind)
    if schema is None:
        raise ProtocolError("bad_key", f"no payload schema for {kind!r}")
    if not isinstance(msg, dict):
        raise ProtocolError("not_object", f"payload must be a JSON object, got {type(msg).__name__}")
    v = msg.get("v")
    if v != SCHEMA_VERSION or isinstance(v, bool):
        raise ProtocolError("bad_version", f"schema version {v!r} is not supported (this end speaks v{SCHEMA_VERSION})")
    out: dict[str, Any] = {}
    for name, (check, required) in schema.items():
        if name not in msg:
            if required:
                raise ProtocolError("missing_field", f"field {name!r} is missing")
            continue
        out[name] = check(name, msg[name])
    return out


def _reject_constant(token: str) -> float:
    raise ProtocolError("not_finite", f"JSON constant {token} is not allowed")


def decode(kind: str, payload: bytes) -> dict[str, Any]:
    """Bytes to a validated dict. Raises ProtocolError naming what is wrong."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError("too_large", f"payload is {len(payload)} bytes, limit {MAX_PAYLOAD_BYTES}")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError("not_utf8", f"payload is not UTF-8 ({exc.reason} at byte {exc.start})") from None
    try:
        msg = json.loads(text, parse_constant=_reject_constant)
    except ProtocolError:
        raise
    except (ValueError, RecursionError) as exc:
        raise ProtocolError("not_json", f"payload is not JSON ({exc})") from None
    return validate(kind, msg)


def encode(kind: str, msg: Mapping[str, Any]) -> bytes:
    """A dict to bytes; validates first so that we never publish what we would reject."""
    clean = validate(kind, dict(msg))
    data = json.dumps(clean, separators=(",", ":"), allow_nan=False).encode("utf-8")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise ProtocolError("too_large", f"{kind} payload is {len(data)} bytes, limit {MAX_PAYLOAD_BYTES}")
    return data


_CLASSIFY_CACHE: dict[tuple[str, str], tuple[str, dict[str, str]]] = {}


def classify_kind_cached(keys: Keys, key: str) -> tuple[str, dict[str, str]]:
    """:meth:`Keys.classify` with a bounded cache of the keys that passed (hot path)."""
    tag = (keys.prefix, key)
    hit = _CLASSIFY_CACHE.get(tag)
    if hit is not None:
        return hit
    result = keys.classify(key)
    if len(_CLASSIFY_CACHE) < 65_536:
        _CLASSIFY_CACHE[tag] = result
    return result
