"""The bus contract v1, once: every payload kind as a typed :class:`msgspec.Struct`. Pure, no I/O.

These classes are the single definition of the payloads. From them come:

- the receivers' validator (:func:`groundstation.wire.protocol.decode`: msgspec parses and checks a
  payload against its struct in one pass, about 0.5 us for an odometry message, where the
  hand-written checks took about 8 us);
- the checks that explain a rejection (``protocol.SCHEMAS``: built from these structs' fields and
  constraints by :mod:`groundstation.wire.protocol`, with the messages the contract has always
  given, ``field 'range_m' = -1.0 is outside [0.0, 100000.0]``);
- the JSON Schema ``docs/protocol.schema.json`` (:func:`json_schema`; ``docs/protocol.md`` links it,
  and ``tests/protocol/test_schema.py`` fails when the file drifts from these structs);
- the typed messages publishers may build (``Cmd(t=..., seq=..., mode="velocity", ...)``, published
  by ``Bus.publish`` as they are).

Conventions (docs/protocol.md): SI units, angles in radians, positions and velocities in the common
``world`` frame (x east, y north, z up). A field whose default is :data:`msgspec.UNSET` is optional
(absent from the JSON when unset); a field typed ``X | None`` may be ``null``. Fields the structs do
not name are ignored on decoding (forward compatible within v1).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec
from msgspec import UNSET, Meta, UnsetType

SCHEMA_VERSION = 1
MAX_ID_LEN = 64
ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}(?![\s\S])"
"""An agent or target id, matched in full (the lookahead: nothing, not even a newline, may follow;
valid in Python's ``re`` and in JSON Schema's ECMA-262 dialect alike)."""
MAX_ABS_POSITION_M = 1.0e6
MAX_ABS_SPEED_MPS = 1.0e3
MAX_RANGE_M = 1.0e5
MAX_LIST = 1024
LANDED_STATES = ("on_ground", "taking_off", "in_air", "landing", "unknown")
AUTHORITIES = ("ours", "pilot", "none")
CONTROL_ACTIONS = ("hold", "resume", "land", "emergency_stop", "takeoff", "start")
HEALTHS = ("ok", "unexcited", "no_baseline", "no_data", "ambiguous")

# ----------------------------------------------------------------------------- field types

Version = Literal[1]
Time = Annotated[float, Meta(ge=-1e12, le=1e12, description="s, the sender's clock")]
Seq = Annotated[int, Meta(ge=0, le=2**63 - 1, description="per sender and key")]
Tick = Annotated[int, Meta(ge=0, le=2**53, description="SITL tick")]
Pos = Annotated[float, Meta(ge=-MAX_ABS_POSITION_M, le=MAX_ABS_POSITION_M, description="m, world")]
Speed = Annotated[float, Meta(ge=-MAX_ABS_SPEED_MPS, le=MAX_ABS_SPEED_MPS, description="m/s, world")]
Angle = Annotated[float, Meta(ge=-100.0, le=100.0, description="rad, CCW from +x (any wrap)")]
RangeM = Annotated[float, Meta(ge=0.0, le=MAX_RANGE_M, description="m")]
Id = Annotated[str, Meta(pattern=ID_PATTERN, description="[A-Za-z0-9_-]{1,64}")]
IdList = Annotated[list[Id], Meta(max_length=MAX_LIST)]
Str64 = Annotated[str, Meta(max_length=64)]
Str256 = Annotated[str, Meta(max_length=256)]
Str512 = Annotated[str, Meta(max_length=512)]
CovEntry = Annotated[float, Meta(ge=-1e12, le=1e12)]
CovRow = Annotated[list[CovEntry], Meta(min_length=2, max_length=2)]
Cov = Annotated[list[CovRow], Meta(min_length=2, max_length=2, description="2x2, RLS scaling")]


class _Base(msgspec.Struct, kw_only=True):
    """The fields of every payload: schema version, the sender's time, the sequence number."""

    v: Version
    t: Time
    seq: Seq


class Point2(msgspec.Struct):
    """A position in the world plane [m]."""

    x: Pos
    y: Pos


class Point3(msgspec.Struct):
    """A position in the world frame [m]."""

    x: Pos
    y: Pos
    z: Pos


PointMap2 = Annotated[dict[Id, Point2], Meta(max_length=MAX_LIST)]
PointMap3 = Annotated[dict[Id, Point3], Meta(max_length=MAX_LIST)]
IdLists = Annotated[dict[Id, IdList], Meta(max_length=MAX_LIST)]

# ----------------------------------------------------------------------------- the payloads


class Odom(_Base, kw_only=True):
    """``<p>/agent/<agent>/odom``: pose and velocity in the world frame."""

    x: Pos
    y: Pos
    z: Pos
    yaw: Angle
    vx: Speed
    vy: Speed
    vz: Speed
    frame: Literal["world"] | UnsetType = UNSET
    tick: Tick | UnsetType = UNSET
    pos_sigma_m: Annotated[float, Meta(ge=0.0, le=MAX_RANGE_M, description="m, 1 sigma")] | UnsetType | None = UNSET
    pos_source: Annotated[str, Meta(max_length=32)] | UnsetType = UNSET


class Range(_Base, kw_only=True):
    """``<p>/agent/<agent>/range/<target>``: the horizontal distance to a target."""

    range_m: RangeM
    sigma_m: Annotated[float, Meta(ge=0.0, le=MAX_RANGE_M, description="m, 1 sigma")]
    tick: Tick | UnsetType = UNSET


class VRange(_Base, kw_only=True):
    """``<p>/agent/<agent>/vrange/<target>``: a range to a virtual target, computed by the service."""

    range_m: RangeM
    sigma_m: Annotated[float, Meta(ge=0.0, le=MAX_RANGE_M, description="m, 1 sigma")]
    virtual: bool
    tick: Tick | UnsetType = UNSET


class Status(_Base, kw_only=True):
    """``<p>/agent/<agent>/status``: link and flight state."""

    armed: bool
    flying: bool
    battery_pct: Annotated[float, Meta(ge=0.0, le=100.0, description="%")] | UnsetType | None = UNSET
    mode: Str64
    link_ok: bool
    holding: bool | UnsetType = UNSET
    target: Id | UnsetType | None = UNSET
    detail: Str256 | UnsetType = UNSET
    landed_state: Literal[LANDED_STATES] | UnsetType = UNSET  # type: ignore[valid-type]
    authority: Literal[AUTHORITIES] | UnsetType = UNSET  # type: ignore[valid-type]
    preflight: Str256 | UnsetType = UNSET


class Cmd(_Base, kw_only=True):
    """``<p>/agent/<agent>/cmd``: what an agent must do (velocities in the world frame)."""

    mode: Literal["velocity", "hold", "land"]
    vx: Speed
    vy: Speed
    vz: Speed
    yaw: Angle | None
    ttl_s: Annotated[float, Meta(ge=1e-3, le=10.0, description="s after receipt")]
    tick: Tick | UnsetType = UNSET


class Estimate(_Base, kw_only=True):
    """``<p>/target/<target>/estimate``: where the service thinks a target is."""

    x: Pos
    y: Pos
    cov: Cov
    min_info_eig: Annotated[float, Meta(ge=0.0, le=1e12, description="m^2")]
    health: Literal[HEALTHS]  # type: ignore[valid-type]
    agents: IdList
    team: IdList | UnsetType = UNSET
    tick: Tick | UnsetType = UNSET
    estimator: Str64 | UnsetType = UNSET


class Clock(_Base, kw_only=True):
    """``<p>/clock``: a SITL tick (the lockstep barrier)."""

    tick: Tick
    dt_s: Annotated[float, Meta(ge=1e-6, le=3600.0, description="s")]
    agents: IdList
    ranges: IdLists | UnsetType = UNSET
    parts: Annotated[int, Meta(ge=1, le=1024, description="clock messages of this tick")] | UnsetType = UNSET


class TickDone(_Base, kw_only=True):
    """``<p>/service/tick_done``: the service has answered a tick (``teams``: the teams a shard answered
    for, when several service processes share the teams; absent: all). More agents than one list holds: in
    ``parts`` messages, each with a share of ``agents`` (the same ``teams``)."""

    tick: Tick
    agents: IdList | UnsetType = UNSET
    teams: IdList | UnsetType = UNSET
    parts: Annotated[int, Meta(ge=1, le=1024, description="tick_done messages of this tick")] | UnsetType = UNSET


class Truth(_Base, kw_only=True):
    """``<p>/sim/truth``: the SITL world's ground truth."""

    tick: Tick
    targets: PointMap2
    agents: PointMap3
    jumped: IdList
    parts: Annotated[int, Meta(ge=1, le=1024, description="truth messages of this tick")] | UnsetType = UNSET


class TargetTruth(_Base, kw_only=True):
    """``<p>/target/<target>/truth``: a virtual target's true position s(tick)."""

    tick: Tick
    x: Pos
    y: Pos
    jumped: bool
    virtual: bool
    last_jump_tick: Tick | UnsetType = UNSET


class Event(_Base, kw_only=True):
    """``<p>/event``: something that happened (``code``: ``protocol.EVENT_CODES``)."""

    level: Literal["info", "warning", "error"]
    source: Str64
    text: Str512
    tick: Tick | UnsetType = UNSET
    code: Str64 | UnsetType = UNSET
    agent: Id | UnsetType = UNSET
    target: Id | UnsetType = UNSET


class Control(_Base, kw_only=True):
    """``<p>/control/request``: an operator's request."""

    id: Str64
    action: Literal[CONTROL_ACTIONS]  # type: ignore[valid-type]
    agents: IdList | UnsetType = UNSET
    reason: Str256 | UnsetType = UNSET


class ControlAck(_Base, kw_only=True):
    """``<p>/control/ack``: an answer to an operator's request."""

    id: Str64
    action: Literal[CONTROL_ACTIONS]  # type: ignore[valid-type]
    source: Str64
    ok: bool
    agents: IdList
    detail: Str512


MAX_BATCH_ITEMS = 8192


class BatchItem(msgspec.Struct, forbid_unknown_fields=True):
    """One message of a batch: the key it would have alone, under the prefix (``agent/a1/odom``), and the
    v1 message itself, exactly as it would be published alone (checked against the schema of its kind).
    An item has no other fields (an item with one is rejected, ``bad_type``)."""

    key: Annotated[str, Meta(max_length=256, description="the key under the prefix, e.g. agent/a1/odom")]
    msg: Annotated[msgspec.Raw, Meta(description="a v1 message of the kind the key names")]


BatchItems = Annotated[list[BatchItem], Meta(max_length=MAX_BATCH_ITEMS)]


class TelemetryBatch(_Base, kw_only=True):
    """``<p>/batch/<host>/telemetry``: a driver host's odometry, ranges and status of one tick, as items."""

    items: BatchItems


class CmdBatch(_Base, kw_only=True):
    """``<p>/batch/<host>/cmd``: the service's commands of one step to the agents of one driver host."""

    items: BatchItems


class EstimateBatch(_Base, kw_only=True):
    """``<p>/batch/<sid>/estimate``: a service's (or shard's) estimates, virtual targets' truths and virtual ranges
    of one step, as items."""

    items: BatchItems


STRUCTS: dict[str, type[msgspec.Struct]] = {
    "odom": Odom,
    "range": Range,
    "vrange": VRange,
    "status": Status,
    "cmd": Cmd,
    "estimate": Estimate,
    "clock": Clock,
    "tick_done": TickDone,
    "truth": Truth,
    "target_truth": TargetTruth,
    "event": Event,
    "control": Control,
    "control_ack": ControlAck,
    "telemetry_batch": TelemetryBatch,
    "cmd_batch": CmdBatch,
    "estimate_batch": EstimateBatch,
}
"""Payload kind (as :meth:`groundstation.wire.protocol.Keys.classify` names it) -> its struct."""

KIND_OF: dict[type[msgspec.Struct], str] = {cls: kind for kind, cls in STRUCTS.items()}


def json_schema() -> dict[str, Any]:
    """The JSON Schema (2020-12) of every payload, ``docs/protocol.schema.json``: ``$defs`` holds one
    definition per struct, and ``kinds`` maps each payload kind to its definition."""
    kinds = list(STRUCTS)
    refs, defs = msgspec.json.schema_components([STRUCTS[k] for k in kinds], ref_template="#/$defs/{name}")
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"groundstation bus contract v{SCHEMA_VERSION}: payloads",
        "description": "Generated from groundstation/wire/schema.py by `python -m groundstation.wire.schema "
                       "docs/protocol.schema.json`; docs/protocol.md is the human copy (keys, units, rules).",
        "kinds": {k: r for k, r in zip(kinds, refs, strict=True)},
        "$defs": defs,
    }


def json_schema_text() -> str:
    """:func:`json_schema` as the committed file's text (sorted keys, two-space indent, final newline)."""
    import json

    return json.dumps(json_schema(), indent=2, sort_keys=True, ensure_ascii=False) + "\n"


if __name__ == "__main__":  # python -m groundstation.wire.schema [FILE]: write (or print) the JSON Schema
    import sys

    if len(sys.argv) > 1:
        with open(sys.argv[1], "w", encoding="utf-8") as f:
            f.write(json_schema_text())
    else:
        sys.stdout.write(json_schema_text())
