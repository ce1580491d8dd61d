"""The simulated world: vehicles, targets and range sensors. Pure (no I/O), seeded.

Frames and units: ``world`` frame (x east, y north, z up), metres, seconds,
m/s. One tick lasts ``dt_s``; the physics integrates ``substeps`` steps per tick
so that a command takes effect when it arrives (real-time mode) and, in
lockstep, a constant velocity ``u / dt_s`` held over a tick moves a vehicle by
exactly ``u`` (the paper's ``x(k+1) = x(k) + u(k)``).

Randomness: one ``numpy.random.Generator`` per concern, all derived from the
seed, so that (for instance) enabling range noise does not change the target's
jumps.
"""

from __future__ import annotations

import math
import operator
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from groundstation.core.target import EscapingTarget, TargetParams, target_seed

FloatArray = NDArray[np.float64]

LANDING_SPEED_MPS = 0.5

WATCH_QUEUE_LEN = 65536
"""The most keys a :meth:`SimWorld.watch_assignments` queue holds (beyond: its oldest are dropped)."""

_GROUND, _PLAIN, _LAGGED, _SLOW = 0, 1, 2, 3
"""How the fast path steps a vehicle: on the ground (velocity zeroed), flying at its set-point (instantly, or
with its response lag), or one by one (landing, climbing, body-frame set-point, unusual arrays)."""


def _clip(v: Iterable[float], lim: float) -> FloatArray:
    """``np.clip(np.array(v, dtype=float), -lim, lim)``, the same floats (NaN stays NaN), without numpy's calls
    for three numbers (a positive ``lim``; otherwise it is that np.clip)."""
    if lim > 0.0:
        return np.array([min(max(float(x), -lim), lim) for x in v])
    return np.clip(np.array(v, dtype=float), -lim, lim)


def _is_vec3(a: object) -> bool:
    return type(a) is np.ndarray and a.shape == (3,) and a.dtype == np.float64


@dataclass
class SimVehicle:
    """A point-mass multirotor with velocity control.

    position_m / velocity_mps: world frame. commanded_mps: the velocity set-point.
    response_lag_s: first-order time constant of the velocity response (0: instant).
    max_axis_speed_mps: the airframe's own per-axis limit.
    """

    agent_id: str
    position_m: FloatArray
    yaw_rad: float = math.pi / 2
    velocity_mps: FloatArray = field(default_factory=lambda: np.zeros(3))
    commanded_mps: FloatArray = field(default_factory=lambda: np.zeros(3))
    commanded_yaw_rad: float | None = None
    response_lag_s: float = 0.0
    max_axis_speed_mps: float = 5.0
    armed: bool = False
    flying: bool = False
    landing: bool = False
    battery_pct: float = 100.0
    body_mps: FloatArray | None = None
    """Body-frame set-point (forward, left, up) [m/s], when the vehicle is flown like a Tello (else None)."""
    yaw_rate_rad_s: float = 0.0
    climb_to_m: float | None = None
    """A timed take-off in progress: the altitude [m] being climbed to at ``climb_mps``."""
    climb_mps: float = 0.0

    def __setattr__(self, name: str, value: Any) -> None:
        # The world that steps this vehicle on its array fast path (SimWorld) is told of every assignment, so that
        # it reads the vehicle again before its next physics step. (In-place writes into position_m and
        # velocity_mps need no telling: while the world steps the vehicle they are views of its arrays.)
        object.__setattr__(self, name, value)
        owner = self.__dict__.get("_owner")
        if owner is not None:
            owner._touched(self)

    @property
    def taking_off(self) -> bool:
        return self.climb_to_m is not None

    def command(self, v_mps: tuple[float, float, float], yaw_rad: float | None) -> None:
        """A world-frame velocity set-point [m/s] and heading [rad] (None: keep the heading)."""
        lim = self.max_axis_speed_mps
        d = self.__dict__  # (four assignments, one report to the world that steps it)
        d["commanded_mps"] = _clip(v_mps, lim)
        d["commanded_yaw_rad"] = yaw_rad
        d["body_mps"] = None
        d["yaw_rate_rad_s"] = 0.0
        owner = d.get("_owner")
        if owner is not None:
            owner._touched(self)

    def command_body(self, forward_mps: float, left_mps: float, up_mps: float, yaw_rate_rad_s: float) -> None:
        """A body-frame set-point, as a Tello's ``rc``: it stays fixed to the body while the vehicle turns."""
        lim = self.max_axis_speed_mps
        d = self.__dict__
        d["body_mps"] = _clip((forward_mps, left_mps, up_mps), lim)
        d["yaw_rate_rad_s"] = yaw_rate_rad_s
        d["commanded_yaw_rad"] = None
        owner = d.get("_owner")
        if owner is not None:
            owner._touched(self)

    def integrate(self, dt_s: float) -> None:
        if not self.flying:
            self.velocity_mps = np.zeros(3)
            return
        if self.body_mps is not None:
            self.yaw_rad = math.remainder(self.yaw_rad + self.yaw_rate_rad_s * dt_s, math.tau)
            c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            f, left, up = self.body_mps
            target = np.array([c * f - s * left, s * f + c * left, up])
        else:
            target = self.commanded_mps
        if self.climb_to_m is not None:
            target = np.array([0.0, 0.0, self.climb_mps])
        if self.landing:
            target = np.array([0.0, 0.0, -LANDING_SPEED_MPS])
        if self.response_lag_s > 0.0:
            a = 1.0 - math.exp(-dt_s / self.response_lag_s)
            self.velocity_mps = self.velocity_mps + a * (target - self.velocity_mps)
        else:
            self.velocity_mps = target.copy()
        self.position_m = self.position_m + self.velocity_mps * dt_s
        if self.climb_to_m is not None and self.position_m[2] >= self.climb_to_m:
            self.position_m[2] = self.climb_to_m
            self.velocity_mps = np.zeros(3)
            self.climb_to_m = None
            self.commanded_mps = np.zeros(3)
        if self.commanded_yaw_rad is not None:
            self.yaw_rad = self.commanded_yaw_rad
        if self.landing and self.position_m[2] <= 0.0:
            self.position_m[2] = 0.0
            self.velocity_mps = np.zeros(3)
            self.flying = False
            self.armed = False
            self.landing = False


@dataclass(frozen=True)
class RangeSample:
    """What a range sensor produced at one tick: None when the reading dropped out."""

    target_id: str
    range_m: float | None
    sigma_m: float
    tick: int
    t_s: float


class SimWorld:
    """Vehicles, targets and sensors, advanced one tick at a time."""

    def __init__(
        self,
        dt_s: float,
        vehicles: dict[str, SimVehicle],
        targets: dict[str, TargetParams],
        seed: int,
        range_noise_m: float = 0.0,
        dropout_probability: float = 0.0,
        substeps: int = 1,
        fast: bool = True,
    ) -> None:
        self.dt_s = dt_s
        self.substeps = max(1, int(substeps))
        self.vehicles = vehicles
        root = np.random.SeedSequence(seed)
        _target_seq, noise_seq, drop_seq = root.spawn(3)  # child 0: the targets' branch (target_seed)
        self.targets = {
            tid: EscapingTarget(p, np.random.default_rng(target_seed(seed, i)))
            for i, (tid, p) in enumerate(targets.items())
        }
        self.range_noise_m = range_noise_m
        self.dropout_probability = dropout_probability
        self._noise_rng = np.random.default_rng(noise_seq)
        self._drop_rng = np.random.default_rng(drop_seq)
        self.tick = 0
        self._substep = 0
        self.range_targets: dict[str, tuple[str, ...]] = {}
        """Per agent, the targets its range sensor measures (absent: every target)."""
        self._sensed: dict[str, tuple[tuple[str, ...], int, list[str]]] = {}
        """Per agent: (its ``range_targets`` entry, the number of targets then, the targets it senses in order)."""
        self.before_substep: list[Callable[[], None]] = []
        """Called before every physics step (a SITL link's watchdog and set-point stream run here)."""
        self.tick_listeners: list[Callable[[], None]] = []
        """Called by :meth:`notify_tick` when a tick's state is ready (a SITL link pushes telemetry)."""
        self.landings: dict[str, dict[str, float | None]] = {}
        """Per vehicle, its latest landing as the physics saw it: ``landing_started_t_s`` (None: it came down
        without a landing phase, e.g. an emergency stop), ``from_z_m``, then ``touchdown_t_s`` (simulated
        time at the end of the physics step in which it touched down). See :meth:`landing_report`."""
        self._airborne: dict[str, float] = {}
        """Vehicles seen flying at the last physics step, with their height then [m] (per vehicle: without the
        fast path; with it, in ``_air`` and ``_zb``)."""
        # The fast path: the vehicles' state as arrays, stepped all at once (see _step_fast).
        self._fast = fast
        self._vlist: list[SimVehicle] = []
        self._keys: list[str] = []
        self._dirty: deque[int] = deque()
        self._watchers: list[deque[str]] = []
        if fast:
            self._adopt()

    # ------------------------------------------------------------------ the fast path's bookkeeping
    @property
    def tracks_assignments(self) -> bool:
        """Whether :meth:`watch_assignments` queues see every assignment to a vehicle's attributes (the fast
        path is on: every vehicle of :attr:`vehicles` reports to this world)."""
        return self._fast

    def watch_assignments(self) -> deque[str]:
        """A queue that gets the key (in :attr:`vehicles`) of every vehicle an attribute of which is assigned
        from now on (while :attr:`tracks_assignments`; all of them at once when the vehicles change). The
        reader pops from it; a SITL link uses it to leave the vehicles nothing happened to alone. It holds
        :data:`WATCH_QUEUE_LEN` keys at most: a full queue has lost its oldest ones (read it as "any vehicle
        may have changed")."""
        q: deque[str] = deque(self._keys, maxlen=WATCH_QUEUE_LEN)
        self._watchers.append(q)
        return q

    def _touched(self, v: SimVehicle) -> None:
        """A vehicle's attribute was assigned (:meth:`SimVehicle.__setattr__`; any thread)."""
        d = v.__dict__
        if not d.get("_to_sync"):  # (once until the next _sync reads it: a world nobody steps does not grow)
            d["_to_sync"] = True
            self._dirty.append(d["_slot"])
        if self._watchers:
            key = v.__dict__["_key"]
            for q in self._watchers:
                q.append(key)

    def _release(self) -> None:
        for v in self._vlist:
            if v.__dict__.get("_owner") is self:
                object.__setattr__(v, "_owner", None)

    def _adopt(self) -> None:
        """Take the vehicles of :attr:`vehicles` (again): arrays for their state, and every vehicle reporting
        its assignments here. A vehicle another world steps this way turns the fast path off here."""
        prev_air = self._airborne_map() if self._vlist else dict(self._airborne)
        self._release()
        vl, keys = list(self.vehicles.values()), list(self.vehicles)
        if any(v.__dict__.get("_owner") not in (None, self) for v in vl):
            self._fast, self._vlist, self._keys, self._airborne = False, [], [], prev_air
            return
        n = len(vl)
        self._vlist, self._keys = vl, keys
        self._P, self._V, self._C = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        self._pv = [self._P[i] for i in range(n)]
        self._vv = [self._V[i] for i in range(n)]
        self._cat = [_SLOW] * n
        self._lag = [0.0] * n
        self._lock_ok = [False] * n
        self._air = np.zeros(n, dtype=bool)
        self._zb = np.zeros(n)
        for i, k in enumerate(keys):
            if k in prev_air:
                self._air[i], self._zb[i] = True, prev_air[k]
        self._airborne = {}
        self._yaw_pending: list[tuple[SimVehicle, float]] = []
        self._lag_a: dict[float, FloatArray] = {}
        for i, (k, v) in enumerate(zip(keys, vl, strict=True)):
            object.__setattr__(v, "_to_sync", True)
            object.__setattr__(v, "_slot", i)
            object.__setattr__(v, "_key", k)
            object.__setattr__(v, "_owner", self)
        self._dirty = deque(range(n))
        self._synced: set[int] = set()
        for q in self._watchers:
            q.extend(keys)
        self._reindex()

    def _reindex(self) -> None:
        cat = self._cat
        self._i_plain = np.array([i for i, c in enumerate(cat) if c == _PLAIN], dtype=np.intp)
        self._i_lag = np.array([i for i, c in enumerate(cat) if c == _LAGGED], dtype=np.intp)
        self._i_ground = np.array([i for i, c in enumerate(cat) if c == _GROUND], dtype=np.intp)
        self._i_fly = np.array([i for i, c in enumerate(cat) if c in (_PLAIN, _LAGGED)], dtype=np.intp)
        self._slow = [i for i, c in enumerate(cat) if c == _SLOW]
        self._all_plain = len(self._i_plain) == len(cat)
        self._lock_bad = self._lock_ok.count(False)
        self._lag_a = {}

    def _sync(self) -> None:
        """Read again every vehicle assigned to since the last call (and all, if :attr:`vehicles` changed),
        adding their indices to ``_synced`` (for the next watch's touchdowns). A vehicle in the common state
        (flying at a velocity set-point, or on the ground) gets rows of the world's arrays as its
        ``position_m`` / ``velocity_mps``; the others are stepped one by one (:meth:`SimVehicle.integrate`)."""
        vl = self._vlist
        if len(self.vehicles) != len(vl) or not all(map(operator.is_, self.vehicles.values(), vl)):
            self._adopt()
            if not self._fast:
                return
            vl = self._vlist
        dq = self._dirty
        if not dq:
            return
        seen = self._synced
        changed = False
        P, V, C, pv, vv, cat = self._P, self._V, self._C, self._pv, self._vv, self._cat
        while dq:
            i = dq.popleft()
            seen.add(i)
            v = vl[i]
            d = v.__dict__
            d["_to_sync"] = False  # (before reading it: an assignment from now on queues it again)
            p, vel = d["position_m"], d["velocity_mps"]
            if not v.flying and _is_vec3(p) and _is_vec3(vel):
                c = _GROUND
                if p is not pv[i]:
                    P[i] = p
                    object.__setattr__(v, "position_m", pv[i])
                if vel is not vv[i]:
                    V[i] = vel  # (zeroed by the next step, as integrate does)
                    object.__setattr__(v, "velocity_mps", vv[i])
            elif (not v.flying or v.landing or v.body_mps is not None or v.climb_to_m is not None
                  or not (_is_vec3(p) and _is_vec3(vel) and _is_vec3(d["commanded_mps"]))):
                c = _SLOW
            else:
                lag = v.response_lag_s
                c = _LAGGED if lag > 0.0 else _PLAIN
                if c == _LAGGED and lag != self._lag[i]:
                    self._lag[i] = lag
                    changed = True
                if p is not pv[i]:
                    P[i] = p
                    object.__setattr__(v, "position_m", pv[i])
                if vel is not vv[i]:
                    V[i] = vel
                    object.__setattr__(v, "velocity_mps", vv[i])
                C[i] = d["commanded_mps"]  # (copied, never a view: assign commanded_mps, do not write into it)
                if v.commanded_yaw_rad is not None:
                    self._yaw_pending.append((v, v.commanded_yaw_rad))
            ok = v.response_lag_s == 0.0 and v.body_mps is None and v.climb_to_m is None and not v.landing
            if c != cat[i] or ok != self._lock_ok[i]:
                cat[i], self._lock_ok[i] = c, ok
                changed = True
        if changed:
            self._reindex()

    def _lag_factor(self, h: float) -> FloatArray:
        a = self._lag_a.get(h)
        if a is None:  # per vehicle as integrate computes it (math.exp, not numpy's)
            a = self._lag_a[h] = np.array([1.0 - math.exp(-h / self._lag[i]) for i in self._i_lag])[:, None]
        return a

    def _watch_fast(self) -> None:
        """:meth:`_watch_landings_before` on the fast path (after :meth:`_sync`)."""
        P, air, zb, vl = self._P, self._air, self._zb, self._vlist
        idx = self._i_fly
        if idx.size:
            air[idx] = True
            zb[idx] = P[idx, 2]
        t = None
        for i in self._slow:
            v = vl[i]
            if v.flying:
                z = float(v.position_m[2])
                air[i], zb[i] = True, z
                if v.landing:
                    key = self._keys[i]
                    rec = self.landings.get(key)
                    if rec is None or rec.get("touchdown_t_s") is not None:
                        t = self.t_s if t is None else t
                        self.landings[key] = {"landing_started_t_s": t, "from_z_m": z}
        synced, self._synced = self._synced, set()
        gone = [i for i in sorted(synced) if air[i] and not vl[i].flying]
        if gone:
            self._touched_down(gone, self.t_s)

    def _touched_down(self, idx: Iterable[int], t_s: float) -> None:
        """Record, at ``t_s``, each of ``idx`` (vehicles seen flying, and not flying any more)."""
        for i in idx:
            self._air[i] = False
            key = self._keys[i]
            rec = self.landings.get(key)
            if rec is None or rec.get("touchdown_t_s") is not None:
                rec = self.landings[key] = {"landing_started_t_s": None, "from_z_m": float(self._zb[i])}
            rec["touchdown_t_s"] = t_s

    def _airborne_map(self) -> dict[str, float]:
        """The vehicles seen flying at the last physics step, with their height then [m]."""
        if not self._fast:
            return self._airborne
        return {self._keys[i]: float(self._zb[i]) for i in np.flatnonzero(self._air)}

    def _step_fast(self, h: float) -> None:
        """Integrate every vehicle over ``h`` [s]: those in the common state all at once, with the arithmetic of
        :meth:`SimVehicle.integrate` element by element (so bit for bit the same), the others one by one."""
        P, V, C = self._P, self._V, self._C
        if self._all_plain:
            np.copyto(V, C)
            P += V * h
        else:
            i0 = self._i_plain
            if i0.size:
                V[i0] = C[i0]
                P[i0] = P[i0] + V[i0] * h
            il = self._i_lag
            if il.size:
                a = self._lag_factor(h)
                V[il] = V[il] + a * (C[il] - V[il])
                P[il] = P[il] + V[il] * h
            ig = self._i_ground
            if ig.size:
                V[ig] = 0.0
            vl = self._vlist
            for i in self._slow:
                vl[i].integrate(h)
        if self._yaw_pending:
            for v, yaw in self._yaw_pending:
                object.__setattr__(v, "yaw_rad", yaw)
            self._yaw_pending.clear()

    def _after_step_fast(self, t_s: float) -> None:
        if self._slow:
            vl, air = self._vlist, self._air
            gone = [i for i in self._slow if air[i] and not vl[i].flying]
            if gone:
                self._touched_down(gone, t_s)

    def notify_tick(self) -> None:
        """Tell the listeners (the SITL links) that the current tick's state is ready to be measured."""
        for fn in self.tick_listeners:
            fn()

    @property
    def t_s(self) -> float:
        return (self.tick + self._substep / self.substeps) * self.dt_s

    def sense(self, agent_id: str) -> list[RangeSample]:
        """Range readings of one agent at the current tick (draws noise): to the targets in
        ``range_targets[agent_id]`` (the target of its team), or to every target if unset."""
        veh = self.vehicles[agent_id]
        out = []
        wanted = self.range_targets.get(agent_id)
        for tid in self._sensed_targets(agent_id, wanted):
            tgt = self.targets[tid]
            d = float(np.linalg.norm(veh.position_m[:2] - tgt.position_m))
            noise = float(self._noise_rng.normal(0.0, self.range_noise_m)) if self.range_noise_m > 0 else 0.0
            dropped = self.dropout_probability > 0 and float(self._drop_rng.random()) < self.dropout_probability
            out.append(RangeSample(tid, None if dropped else abs(d + noise), self.range_noise_m, self.tick, self.t_s))
        return out

    def sense_many(self, agent_ids: Sequence[str]) -> tuple[list[int], list[str], list[float | None]]:
        """``[self.sense(a) for a in agent_ids]`` at once, flattened: per reading, the index in ``agent_ids`` of
        the agent, the target, and the range [m] (None: dropped out), in the order :meth:`sense` would give them
        one agent after the other, with the same draws and the same arithmetic (every reading's ``sigma_m`` is
        :attr:`range_noise_m`, its tick and time the current ones)."""
        plan = self._sense_plan(agent_ids)
        agent_ix, target_ix, tids = plan[1], plan[2], plan[3]
        n = len(tids)
        if n == 0:
            return [], [], []
        xy = self._positions(agent_ids)[:, :2]
        tp = np.array([t.position_m for t in self.targets.values()], dtype=float).reshape(-1, 2)
        d = xy[agent_ix] - tp[target_ix]
        r = np.sqrt(np.vecdot(d, d))  # = np.linalg.norm of each row: the same dot product, then sqrt
        sigma, p_drop = self.range_noise_m, self.dropout_probability
        noise = self._noise_rng.normal(0.0, sigma, size=n) if sigma > 0 else 0.0
        out: list[float | None] = np.abs(r + noise).tolist()
        if p_drop > 0:
            for i in np.flatnonzero(self._drop_rng.random(size=n) < p_drop).tolist():
                out[i] = None
        return plan[4], tids, out

    def _sense_plan(self, agent_ids: Sequence[str]) -> tuple[Any, ...]:
        """Who senses what (agent and target indices, in :meth:`sense`'s order), kept while the agents, their
        ``range_targets`` entries and the targets stay the same."""
        entries = list(map(self.range_targets.get, agent_ids))
        plan = getattr(self, "_plan", None)
        if (plan is not None and plan[0] == len(self.targets) and len(plan[5]) == len(entries)
                and plan[6] == agent_ids and all(map(operator.is_, entries, plan[5]))):
            return plan
        order = {tid: j for j, tid in enumerate(self.targets)}
        who: list[int] = []
        tids: list[str] = []
        for i, (a, wanted) in enumerate(zip(agent_ids, entries, strict=True)):
            for tid in self._sensed_targets(a, wanted):
                who.append(i)
                tids.append(tid)
        plan = (len(self.targets), np.array(who, dtype=np.intp), np.array([order[t] for t in tids], dtype=np.intp),
                tids, who, entries, list(agent_ids))
        self._plan = plan
        return plan

    def kinematics(self, agent_ids: Sequence[str]) -> tuple[FloatArray, FloatArray, list[float]]:
        """Positions [m] and velocities [m/s] (world frame, one row per agent) and headings [rad] of
        ``agent_ids``, read now: the vehicles' ``position_m``, ``velocity_mps`` and ``yaw_rad``."""
        return self._positions(agent_ids), self._positions(agent_ids, "velocity_mps"), \
            [self.vehicles[a].yaw_rad for a in agent_ids]

    def _positions(self, agent_ids: Sequence[str], attr: str = "position_m") -> FloatArray:
        """The ``position_m`` (or ``velocity_mps``) of ``agent_ids`` as rows, read now."""
        if self._fast:
            self._sync()
        if not self._fast:
            return np.array([getattr(self.vehicles[a], attr) for a in agent_ids], dtype=float).reshape(-1, 3)
        rows = self._rows_of(agent_ids)
        out = (self._P if attr == "position_m" else self._V)[rows]
        if self._slow:  # the vehicles stepped one by one have arrays of their own
            vl = self._vlist
            for j, i in enumerate(rows.tolist()):
                if self._cat[i] == _SLOW:
                    out[j] = getattr(vl[i], attr)
        return out

    def _rows_of(self, agent_ids: Sequence[str]) -> NDArray[np.intp]:
        cached = getattr(self, "_rows_cache", None)
        if cached is not None and cached[0] == agent_ids and cached[2] is self._vlist:
            return cached[1]
        ix = {k: i for i, k in enumerate(self._keys)}
        rows = np.array([ix[a] for a in agent_ids], dtype=np.intp)
        self._rows_cache = (list(agent_ids), rows, self._vlist)
        return rows

    def _sensed_targets(self, agent_id: str, wanted: tuple[str, ...] | None) -> Iterable[str]:
        """The targets ``agent_id`` senses, in the order of :attr:`targets` (the order the noise and dropout
        draws are made in): ``wanted``'s, or every target. Kept per agent (until its ``range_targets`` entry or
        the targets change), so a tick of N agents among N/2 targets costs O(N), not O(N**2) (1000 agents:
        ~37 ms a tick before)."""
        if wanted is None:
            return self.targets
        got = self._sensed.get(agent_id)
        if got is None or got[0] is not wanted or got[1] != len(self.targets):
            got = (wanted, len(self.targets), [tid for tid in self.targets if tid in wanted])
            self._sensed[agent_id] = got
        return got[2]

    def jumping_now(self) -> list[str]:
        """Targets whose displacement at the current tick includes a jump (the paper's k_m)."""
        return [tid for tid, t in self.targets.items() if t.next_jump_tick == self.tick]

    def _watch_landings_before(self) -> None:
        """Before a physics step: note who flies and who has begun to land (at the current time)."""
        for aid, v in self.vehicles.items():
            if v.flying:
                self._airborne[aid] = float(v.position_m[2])
                rec = self.landings.get(aid)
                if v.landing and (rec is None or rec.get("touchdown_t_s") is not None):
                    self.landings[aid] = {"landing_started_t_s": self.t_s, "from_z_m": float(v.position_m[2])}
        if self._airborne:
            self._touchdowns(self.t_s)

    def _touchdowns(self, t_s: float) -> None:
        """Record, at ``t_s``, every vehicle that was flying and is not any more."""
        for aid in [a for a in self._airborne if not self.vehicles[a].flying]:
            z = self._airborne.pop(aid)
            rec = self.landings.get(aid)
            if rec is None or rec.get("touchdown_t_s") is not None:
                rec = self.landings[aid] = {"landing_started_t_s": None, "from_z_m": z}
            rec["touchdown_t_s"] = t_s

    def substep(self) -> bool:
        """Integrate one physics substep; returns True when that completed a tick."""
        h = self.dt_s / self.substeps
        for fn in self.before_substep:
            fn()
        if self._fast:
            self._sync()
            if self._fast:
                self._watch_fast()
                self._step_fast(h)
                self._substep += 1
                self._after_step_fast(self.t_s)
                if self._substep < self.substeps:
                    return False
                self._finish_tick()
                return True
        self._watch_landings_before()
        for v in self.vehicles.values():
            v.integrate(h)
        self._substep += 1
        if self._airborne:
            self._touchdowns(self.t_s)
        if self._substep < self.substeps:
            return False
        self._finish_tick()
        return True

    def landing_report(self) -> dict[str, dict[str, float | None]]:
        """Per vehicle that has flown: its latest landing (see :attr:`landings`), ``descent_s`` (touchdown minus
        landing start) and its height now (``z_m``); a vehicle still in the air has ``touchdown_t_s`` None."""
        if self._fast:
            self._sync()
        if self._fast:  # one stopped between steps (an emergency stop) touched down now
            vl = self._vlist
            self._touched_down([i for i in np.flatnonzero(self._air) if not vl[i].flying], self.t_s)
        else:
            self._touchdowns(self.t_s)
        airborne = self._airborne_map()
        out: dict[str, dict[str, float | None]] = {}
        for aid, v in self.vehicles.items():
            rec = dict(self.landings.get(aid, {}))
            if not rec and aid not in airborne:
                continue  # never flew
            if aid in airborne:  # in the air (again): no touchdown yet
                rec = {"landing_started_t_s": rec.get("landing_started_t_s") if v.landing else None,
                       "from_z_m": rec.get("from_z_m") if v.landing else None}
            t0, t1 = rec.get("landing_started_t_s"), rec.get("touchdown_t_s")
            out[aid] = {"landing_started_t_s": t0, "from_z_m": rec.get("from_z_m"), "touchdown_t_s": t1,
                        "descent_s": t1 - t0 if t0 is not None and t1 is not None else None,
                        "z_m": float(v.position_m[2])}
        return out

    def advance(self) -> None:
        """Integrate the rest of the tick (lockstep: commands are constant over it)."""
        if self._fast:
            self._sync()
        if self._fast:
            if self._substep == 0 and self._lock_bad == 0:
                for fn in self.before_substep:
                    fn()
                self._sync()
                if self._fast:
                    self._watch_fast()
                    self._step_fast(self.dt_s)
                    self._after_step_fast((self.tick + 1) * self.dt_s)
                    self._finish_tick()
                    return
                self._watch_landings_before()  # (the vehicles changed in a callback: one by one from here)
                self._one_step_each()
                return
            while not self.substep():
                pass
            return
        if self._substep == 0 and all(v.response_lag_s == 0.0 and v.body_mps is None and v.climb_to_m is None
                                      and not v.landing for v in self.vehicles.values()):
            # Constant velocity over the tick: one exact step, x(k+1) = x(k) + v dt.
            for fn in self.before_substep:
                fn()
            self._watch_landings_before()
            self._one_step_each()
            return
        while not self.substep():
            pass

    def _one_step_each(self) -> None:
        for v in self.vehicles.values():
            v.integrate(self.dt_s)
        if self._airborne:
            self._touchdowns((self.tick + 1) * self.dt_s)
        self._finish_tick()

    def _finish_tick(self) -> None:
        self._substep = 0
        for tgt in self.targets.values():
            tgt.step(self.tick)
        self.tick += 1

    def truth(self) -> dict[str, object]:
        """Ground truth of the current tick, shaped as the ``truth`` bus payload (without v/t/seq)."""
        if self._fast:
            self._sync()
        if self._fast and len(self._keys) > 8:  # (the same floats, read as rows)
            tp = np.array([t.position_m for t in self.targets.values()], dtype=float).reshape(-1, 2).tolist()
            return {
                "tick": self.tick,
                "targets": {tid: {"x": x, "y": y} for tid, (x, y) in zip(self.targets, tp, strict=True)},
                "agents": {aid: {"x": x, "y": y, "z": z}
                           for aid, (x, y, z) in zip(self._keys, self._positions(self._keys).tolist(), strict=True)},
                "jumped": self.jumping_now(),
            }
        return {
            "tick": self.tick,
            "targets": {tid: {"x": float(t.position_m[0]), "y": float(t.position_m[1])}
                        for tid, t in self.targets.items()},
            "agents": {aid: {"x": float(v.position_m[0]), "y": float(v.position_m[1]), "z": float(v.position_m[2])}
                       for aid, v in self.vehicles.items()},
            "jumped": self.jumping_now(),
        }
