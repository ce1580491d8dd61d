"""The recorder: an observer on the bus that keeps every tick of a run and writes the run folder.

It subscribes to ground truth (``<prefix>/sim/truth``, and a virtual target's
``<prefix>/target/<id>/truth`` from the service), estimates, commands and ranges (sensor
ranges and the service's virtual ranges ``<prefix>/agent/<id>/vrange/<target>``), joins
them by tick and writes:

- ``ticks.csv``: one row per tick per target (truth, estimate, errors, health, jump flag,
  whether the target is virtual);
- ``agents.csv``: one row per tick per agent (position, yaw, range and whether it was virtual,
  command).

A virtual target's truth takes the place of the SITL world's for that target, so its
errors are computed exactly as a SITL target's.

An estimate without a ``tick`` (real time through a hardware driver: its odometry carries no SITL tick)
is scored against the truth *in force at its own measurement time*, not the newest truth received
when it arrived: that time is
the mean, over the agents whose ranges made it (its ``agents``), of the measurement time of each one's
newest range received before the estimate: a range with a ``tick`` (an external range source on the
world's tick) was taken when that tick's truth was, so its time is that truth's receipt; one without,
its ``t`` put on this recorder's clock with the smallest receipt-minus-``t`` seen from that agent
(without such a range, the estimate's receipt). The truth in force then is the newest one received
at or before it (receipt times on this recorder's clock; the world's targets move in whole ticks,
just before each tick's truth is published, so it is exact, not interpolated), and the estimate is
filed under that tick (the newest by measurement time when several fall there); ``ticks.csv``
``est_dt_s`` is that time minus the tick's truth receipt. :attr:`Recorder.estimate_pairing`
``"received"`` keeps the old filing (under the newest truth tick received, scored against it) for
comparison.

Odometry without a ``tick`` (an outside agent's, on its own clock and at its own rate) is
filed, for the tables, under the tick whose truth arrived nearest in time to it: each tick
takes, of the samples nearest to it, the one received nearest to its truth (receipt times
on this recorder's clock, so the agents' clocks need not agree); ``agents.csv``
``odom_offset_s`` says how far from the truth's receipt that sample came. A tick without
such a sample carries the agent's previous one (at most :data:`ODOM_CARRY_TICKS` ticks).

Both load with one line of pandas (``pd.read_csv(run / "ticks.csv")``). It never
raises into the bus: bad messages are rejected by the bus layer before it sees them.

Wired in-process (:meth:`Recorder.start` with ``wired=True``, as the launcher does for a dry run
and a flight): what the process's own service, SITL world and driver host publish reaches the
recorder through :meth:`on_local` as they publish it, not over the bus, so a stranger on the bus
cannot forge the run record: truth, estimates, commands, virtual ranges and targets, events and
the local vehicles' odometry and ranges come only from there; from the bus it takes only the
odometry and ranges of agents the process does not drive (outside agents), and other sources'
events for the live view (it still subscribes to the rest, ignoring it, so that the bus validates
it and counts what it rejects, as before).

Failsafe events (an ``event`` whose ``code`` is in :data:`FAILSAFE_CODES`) are kept in
:attr:`Recorder.failsafe_events` for ``summary.json`` (wired: only the process's own).
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import threading
import time
from bisect import bisect_left
from collections import defaultdict, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.app.status import AgentStatus, StatusSnapshot, TargetStatus
from groundstation.bus import Bus, published_clean
from groundstation.core.controller import as_error
from groundstation.core.metrics import truth_index_at
from groundstation.wire.protocol import BATCH_KINDS, ProtocolError, batch_item_kind, classify_kind_cached, validate

log = logging.getLogger("groundstation.recorder")

TICK_COLUMNS = ["tick", "t_s", "target", "target_x_m", "target_y_m", "est_x_m", "est_y_m", "est_err_m",
                "as_err_x_m", "as_err_y_m", "as_err_m", "health", "min_info_eig", "n_agents", "jump", "virtual",
                "est_dt_s"]
AGENT_COLUMNS = ["tick", "t_s", "agent", "target", "x_m", "y_m", "z_m", "yaw_rad", "range_m", "cmd_vx_mps",
                 "cmd_vy_mps", "cmd_mode", "range_virtual", "odom_offset_s"]

FAILSAFE_CODES: dict[str, tuple[str, str]] = {
    # the service's
    "failsafe_hold": ("stale_odometry", "hold"),
    "failsafe_resume": ("fresh_odometry", "resume"),
    "failsafe_land": ("service_stopped", "hold_then_land"),
    # a driver host's
    "failsafe_expired": ("command_expired", "hold"),
    "failsafe_service_lost": ("service_lost", "hold"),
    "failsafe_service_back": ("service_back", "none"),
    "failsafe_land_after": ("no_fresh_command", "land"),
    "failsafe_land_command": ("land_command", "land"),
    "failsafe_shutdown": ("host_shutdown", "hold_then_land"),
    "failsafe_refused": ("command_refused", "hold"),
    "failsafe_vehicle_landing": ("vehicle", "land"),
    "emergency_stop": ("operator", "emergency_stop"),
    "operator_resume": ("operator", "resume"),
    "operator_hold": ("operator", "hold"),
    "failsafe_low_battery": ("low_battery", "land"),
    "failsafe_ranges_lost": ("ranges_lost", "hold"),
    "failsafe_ranges_back": ("ranges_back", "resume"),
    "failsafe_agent_lost": ("agent_lost", "hold"),
    "failsafe_agent_lost_resume": ("agent_lost", "resume"),
    "operator_takeoff": ("operator", "takeoff"),
    "operator_start": ("operator", "start"),
    "operator_land": ("operator", "land"),
}
"""Event code -> (trigger, action) of the failsafe events ``summary.json`` lists (``failsafe_events``)."""
LOCAL_SOURCES = frozenset({"service", "drivers"})
"""Event sources of the process's own service and driver host: a wired recorder takes them only in-process."""
MAX_FAILSAFE_EVENTS = 10_000


@dataclass
class _Tick:
    t_s: float = math.nan
    truth: dict[str, Any] | None = None
    estimates: dict[str, dict[str, Any]] = field(default_factory=dict)
    cmds: dict[str, dict[str, Any]] = field(default_factory=dict)
    ranges: dict[tuple[str, str], float] = field(default_factory=dict)
    odom: dict[str, dict[str, Any]] = field(default_factory=dict)
    vtruth: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Virtual targets' truth of this tick (``target_truth``), by target."""
    virtual_ranges: set[tuple[str, str]] = field(default_factory=set)
    """(agent, target) of the ranges in ``ranges`` that are virtual."""
    rx_s: float = math.nan
    """When this tick's first truth arrived, on the recorder's clock [s]."""

    @property
    def has_truth(self) -> bool:
        return self.truth is not None or bool(self.vtruth)


class Recorder:
    """Collects a run from the bus. Thread-safe; :meth:`write` produces the CSV files."""

    def __init__(self, bus: Bus, teams: dict[str, list[str]] | None = None, max_events: int = 200,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.clock = clock
        self._free_odom: dict[str, list[tuple[float, dict[str, Any]]]] = defaultdict(list)
        """Per agent, its odometry without a tick: (receipt time, message), in order of receipt."""
        self.teams: dict[str, list[str]] = {k: list(v) for k, v in (teams or {}).items()}
        self._ticks: dict[int, _Tick] = defaultdict(_Tick)
        self._lock = threading.Lock()
        self.latest_truth_tick = -1
        self.latest_estimate_tick: dict[str, int] = {}
        self.jumps: dict[str, list[int]] = defaultdict(list)
        self.events: deque[str] = deque(maxlen=max_events)
        self._agent_target: dict[str, str] = {}
        for tid, members in self.teams.items():
            for a in members:
                self._agent_target[a] = tid
        self.wired = False
        self.local_agents: set[str] = set()
        """Agents driven by this process (wired: their odometry and ranges come only through :meth:`on_local`)."""
        self.run_clock: Callable[[], float] | None = None
        """The run's clock for ``failsafe_events`` ``t_s`` (the SITL world's simulated time); None: seconds
        since the recorder was made, on :attr:`clock`."""
        self._t_start = clock()
        self.failsafe_events: list[dict[str, Any]] = []
        self.estimate_pairing = "time"
        """How an estimate without a ``tick`` is scored: ``"time"`` against the truth at its measurement time
        (see the module docstring); ``"published"`` against the truth in force when it was published (its
        receipt here),
        the time the service stamped it; ``"received"`` under the newest truth tick when it arrived (the old
        way, up to a tick off). The last two are for comparison."""
        self._last_range: dict[tuple[str, str], tuple[float, int | None]] = {}
        """Per (agent, target), the ``t`` [s, the agent's clock] and ``tick`` of its newest sensor range."""
        self._range_offset_s: dict[str, float] = {}
        """Per agent, the smallest (receipt on this recorder's clock - range ``t``) seen [s]."""
        self._free_est: dict[str, list[tuple[float, dict[str, Any], list[tuple[str, float, int | None]]]]] = \
            defaultdict(list)
        """Per target, its estimates without a tick: (receipt time, message, [(agent, range t, range tick) of the
        newest range of each agent it used]), in order of receipt."""

    def start(self, wired: bool = False) -> None:
        """Subscribe on the bus. ``wired``: the process's own publishers feed :meth:`on_local`; take from the bus
        only the odometry and ranges of agents not in :attr:`local_agents`, and other sources' events (shown,
        not recorded as failsafe events)."""
        keys = self.bus.keys
        self.wired = wired
        if wired:
            def outside(kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
                if ids.get("agent") not in self.local_agents:
                    self._on_msg(kind, ids, msg)

            def other_events(kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
                if msg.get("source") not in LOCAL_SOURCES:
                    self._on_msg(kind, ids, msg)

            def ignored(kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
                pass  # the bus still validates these (and counts what it rejects); their content comes in-process

            for key in (keys.truth(), keys.all_estimates(), f"{keys.prefix}/agent/*/cmd", keys.all_vranges(),
                        keys.all_target_truths(), keys.all_batch_cmd(), keys.all_batch_estimates()):
                self.bus.subscribe(key, ignored)
            self.bus.subscribe(f"{keys.prefix}/agent/*/range/*", outside)
            self.bus.subscribe(f"{keys.prefix}/agent/*/odom", outside)
            self.bus.subscribe(keys.all_batch_telemetry(), outside, kinds=frozenset({"odom", "range"}))
            self.bus.subscribe(keys.event(), other_events)
            return
        self.bus.subscribe(keys.truth(), self._on_msg)
        self.bus.subscribe(keys.all_estimates(), self._on_msg)
        self.bus.subscribe(f"{keys.prefix}/agent/*/cmd", self._on_msg)
        self.bus.subscribe(f"{keys.prefix}/agent/*/range/*", self._on_msg)
        self.bus.subscribe(keys.all_vranges(), self._on_msg)
        self.bus.subscribe(keys.all_target_truths(), self._on_msg)
        self.bus.subscribe(f"{keys.prefix}/agent/*/odom", self._on_msg)
        self.bus.subscribe(keys.event(), self._on_msg)
        # batches (docs/protocol.md): their items as if they had come alone
        self.bus.subscribe(keys.all_batch_telemetry(), self._on_msg, kinds=frozenset({"odom", "range"}))
        self.bus.subscribe(keys.all_batch_cmd(), self._on_msg)
        self.bus.subscribe(keys.all_batch_estimates(), self._on_msg)

    def on_local(self, kind: str, key: str, msg: dict[str, Any]) -> None:
        """A message this process's own service, world or host just published (as a receiver would see it).
        Never raises."""
        if kind in BATCH_KINDS:  # each item as the message it carries
            try:
                clean = published_clean(kind, msg)
                for item in (clean if clean is not None else validate(kind, msg))["items"]:
                    item_kind, ids = batch_item_kind(kind, item["key"])
                    if item_kind in ("cmd", "range", "odom", "estimate", "target_truth", "vrange"):
                        self._on_msg(item_kind, ids, item["msg"], local=True)
            except ProtocolError:
                pass  # the bus refused to publish it too
            except Exception:  # never into the publisher
                log.exception("recording a local %s failed", kind)
            return
        if kind not in ("truth", "estimate", "cmd", "range", "vrange", "target_truth", "odom", "event"):
            return
        try:
            k, ids = classify_kind_cached(self.bus.keys, key)
            clean = published_clean(kind, msg)  # validated once, as it was published
            self._on_msg(k, ids, clean if clean is not None else validate(kind, msg), local=True)
        except ProtocolError:
            pass  # the bus refused to publish it too
        except Exception:  # never into the publisher
            log.exception("recording a local %s failed", kind)

    def _run_time(self) -> float:
        if self.run_clock is not None:
            try:
                return float(self.run_clock())
            except Exception:  # noqa: BLE001
                pass
        return self.clock() - self._t_start

    def _tick_of(self, msg: dict[str, Any]) -> int:
        t = msg.get("tick")
        return int(t) if t is not None else max(self.latest_truth_tick, 0)

    def _on_msg(self, kind: str, ids: dict[str, str], msg: dict[str, Any], local: bool = False) -> None:
        with self._lock:
            if kind == "truth":
                k = int(msg["tick"])
                rec = self._ticks[k]
                if msg.get("parts", 1) > 1 and rec.truth is not None:  # a part of a large world's truth: merged
                    msg = {**rec.truth, "targets": {**rec.truth["targets"], **msg["targets"]},
                           "agents": {**rec.truth["agents"], **msg["agents"]},
                           "jumped": list(dict.fromkeys([*rec.truth["jumped"], *msg["jumped"]]))}
                rec.truth = msg
                rec.t_s = float(msg["t"])
                if not math.isfinite(rec.rx_s):
                    rec.rx_s = self.clock()
                self.latest_truth_tick = max(self.latest_truth_tick, k)
                for tid in msg["jumped"]:
                    if k not in self.jumps[tid]:
                        self.jumps[tid].append(k)
                        self.events.append(f"tick {k}: target {tid!r} jumped")
            elif kind == "target_truth":
                k = int(msg["tick"])
                tid = ids["target"]
                rec = self._ticks[k]
                rec.vtruth[tid] = msg
                if not math.isfinite(rec.t_s):
                    rec.t_s = float(msg["t"])
                if not math.isfinite(rec.rx_s):
                    rec.rx_s = self.clock()
                self.latest_truth_tick = max(self.latest_truth_tick, k)
                # last_jump_tick names a jump even when its own tick's message never came (a real-time
                # step skipped that tick)
                km = k if msg["jumped"] else msg.get("last_jump_tick")
                if km is not None and km not in self.jumps[tid]:
                    self.jumps[tid].append(int(km))
                    self.jumps[tid].sort()
                    self.events.append(f"tick {km}: target {tid!r} jumped")
            elif kind == "estimate":
                k = self._tick_of(msg)
                tid = ids["target"]
                if msg.get("tick") is None:
                    used = [(a, *self._last_range[(a, tid)]) for a in msg.get("agents", ())
                            if (a, tid) in self._last_range]
                    self._free_est[tid].append((self.clock(), msg, used))
                self._ticks[k].estimates[tid] = msg
                self.latest_estimate_tick[tid] = max(self.latest_estimate_tick.get(tid, -1), k)
                team = msg.get("team")
                if team:
                    for a in team:
                        if self._agent_target.get(a) != tid:
                            self._agent_target[a] = tid
                            self.events.append(f"tick {k}: agent {a!r} flies in the team of {tid!r}")
                    self.teams[tid] = list(team)
            elif kind == "cmd":
                k = self._tick_of(msg)
                prev = self._ticks[k].cmds.get(ids["agent"])
                if prev is None or msg["mode"] == "velocity" or prev["mode"] != "velocity":
                    self._ticks[k].cmds[ids["agent"]] = msg
            elif kind in ("range", "vrange"):
                rec = self._ticks[self._tick_of(msg)]
                pair = (ids["agent"], ids["target"])
                rec.ranges[pair] = float(msg["range_m"])
                if kind == "vrange":
                    rec.virtual_ranges.add(pair)
                else:
                    rec.virtual_ranges.discard(pair)
                    t_r = float(msg["t"])
                    tick = msg.get("tick")
                    self._last_range[pair] = (t_r, int(tick) if tick is not None else None)
                    off = self.clock() - t_r
                    if off < self._range_offset_s.get(pair[0], math.inf):
                        self._range_offset_s[pair[0]] = off
            elif kind == "odom":
                self._ticks[self._tick_of(msg)].odom[ids["agent"]] = msg  # the live view: the newest
                if msg.get("tick") is None:
                    self._free_odom[ids["agent"]].append((self.clock(), msg))
            elif kind == "event":  # the service's own (as the live view showed them before) without its name
                src = msg.get("source")
                self.events.append(msg["text"] if src == "service" else f"{src}: {msg.get('text')}")
                fs = FAILSAFE_CODES.get(msg.get("code", ""))
                if fs is not None and (local or not self.wired) and len(self.failsafe_events) < MAX_FAILSAFE_EVENTS:
                    self.failsafe_events.append({"t_s": self._run_time(), "agent": msg.get("agent"),
                                                 "trigger": fs[0], "action": fs[1], "source": src,
                                                 "text": msg.get("text", "")})

    # ------------------------------------------------------------------ tables
    def _target_rows(self, k: int, rec: _Tick,
                     carried: dict[str, tuple[int, dict[str, Any]]] | None = None) -> list[dict[str, Any]]:
        """carried: per agent, the newest (tick, odometry) up to tick ``k``, for agents without truth."""
        rows = []
        truth = rec.truth or {}
        # a virtual target's truth (from the service) takes the place of the SITL world's
        tpos = {**truth.get("targets", {}), **{tid: {"x": v["x"], "y": v["y"]} for tid, v in rec.vtruth.items()}}
        apos = truth.get("agents", {})
        for tid in sorted(set(tpos) | set(rec.estimates)):
            est = rec.estimates.get(tid)
            s = tpos.get(tid)
            # every member of the team flown at this tick (the estimate's team, else the latest known):
            # its true position when the SITL world simulates it, else its own odometry (the newest
            # up to this tick, at most ODOM_CARRY_TICKS old: an outside agent's samples do not fall
            # one per tick)
            team = est["team"] if est is not None and "team" in est else self.teams.get(tid, [])
            pts = {a: apos.get(a) or rec.odom.get(a) or _carried(carried, a, k) for a in team}
            members = [a for a, pt in pts.items() if pt is not None]
            row: dict[str, Any] = {"tick": k, "t_s": rec.t_s, "target": tid,
                                   "target_x_m": s["x"] if s else math.nan, "target_y_m": s["y"] if s else math.nan,
                                   "est_x_m": est["x"] if est else math.nan, "est_y_m": est["y"] if est else math.nan,
                                   "health": est["health"] if est else "", "n_agents": len(members),
                                   "min_info_eig": est["min_info_eig"] if est else math.nan,
                                   "jump": int(k in self.jumps.get(tid, [])),
                                   "virtual": int(tid in rec.vtruth),
                                   "est_dt_s": est.get("_dt_s", math.nan) if est else math.nan}
            row["est_err_m"] = math.hypot(s["x"] - est["x"], s["y"] - est["y"]) if s and est else math.nan
            if s and members:
                e = as_error(np.array([[pts[a]["x"], pts[a]["y"]] for a in members]),  # type: ignore[index]
                             np.array([s["x"], s["y"]]))
                row.update(as_err_x_m=float(e[0]), as_err_y_m=float(e[1]), as_err_m=float(np.hypot(*e)))
            else:
                row.update(as_err_x_m=math.nan, as_err_y_m=math.nan, as_err_m=math.nan)
            rows.append(row)
        return rows

    def _nearest_odom(self) -> dict[int, dict[str, dict[str, Any]]]:
        """Per tick, per agent without tick-stamped odometry, the sample filed there: each sample goes
        to the tick whose truth was received nearest to it, and a tick keeps, of its samples, the one
        nearest to its truth (``_offset_s``: sample receipt minus truth receipt [s]). Call with the lock."""
        timed = sorted((r.rx_s, k) for k, r in self._ticks.items() if math.isfinite(r.rx_s))
        rxs = [t for t, _ in timed]
        out: dict[int, dict[str, dict[str, Any]]] = defaultdict(dict)
        if not rxs:
            return out
        for agent, samples in self._free_odom.items():
            for rx, msg in samples:
                i = bisect_left(rxs, rx)
                j = min((c for c in (i - 1, i) if 0 <= c < len(rxs)), key=lambda c: abs(rxs[c] - rx))
                k, off = timed[j][1], rx - rxs[j]
                have = out[k].get(agent)
                if have is None or abs(off) < abs(have["_offset_s"]):
                    out[k][agent] = {**msg, "_offset_s": off}
        return out

    def _paired_estimates(self) -> dict[int, dict[str, dict[str, Any]]]:
        """Per tick, per target, its estimates without a tick filed by measurement time (see the module
        docstring), with ``_dt_s`` (that time minus the tick's truth receipt [s]). Call with the lock."""
        out: dict[int, dict[str, dict[str, Any]]] = defaultdict(dict)
        for tid, ests in self._free_est.items():
            timed = sorted((r.rx_s, k) for k, r in self._ticks.items()
                           if math.isfinite(r.rx_s) and tid in (r.truth or {}).get("targets", {}))
            if not timed:
                continue
            rxs = [t for t, _ in timed]
            best: dict[int, float] = {}
            for rx, msg, used in ests:
                times = [self._ticks[k_r].rx_s if k_r is not None and k_r in self._ticks
                         and math.isfinite(self._ticks[k_r].rx_s) else t + self._range_offset_s[a]
                         for a, t, k_r in used if a in self._range_offset_s]
                t_meas = float(np.mean(times)) if times and self.estimate_pairing == "time" else rx
                i = truth_index_at(t_meas, rxs)
                k = timed[i][1]
                if t_meas >= best.get(k, -math.inf):
                    best[k] = t_meas
                    out[k][tid] = {**msg, "_dt_s": t_meas - rxs[i]}
        return out

    def _with_carried(self) -> Iterator[tuple[int, _Tick, dict[str, tuple[int, dict[str, Any]]]]]:
        """Every tick in order (odometry without a tick re-filed by :meth:`_nearest_odom`), with each
        agent's newest (tick, odometry) up to it (one dict, updated as it goes: use it before the next
        item). Call with the lock."""
        carried: dict[str, tuple[int, dict[str, Any]]] = {}
        nearest = self._nearest_odom()
        by_time = self.estimate_pairing in ("time", "published") and bool(self._free_est)
        paired = self._paired_estimates() if by_time else {}
        ticks = sorted(set(self._ticks) | set(paired))
        for k in ticks:
            rec = self._ticks[k]
            if by_time:  # estimates without a tick: where their measurement time puts them, not where they came
                ests = {tid: e for tid, e in rec.estimates.items()
                        if not (tid in self._free_est and e.get("tick") is None)}
                ests.update(paired.get(k, {}))
                rec = dataclasses.replace(rec, estimates=ests)
            if self._free_odom:
                odom = {a: od for a, od in rec.odom.items() if a not in self._free_odom}
                odom.update(nearest.get(k, {}))
                rec = dataclasses.replace(rec, odom=odom)
            for a, od in rec.odom.items():
                carried[a] = (k, od)
            yield k, rec, carried

    def _agent_rows(self, k: int, rec: _Tick) -> list[dict[str, Any]]:
        rows = []
        apos = (rec.truth or {}).get("agents", {})
        for aid in sorted(set(apos) | set(rec.odom)):
            p = apos.get(aid) or rec.odom.get(aid, {})
            od = rec.odom.get(aid, {})
            tid = self._agent_target.get(aid, "")
            cmd = rec.cmds.get(aid)
            has_range = (aid, tid) in rec.ranges
            rows.append({"tick": k, "t_s": rec.t_s, "agent": aid, "target": tid, "x_m": p.get("x", math.nan),
                         "y_m": p.get("y", math.nan), "z_m": p.get("z", math.nan), "yaw_rad": od.get("yaw", math.nan),
                         "range_m": rec.ranges.get((aid, tid), math.nan),
                         "cmd_vx_mps": cmd["vx"] if cmd else math.nan, "cmd_vy_mps": cmd["vy"] if cmd else math.nan,
                         "cmd_mode": cmd["mode"] if cmd else "",
                         "range_virtual": int((aid, tid) in rec.virtual_ranges) if has_range else "",
                         "odom_offset_s": od.get("_offset_s", math.nan)})
        return rows

    def target_table(self) -> dict[str, dict[str, np.ndarray]]:
        """Per target: arrays ``tick``, ``est_err_m``, ``as_err_m`` over ticks that have truth."""
        with self._lock:
            rows = [row for k, r, carried in self._with_carried() if r.has_truth
                    for row in self._target_rows(k, r, carried)]
        out: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        for row in rows:
            d = out[row["target"]]
            for c in ("tick", "est_err_m", "as_err_m"):
                d[c].append(row[c])
        return {tid: {c: np.array(v) for c, v in d.items()} for tid, d in out.items()}

    def write(self, run_dir: Path) -> tuple[Path, Path]:
        """Write ``ticks.csv`` and ``agents.csv`` into ``run_dir``."""
        run_dir.mkdir(parents=True, exist_ok=True)
        with self._lock:
            trows: list[dict[str, Any]] = []
            arows: list[dict[str, Any]] = []
            for k, r, carried in self._with_carried():
                if r.has_truth or r.estimates:
                    trows.extend(self._target_rows(k, r, carried))
                    arows.extend(self._agent_rows(k, r))
        paths = (run_dir / "ticks.csv", run_dir / "agents.csv")
        for path, cols, rows in ((paths[0], TICK_COLUMNS, trows), (paths[1], AGENT_COLUMNS, arows)):
            with path.open("w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=cols)
                w.writeheader()
                for row in rows:
                    w.writerow({c: _fmt(row.get(c)) for c in cols})
        return paths

    # ------------------------------------------------------------------ live view
    def snapshot(self, steps: int | None, mode: str, wall_s: float, realtime_factor: float | None) -> StatusSnapshot:
        with self._lock:
            k = self.latest_truth_tick
            rec = self._ticks.get(k)
            est_rec = rec
            if rec is not None and not rec.estimates and (k - 1) in self._ticks:
                est_rec = self._ticks[k - 1]
            prev = self._ticks.get(k - 1)
            if rec is None:
                return StatusSnapshot(tick=max(k, 0), steps=steps, t_s=0.0, mode=mode, wall_s=wall_s,
                                      events=tuple(self.events)[-6:], realtime_factor=realtime_factor)
            merged = _Tick(t_s=rec.t_s, truth=rec.truth, estimates={**(est_rec.estimates if est_rec else {}),
                                                                     **rec.estimates},
                           cmds={**(est_rec.cmds if est_rec else {}), **rec.cmds},
                           # ranges: also the previous tick's virtual ones (a virtual range is filed under
                           # the tick of its odometry sample, which can be one behind the newest truth; a
                           # sensor's missing range stays a dropout)
                           ranges={**{p: prev.ranges[p] for p in (prev.virtual_ranges if prev else ())},
                                   **(est_rec.ranges if est_rec else {}), **rec.ranges},
                           odom={**(est_rec.odom if est_rec else {}), **rec.odom}, vtruth=dict(rec.vtruth),
                           virtual_ranges=(prev.virtual_ranges if prev else set())
                           | (est_rec.virtual_ranges if est_rec else set()) | rec.virtual_ranges)
            trows = self._target_rows(k, merged)
            arows = self._agent_rows(k, merged)
            events = tuple(self.events)[-6:]
        targets = tuple(TargetStatus(
            id=r["target"], true_x_m=_opt(r["target_x_m"]), true_y_m=_opt(r["target_y_m"]),
            est_x_m=_opt(r["est_x_m"]), est_y_m=_opt(r["est_y_m"]), est_err_m=_opt(r["est_err_m"]),
            as_err_m=_opt(r["as_err_m"]), health=r["health"] or None, min_info_eig=_opt(r["min_info_eig"]),
            n_agents=r["n_agents"]) for r in trows)
        agents = tuple(AgentStatus(
            id=r["agent"], target=r["target"] or None, x_m=r["x_m"], y_m=r["y_m"], range_m=_opt(r["range_m"]),
            cmd_vx_mps=_opt(r["cmd_vx_mps"]), cmd_vy_mps=_opt(r["cmd_vy_mps"]), cmd_mode=r["cmd_mode"] or None)
            for r in arows)
        return StatusSnapshot(tick=k, steps=steps, t_s=rec.t_s, mode=mode, wall_s=wall_s, targets=targets,
                              agents=agents, events=events, realtime_factor=realtime_factor)


ODOM_CARRY_TICKS = 5
"""An agent without truth is placed at its newest odometry up to this many ticks old."""


def _carried(carried: dict[str, tuple[int, dict[str, Any]]] | None, agent: str, k: int) -> dict[str, Any] | None:
    got = (carried or {}).get(agent)
    return got[1] if got is not None and k - got[0] <= ODOM_CARRY_TICKS else None


def _opt(x: Any) -> float | None:
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else float(x)


def _fmt(x: Any) -> Any:
    if isinstance(x, float):
        return "" if not math.isfinite(x) else repr(x)
    return x
