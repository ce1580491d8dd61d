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
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from groundstation.core.target import EscapingTarget, TargetParams, target_seed

FloatArray = NDArray[np.float64]

LANDING_SPEED_MPS = 0.5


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

    @property
    def taking_off(self) -> bool:
        return self.climb_to_m is not None

    def command(self, v_mps: tuple[float, float, float], yaw_rad: float | None) -> None:
        """A world-frame velocity set-point [m/s] and heading [rad] (None: keep the heading)."""
        lim = self.max_axis_speed_mps
        self.commanded_mps = np.clip(np.array(v_mps, dtype=float), -lim, lim)
        self.commanded_yaw_rad = yaw_rad
        self.body_mps = None
        self.yaw_rate_rad_s = 0.0

    def command_body(self, forward_mps: float, left_mps: float, up_mps: float, yaw_rate_rad_s: float) -> None:
        """A body-frame set-point, as a Tello's ``rc``: it stays fixed to the body while the vehicle turns."""
        lim = self.max_axis_speed_mps
        self.body_mps = np.clip(np.array([forward_mps, left_mps, up_mps], dtype=float), -lim, lim)
        self.yaw_rate_rad_s = yaw_rate_rad_s
        self.commanded_yaw_rad = None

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
        """Vehicles seen flying at the last physics step, with their height then [m]."""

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
        self._touchdowns(self.t_s)  # one stopped between steps (an emergency stop) touched down now
        out: dict[str, dict[str, float | None]] = {}
        for aid, v in self.vehicles.items():
            rec = dict(self.landings.get(aid, {}))
            if not rec and aid not in self._airborne:
                continue  # never flew
            if aid in self._airborne:  # in the air (again): no touchdown yet
                rec = {"landing_started_t_s": rec.get("landing_started_t_s") if v.landing else None,
                       "from_z_m": rec.get("from_z_m") if v.landing else None}
            t0, t1 = rec.get("landing_started_t_s"), rec.get("touchdown_t_s")
            out[aid] = {"landing_started_t_s": t0, "from_z_m": rec.get("from_z_m"), "touchdown_t_s": t1,
                        "descent_s": t1 - t0 if t0 is not None and t1 is not None else None,
                        "z_m": float(v.position_m[2])}
        return out

    def advance(self) -> None:
        """Integrate the rest of the tick (lockstep: commands are constant over it)."""
        if self._substep == 0 and all(v.response_lag_s == 0.0 and v.body_mps is None and v.climb_to_m is None
                                      and not v.landing for v in self.vehicles.values()):
            # Constant velocity over the tick: one exact step, x(k+1) = x(k) + v dt.
            for fn in self.before_substep:
                fn()
            self._watch_landings_before()
            for v in self.vehicles.values():
                v.integrate(self.dt_s)
            if self._airborne:
                self._touchdowns((self.tick + 1) * self.dt_s)
            self._finish_tick()
            return
        while not self.substep():
            pass

    def _finish_tick(self) -> None:
        self._substep = 0
        for tgt in self.targets.values():
            tgt.step(self.tick)
        self.tick += 1

    def truth(self) -> dict[str, object]:
        """Ground truth of the current tick, shaped as the ``truth`` bus payload (without v/t/seq)."""
        return {
            "tick": self.tick,
            "targets": {tid: {"x": float(t.position_m[0]), "y": float(t.position_m[1])}
                        for tid, t in self.targets.items()},
            "agents": {aid: {"x": float(v.position_m[0]), "y": float(v.position_m[1]), "z": float(v.position_m[2])}
                       for aid, v in self.vehicles.items()},
            "jumped": self.jumping_now(),
        }
