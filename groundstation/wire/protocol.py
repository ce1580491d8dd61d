"""The bus contract, version 1: key expressions and JSON payloads. Pure, no I/O.

This module knows nothing of Zenoh: it builds key expressions, encodes messages to bytes and
decodes/validates bytes to dicts. :mod:`groundstation.bus` is the only module that imports zenoh.
The payloads are defined once, as the typed structs of :mod:`groundstation.wire.schema`; the
validator below (msgspec, one pass) and the checks that say what is wrong (:data:`SCHEMAS`, built
from the same structs) come from them, as does ``docs/protocol.schema.json``. ``docs/protocol.md``
is the human copy of this contract; keep the two in step.

Every payload is a UTF-8 JSON object with ``"v": 1``, a timestamp ``t``
[s, the sender's clock] and a per-sender sequence number ``seq``. Units are SI,
angles radians, positions in the common ``world`` frame (x east, y north, z up).

Decoding takes msgspec's path (parse and check against the struct in one pass); a payload msgspec
refuses goes through the contract's field checks (:func:`validate`), which name the field, the value
and the rule, and which also have the last word: msgspec never rejects what they accept.
"""

from __future__ import annotations

import json
import math
import re
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import msgspec
import msgspec.inspect as mi

from groundstation.wire.schema import (
    AUTHORITIES,
    CONTROL_ACTIONS,
    ID_PATTERN,
    KIND_OF,
    LANDED_STATES,
    MAX_ABS_POSITION_M,
    MAX_ABS_SPEED_MPS,
    MAX_BATCH_ITEMS,
    MAX_ID_LEN,
    MAX_RANGE_M,
    SCHEMA_VERSION,
    STRUCTS,
)

__all__ = [
    "AUTHORITIES",
    "BATCH_KINDS",
    "CONTROL_ACTIONS",
    "EVENT_CODES",
    "ID_RE",
    "LANDED_STATES",
    "MAX_ABS_POSITION_M",
    "MAX_ABS_SPEED_MPS",
    "MAX_BATCH_BYTES",
    "MAX_ID_LEN",
    "MAX_PAYLOAD_BYTES",
    "MAX_RANGE_M",
    "SCHEMAS",
    "SCHEMA_VERSION",
    "STRUCTS",
    "BatchEntry",
    "EncodedBatch",
    "Keys",
    "ProtocolError",
    "batch_item_kind",
    "batch_item_size",
    "check_id",
    "classify_kind_cached",
    "clean_of",
    "decode",
    "decode_batch",
    "encode",
    "encode_batch",
    "encode_message",
    "prepare_batch",
    "to_dict",
    "validate",
]

MAX_PAYLOAD_BYTES = 16 * 1024
ID_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")  # always used with fullmatch (schema.ID_PATTERN: the same rule)
# Coordinates beyond MAX_ABS_POSITION_M are certainly garbage (an SI-unit swarm spans metres to kilometres).
# LANDED_STATES: a vehicle's landed state as it reports it (status ``landed_state``).
# AUTHORITIES: who controls the vehicle (status ``authority``): this ground station, a pilot (RC), or nobody.
# CONTROL_ACTIONS: an operator's requests (``control.action``). The driver hosts answer ``hold``, ``resume``,
# ``land`` and ``emergency_stop`` (they act on vehicles); an operator-driven ``groundstation fly`` answers
# ``takeoff`` and ``start`` (phases of the flight); the service answers ``resume`` and ``start`` when
# ``service.on_agent_lost = "hold"`` (a team held for a lost agent flies again). docs/protocol.md.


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

    def batch_telemetry(self, host: str) -> str:
        """A driver host's telemetry of one tick, as one batch (docs/protocol.md, Batches)."""
        return f"{self.prefix}/batch/{host}/telemetry"

    def batch_cmd(self, host: str) -> str:
        """The service's commands of one step to one driver host's agents, as one batch."""
        return f"{self.prefix}/batch/{host}/cmd"

    def batch_estimate(self, sid: str) -> str:
        """A service's (``sid``: ``service``, or ``shard-<i>``) estimates, virtual targets' truths and virtual
        ranges of one step, as one batch."""
        return f"{self.prefix}/batch/{sid}/estimate"

    # wildcards
    def all_batch_telemetry(self) -> str:
        return f"{self.prefix}/batch/*/telemetry"

    def all_batch_cmd(self) -> str:
        return f"{self.prefix}/batch/*/cmd"

    def all_batch_estimates(self) -> str:
        return f"{self.prefix}/batch/*/estimate"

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
        event, control, control_ack, telemetry_batch, cmd_batch, estimate_batch (ids: ``host``), alive_agent,
        alive_service,
        alive_sim.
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
        if len(parts) == 3 and parts[0] == "batch" and parts[2] in ("telemetry", "cmd", "estimate"):
            check_id(parts[1], "host id in key " + repr(key))
            return f"{parts[2]}_batch", {"host": parts[1]}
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


def _id_lists(max_items: int = 1024, max_len: int = 1024) -> Check:
    lists = _id_list(max_len)

    def check(name: str, value: Any) -> dict[str, list[str]]:
        if not isinstance(value, dict) or len(value) > max_items:
            raise ProtocolError("bad_type", f"field {name!r} must be an object of at most {max_items} entries")
        return {check_id(k, f"field {name!r} key"): lists(f"{name}.{k}", v) for k, v in value.items()}

    return check


def _point_map(max_items: int = 1024, with_z: bool = False, pos: Check | None = None) -> Check:
    pos = pos or _number(-MAX_ABS_POSITION_M, MAX_ABS_POSITION_M)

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


def _matrix(rows: int, cols: int, entry: Check) -> Check:
    def check(name: str, value: Any) -> list[list[float]]:
        if not (isinstance(value, list) and len(value) == rows
                and all(isinstance(r, list) and len(r) == cols for r in value)):
            raise ProtocolError("bad_type", f"field {name!r} must be a {rows}x{cols} list of numbers")
        return [[entry(f"{name}[{i}][{j}]", value[i][j]) for j in range(cols)] for i in range(rows)]

    return check


# ----------------------------------------------------------------------------- checks from the structs

def _bare(t: Any) -> Any:
    """A msgspec type without its Metadata wrapper (descriptions)."""
    return t.type if isinstance(t, mi.Metadata) else t


def _is_id(t: Any) -> bool:
    t = _bare(t)
    return isinstance(t, mi.StrType) and t.pattern == ID_PATTERN


def _literal_values(hint: Any) -> list[tuple[Any, ...]]:
    """The value tuples of every ``Literal`` in a type hint, in their written order (msgspec sorts them)."""
    if typing.get_origin(hint) is typing.Literal:
        return [typing.get_args(hint)]
    return [vals for arg in typing.get_args(hint) for vals in _literal_values(arg)]


def _check_for(t: Any, where: str, hint: Any = None) -> Check:
    """The check of one field, from its msgspec type (``msgspec.inspect``): the same checks, with the same
    messages, the contract's hand-written validator made. Raises TypeError for a shape it cannot check (a
    struct field of a new shape needs a case here)."""
    t = _bare(t)
    if isinstance(t, mi.FloatType):
        return _number(t.ge, t.le)
    if isinstance(t, mi.IntType):
        return _integer(t.ge, t.le)
    if isinstance(t, mi.BoolType):
        return _boolean
    if isinstance(t, mi.StrType):
        return _id if t.pattern == ID_PATTERN else _string(t.max_length)
    if isinstance(t, mi.LiteralType):
        written = [v for v in _literal_values(hint) if set(v) == set(t.values)]
        return _choice(*(written[0] if written else t.values))
    if isinstance(t, mi.UnionType):
        inner = [x for x in t.types if not isinstance(x, mi.NoneType)]
        if len(inner) == 1 and len(t.types) == 2:
            return _optional(_check_for(inner[0], where, hint))
    if isinstance(t, mi.ListType):
        item = _bare(t.item_type)
        if _is_id(item):
            return _id_list(t.max_length)
        if isinstance(item, mi.ListType) and t.min_length == t.max_length and item.min_length == item.max_length:
            return _matrix(t.max_length, item.max_length, _check_for(item.item_type, where))
    if isinstance(t, mi.DictType) and _is_id(t.key_type):
        value = _bare(t.value_type)
        if isinstance(value, mi.ListType) and _is_id(value.item_type):
            return _id_lists(t.max_length, value.max_length)
        if isinstance(value, mi.StructType):
            axes = [f.name for f in value.fields]
            first = _bare(value.fields[0].type)
            return _point_map(t.max_length, axes == ["x", "y", "z"], _number(first.ge, first.le))
    raise TypeError(f"{where}: no check for the field type {t!r}")


def _schema_of(kind: str, cls: type[msgspec.Struct]) -> dict[str, tuple[Check, bool]]:
    info = mi.type_info(cls)
    assert isinstance(info, mi.StructType)
    hints = typing.get_type_hints(cls, include_extras=True)
    out: dict[str, tuple[Check, bool]] = {}
    for f in info.fields:
        # v: the version is checked first (bad_version); what reaches the field check is an integer
        if f.name == "v":
            check = _integer(0, 2**31)
        elif kind in BATCH_KINDS and f.name == "items":
            check = _batch_items(kind, _bare(f.type).max_length)
        else:
            check = _check_for(f.type, f"{cls.__name__}.{f.name}", hints[f.name])
        out[f.name] = (check, f.required)
    return out


# name -> (check, required)
Schema = Mapping[str, tuple[Check, bool]]

BATCH_KINDS: dict[str, frozenset[str]] = {"telemetry_batch": frozenset({"odom", "range", "status"}),
                                          "cmd_batch": frozenset({"cmd"}),
                                          "estimate_batch": frozenset({"estimate", "target_truth", "vrange"})}
"""Batch kind -> the kinds its items may be (docs/protocol.md, Batches)."""
MAX_BATCH_BYTES = 1024 * 1024
"""The size limit of a batch payload (each of its messages keeps the 16 KiB limit of a v1 payload)."""
_ITEM_KEYS = Keys("p")


def batch_item_kind(batch_kind: str, key: str) -> tuple[str, dict[str, str]]:
    """The kind and ids of a batch item's ``key`` (under the prefix: ``agent/a1/odom``); ProtocolError
    (``bad_key``, ``bad_id``) when it is not a key of the contract or not a kind this batch may carry."""
    hit = _ITEM_CACHE.get((batch_kind, key)) if isinstance(key, str) else None
    if hit is not None:
        return hit
    if not isinstance(key, str) or key.startswith("/"):
        raise ProtocolError("bad_key", f"item key {key!r} is not a key under the prefix")
    kind, ids = classify_kind_cached(_ITEM_KEYS, "p/" + key)
    if kind not in BATCH_KINDS[batch_kind]:
        raise ProtocolError("bad_key", f"a {batch_kind} carries {', '.join(sorted(BATCH_KINDS[batch_kind]))} "
                                       f"messages, not {kind} (item key {key!r})")
    if len(_ITEM_CACHE) < 65_536:
        _ITEM_CACHE[(batch_kind, key)] = (kind, ids)
    return kind, ids


_ITEM_CACHE: dict[tuple[str, str], tuple[str, dict[str, str]]] = {}


def _batch_items(batch_kind: str, max_len: int) -> Check:
    def check(name: str, value: Any) -> list[dict[str, Any]]:
        if not isinstance(value, list) or len(value) > max_len:
            raise ProtocolError("bad_type", f"field {name!r} must be a list of at most {max_len} items")
        out = []
        for i, item in enumerate(value):
            if not isinstance(item, dict) or item.keys() != {"key", "msg"}:
                raise ProtocolError("bad_type", f"field {name!r}[{i}] must be an object of key and msg")
            try:
                kind, _ids = batch_item_kind(batch_kind, item["key"])
                out.append({"key": item["key"], "msg": _validate_checks(kind, item["msg"])})
            except ProtocolError as exc:
                raise ProtocolError(exc.reason, f"field {name!r}[{i}] ({item['key']!r}): {exc.detail}") from None
        return out

    return check


SCHEMAS: dict[str, Schema] = {kind: _schema_of(kind, cls) for kind, cls in STRUCTS.items()}
"""Per kind, field name -> (check, required), in the struct's order: built from the structs of
:mod:`groundstation.wire.schema` (the one definition). :func:`validate` runs these checks to say what is wrong
with a message msgspec refused (and, to be sure, to judge what msgspec refuses but they accept)."""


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


def _validate_checks(kind: str, msg: object) -> dict[str, Any]:
    """The field checks of :data:`SCHEMAS` (slow, precise): the cleaned dict, or ProtocolError naming
    what is wrong and where."""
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


_to_builtins = msgspec.to_builtins
_MSGSPEC_REFUSED = (msgspec.ValidationError, msgspec.DecodeError, TypeError, ValueError, OverflowError, RecursionError)


def to_dict(msg: msgspec.Struct) -> dict[str, Any]:
    """A payload struct as the dict receivers get (fields left UNSET are absent)."""
    return _to_builtins(msg)


def validate(kind: str, msg: object) -> dict[str, Any]:
    """Validate a decoded payload (a dict, or a struct of :mod:`~groundstation.wire.schema`) against the
    schema of ``kind``; returns the cleaned dict (numbers as float). Unknown extra fields are dropped
    (forward compatible within v1)."""
    if isinstance(msg, EncodedBatch) and msg.kind == kind:
        return msg.as_dict()  # its items were validated one by one when it was made
    cls = STRUCTS.get(kind)
    if cls is not None and kind not in BATCH_KINDS:
        if type(msg) is cls:
            msg = _to_builtins(msg)  # constructing a struct checks nothing: check its values below
        try:
            return _to_builtins(msgspec.convert(msg, cls))
        except _MSGSPEC_REFUSED:
            pass  # say what is wrong, or accept what msgspec is stricter about (a float subclass, say)
    return _validate_checks(kind, msg)


def _reject_constant(token: str) -> float:
    raise ProtocolError("not_finite", f"JSON constant {token} is not allowed")


def _decode_checks(kind: str, payload: bytes) -> dict[str, Any]:
    """The contract's own decoding: the standard library's JSON, then :func:`_validate_checks`."""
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
    return _validate_checks(kind, msg)


_DECODERS: dict[str, msgspec.json.Decoder[Any]] = {kind: msgspec.json.Decoder(cls) for kind, cls in STRUCTS.items()}
_ENCODER = msgspec.json.Encoder()
_LONG_INT = re.compile(rb"[0-9]{4301}")
"""A run of digits longer than Python's default int_max_str_digits (4300): the standard library refuses such
an integer (not_json) where msgspec may skip it in an unknown field; such payloads take the checks' path."""
_NESTING_CHECKED = 256
"""Payloads with more opening brackets than this take the checks' path: nesting too deep for the standard
library's parser is not_json, whatever msgspec makes of it."""


def _unusual(payload: bytes) -> bool:
    """A payload whose judgement is left to the contract's own decoding (msgspec might differ on it)."""
    if not payload.isascii():  # msgspec lets bytes that are not UTF-8 pass in a field it skips
        try:
            payload.decode("utf-8")
        except UnicodeDecodeError:
            return True
    n = len(payload)
    if n > 4300 and _LONG_INT.search(payload) is not None:
        return True
    return n > _NESTING_CHECKED and payload.count(b"[") + payload.count(b"{") > _NESTING_CHECKED


def decode_struct(kind: str, payload: bytes) -> msgspec.Struct | dict[str, Any]:
    """Bytes to the payload's struct (validated), or to the cleaned dict when only the contract's own
    checks accept it. Raises ProtocolError naming what is wrong."""
    if kind in BATCH_KINDS:
        return decode(kind, payload)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError("too_large", f"payload is {len(payload)} bytes, limit {MAX_PAYLOAD_BYTES}")
    dec = _DECODERS.get(kind)
    if dec is not None and not _unusual(payload):
        try:
            return dec.decode(payload)
        except _MSGSPEC_REFUSED:
            pass
    return _decode_checks(kind, payload)


def decode(kind: str, payload: bytes) -> dict[str, Any]:
    """Bytes to a validated dict. Raises ProtocolError naming what is wrong (for a batch: its first bad item)."""
    if kind in BATCH_KINDS:
        head, entries = decode_batch(kind, payload)
        for e in entries:
            if e.error is not None:
                raise e.error
        return {**head, "items": [{"key": e.key, "msg": e.msg} for e in entries]}
    out = decode_struct(kind, payload)
    return out if type(out) is dict else _to_builtins(out)


def encode_message(kind: str, msg: Mapping[str, Any] | msgspec.Struct) -> tuple[bytes, msgspec.Struct]:
    """A message (a dict, or a struct of ``kind``) to its bytes and its validated struct; validates once, so that
    we never publish what we would reject. Raises ProtocolError naming what is wrong."""
    cls = STRUCTS.get(kind)
    if cls is None:
        raise ProtocolError("bad_key", f"no payload schema for {kind!r}")
    if kind in BATCH_KINDS:
        if isinstance(msg, EncodedBatch) and msg.kind == kind:
            return msg.data, msg  # validated item by item by prepare_batch's caller
        return _encode_batch_message(kind, msg)
    try:
        if type(msg) is cls:  # a struct's constructor checks no constraint: check it through its bytes
            st = _DECODERS[kind].decode(_ENCODER.encode(msg))
        else:
            st = msgspec.convert(msg, cls)
    except _MSGSPEC_REFUSED:
        plain = _to_builtins(msg) if isinstance(msg, msgspec.Struct) else msg
        st = msgspec.convert(_validate_checks(kind, dict(plain) if isinstance(plain, Mapping) else plain), cls)
    data = _ENCODER.encode(st)
    if len(data) > MAX_PAYLOAD_BYTES:
        raise ProtocolError("too_large", f"{kind} payload is {len(data)} bytes, limit {MAX_PAYLOAD_BYTES}")
    return data, st


def encode(kind: str, msg: Mapping[str, Any] | msgspec.Struct) -> bytes:
    """A message to bytes; validates first so that we never publish what we would reject."""
    return encode_message(kind, msg)[0]


# ----------------------------------------------------------------------------- batches


class BatchEntry(NamedTuple):
    """One item of a received batch: its key under the prefix, kind and ids, and the validated message, or the
    ProtocolError that rejects it (then ``msg`` is None)."""

    key: str
    kind: str
    ids: dict[str, str]
    msg: dict[str, Any] | None
    error: ProtocolError | None


@dataclass(frozen=True)
class EncodedBatch:
    """What :func:`encode_batch` validated: the envelope's ``t`` and ``seq`` and each item as (key, kind, struct)."""

    kind: str
    t: float
    seq: int
    items: list[tuple[str, str, msgspec.Struct]]
    data: bytes = b""
    """The batch's bytes, as published."""

    def as_dict(self) -> dict[str, Any]:
        """The batch as its receivers decode it."""
        return {"v": SCHEMA_VERSION, "t": self.t, "seq": self.seq,
                "items": [{"key": k, "msg": _to_builtins(st)} for k, _kind, st in self.items]}

    def entries(self) -> list[BatchEntry]:
        """The items as a receiver's :func:`decode_batch` gives them."""
        return [BatchEntry(k, kind, batch_item_kind(self.kind, k)[1], _to_builtins(st), None)
                for k, kind, st in self.items]


def encode_batch(kind: str, t: float, seq: int,
                 items: Sequence[tuple[str, str, Mapping[str, Any] | msgspec.Struct]]) -> tuple[bytes, EncodedBatch]:
    """A batch of ``kind`` (``telemetry_batch``, ``cmd_batch``) from ``items`` = (key under the prefix, kind,
    message): each message validated once, as it would be alone, and written into the batch as its own bytes.
    Raises ProtocolError naming the item."""
    if len(items) > MAX_BATCH_ITEMS:
        raise ProtocolError("out_of_range", f"a {kind} carries at most {MAX_BATCH_ITEMS} items, not {len(items)}")
    grouped = _encode_grouped(kind, items)
    if grouped is not None:
        batch = prepare_batch(kind, t, seq, grouped)
        return batch.data, batch
    done: list[tuple[str, str, bytes, msgspec.Struct]] = []
    for i, (key, item_kind, msg) in enumerate(items):
        try:
            k, _ids = batch_item_kind(kind, key)
            if k != item_kind:
                raise ProtocolError("bad_key", f"item key {key!r} is a key of {k}, not of {item_kind}")
            data, st = encode_message(item_kind, msg)
        except ProtocolError as exc:
            raise ProtocolError(exc.reason, f"field 'items'[{i}] ({key!r}): {exc.detail}") from None
        done.append((key, item_kind, data, st))
    batch = prepare_batch(kind, t, seq, done)
    return batch.data, batch


_LIST_TYPES: dict[str, Any] = {kind: list[cls] for kind, cls in STRUCTS.items() if kind not in BATCH_KINDS}


def _encode_grouped(kind: str, items: Sequence[tuple[str, str, Mapping[str, Any] | msgspec.Struct]]
                    ) -> list[tuple[str, str, bytes, msgspec.Struct]] | None:
    """:func:`encode_batch`'s items when each is a plain dict on a key of its kind: the items of one kind validated
    together (one ``msgspec.convert`` of them as a list: what converting each alone accepts, item for item), then
    each encoded. None when any item is not so, or a kind's list is refused: the caller then goes item by item,
    which names the first bad item as before."""
    groups: dict[str, list[int]] = {}
    for i, (key, item_kind, msg) in enumerate(items):
        if type(msg) is not dict or item_kind not in _LIST_TYPES:
            return None
        try:
            if batch_item_kind(kind, key)[0] != item_kind:
                return None
        except ProtocolError:
            return None
        groups.setdefault(item_kind, []).append(i)
    done: list[Any] = [None] * len(items)
    for item_kind, idx in groups.items():
        try:
            structs = msgspec.convert([items[i][2] for i in idx], _LIST_TYPES[item_kind])
        except _MSGSPEC_REFUSED:
            return None
        for i, st in zip(idx, structs, strict=True):
            data = _ENCODER.encode(st)
            if len(data) > MAX_PAYLOAD_BYTES:
                return None
            done[i] = (items[i][0], item_kind, data, st)
    return done


def batch_item_size(key: str, data: bytes) -> int:
    """The bytes an item of ``key`` and encoded message ``data`` takes in a batch (with its comma)."""
    return len(key) + len(data) + 19


def prepare_batch(kind: str, t: float, seq: int,
                  items: Sequence[tuple[str, str, bytes, msgspec.Struct]]) -> EncodedBatch:
    """A batch from items already validated one by one (key under the prefix, kind, the bytes and struct
    :func:`encode_message` gave): only the envelope is checked here. Publish it with ``Bus.publish(kind, key,
    batch)``. Raises ProtocolError (``too_large`` beyond :data:`MAX_BATCH_BYTES`)."""
    schema = SCHEMAS[kind]
    t = schema["t"][0]("t", t)
    seq = schema["seq"][0]("seq", seq)
    if len(items) > MAX_BATCH_ITEMS:
        raise ProtocolError("out_of_range", f"a {kind} carries at most {MAX_BATCH_ITEMS} items, not {len(items)}")
    data = (b'{"v":1,"t":' + _ENCODER.encode(t) + b',"seq":' + _ENCODER.encode(seq) + b',"items":['
            + b",".join([b'{"key":' + _ENCODER.encode(k) + b',"msg":' + d + b"}" for k, _kind, d, _st in items])
            + b"]}")
    if len(data) > MAX_BATCH_BYTES:
        raise ProtocolError("too_large", f"{kind} payload is {len(data)} bytes, limit {MAX_BATCH_BYTES}")
    return EncodedBatch(kind, t, seq, [(k, kind_, st) for k, kind_, _d, st in items], data)


def _encode_batch_message(kind: str, msg: Any) -> tuple[bytes, Any]:
    """:func:`encode_message` of a batch given as its dict (``{"v", "t", "seq", "items": [{"key", "msg"}]}``)."""
    if isinstance(msg, msgspec.Struct) or not isinstance(msg, Mapping):
        raise ProtocolError("not_object", f"a {kind} is published as a dict, got {type(msg).__name__}")
    head = {n: msg[n] for n in ("v", "t", "seq") if n in msg}
    _validate_checks(kind, {**head, "items": []})  # version, t, seq
    items = msg.get("items")
    if not isinstance(items, list) or not all(isinstance(i, Mapping) and i.keys() == {"key", "msg"} for i in items):
        raise ProtocolError("bad_type", "field 'items' must be a list of objects of key and msg")
    entries = []
    for i, item in enumerate(items):
        try:
            item_kind = batch_item_kind(kind, item["key"])[0]
        except ProtocolError as exc:
            raise ProtocolError(exc.reason, f"field 'items'[{i}] ({item['key']!r}): {exc.detail}") from None
        entries.append((item["key"], item_kind, item["msg"]))
    return encode_batch(kind, msg["t"], msg["seq"], entries)


def _not_utf8(payload: bytes) -> bool:
    if payload.isascii():
        return False
    try:
        payload.decode("utf-8")
    except UnicodeDecodeError:
        return True
    return False


_LIST_DECODERS: dict[str, msgspec.json.Decoder[Any]] = {
    kind: msgspec.json.Decoder(list[cls]) for kind, cls in STRUCTS.items() if kind not in BATCH_KINDS}
"""A JSON list of one kind's payloads to their structs (the batch items of that kind at once)."""


def _batch_entry(key: str, item_kind: str, ids: dict[str, str], raw: bytes) -> BatchEntry:
    """One batch item judged alone, as :func:`decode` judges a message on its own key."""
    try:
        return BatchEntry(key, item_kind, ids, decode(item_kind, raw), None)
    except ProtocolError as exc:
        return BatchEntry(key, "", {}, None, exc)


def decode_batch(kind: str, payload: bytes) -> tuple[dict[str, Any], list[BatchEntry]]:
    """A batch's bytes to its envelope (``v``, ``t``, ``seq``) and its items, each judged as it would be alone
    (a bad item is an entry with its error; the others stand). Raises ProtocolError when the batch itself is
    bad: too large, not UTF-8 or JSON, no version, no ``items`` list."""
    if len(payload) > MAX_BATCH_BYTES:
        raise ProtocolError("too_large", f"payload is {len(payload)} bytes, limit {MAX_BATCH_BYTES}")
    env: Any = None
    if not _not_utf8(payload):
        try:
            env = _DECODERS[kind].decode(payload)
        except _MSGSPEC_REFUSED:
            env = None
    if env is not None and len(payload) > 4300:
        # an integer of more digits than the standard library reads (not_json) may only hide outside the items
        # (each item is judged by decode, with that check): look for one when there is room for it
        outside = len(payload) - sum(len(it.msg) + len(it.key) + 16 for it in env.items)
        if outside > 4300 and _LONG_INT.search(payload) is not None:
            env = None
    entries: list[BatchEntry] = []
    if env is not None:
        # Items of one kind are validated together, in one typed decoding of them as a JSON list (one C call for
        # 1000 odometries instead of 1000: ~5x faster); a kind whose list is refused, and any item msgspec
        # might judge differently from the contract (_unusual), go one by one through decode(), which names
        # what is wrong with each, as before.
        groups: dict[str, list[tuple[int, str, dict[str, str], bytes]]] = {}
        slots: list[BatchEntry | None] = []
        for it in env.items:
            try:
                item_kind, ids = batch_item_kind(kind, it.key)
            except ProtocolError as exc:
                slots.append(BatchEntry(it.key, "", {}, None, exc))
                continue
            raw = bytes(it.msg)
            if item_kind in _LIST_DECODERS and len(raw) <= MAX_PAYLOAD_BYTES and not _unusual(raw):
                groups.setdefault(item_kind, []).append((len(slots), it.key, ids, raw))
                slots.append(None)
            else:
                slots.append(_batch_entry(it.key, item_kind, ids, raw))
        for item_kind, members in groups.items():
            try:
                structs = _LIST_DECODERS[item_kind].decode(b"[" + b",".join([m[3] for m in members]) + b"]")
            except _MSGSPEC_REFUSED:
                for i, key, ids, raw in members:
                    slots[i] = _batch_entry(key, item_kind, ids, raw)
                continue
            for (i, key, ids, _raw), msg in zip(members, _to_builtins(structs), strict=True):
                slots[i] = BatchEntry(key, item_kind, ids, msg, None)
        entries = slots  # type: ignore[assignment]  (every slot is filled by now)
        return {"v": SCHEMA_VERSION, "t": env.t, "seq": env.seq}, entries
    try:  # the checks' path: the standard library's JSON, the envelope, then each item
        obj = json.loads(payload.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError as exc:
        raise ProtocolError("not_utf8", f"payload is not UTF-8 ({exc.reason} at byte {exc.start})") from None
    except ProtocolError:
        raise
    except (ValueError, RecursionError) as exc:
        raise ProtocolError("not_json", f"payload is not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise ProtocolError("not_object", f"payload must be a JSON object, got {type(obj).__name__}")
    items = obj.get("items")
    head = _validate_checks(kind, {**obj, "items": []})  # version, t, seq
    if "items" not in obj:
        raise ProtocolError("missing_field", "field 'items' is missing")
    if not isinstance(items, list) or len(items) > MAX_BATCH_ITEMS:
        raise ProtocolError("bad_type", f"field 'items' must be a list of at most {MAX_BATCH_ITEMS} items")
    for i, item in enumerate(items):
        key = item.get("key") if isinstance(item, dict) else None
        try:
            if not isinstance(item, dict) or item.keys() != {"key", "msg"}:
                raise ProtocolError("bad_type", f"field 'items'[{i}] must be an object of key and msg")
            item_kind, ids = batch_item_kind(kind, key)  # type: ignore[arg-type]
            entries.append(BatchEntry(key, item_kind, ids, _validate_checks(item_kind, item["msg"]), None))
        except ProtocolError as exc:
            entries.append(BatchEntry(key if isinstance(key, str) else f"items[{i}]", "", {}, None, exc))
    return {n: head[n] for n in ("v", "t", "seq")}, entries


def clean_of(validated: Any) -> dict[str, Any]:
    """The dict receivers get, from what :func:`encode_message` validated (a struct, a dict, an EncodedBatch)."""
    if isinstance(validated, msgspec.Struct):
        return _to_builtins(validated)
    if isinstance(validated, EncodedBatch):
        return validated.as_dict()
    return dict(validated)


def kind_of(msg: msgspec.Struct) -> str:
    """The payload kind of a struct of :mod:`groundstation.wire.schema`."""
    return KIND_OF[type(msg)]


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
