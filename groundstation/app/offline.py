"""Offline simulation: the service's math and the SITL world in one loop, without the bus.

For parameter sweeps and the estimator benchmark (hundreds of seeds x thousands of
ticks), where the bus would only add time. It runs the same pieces as a lockstep
dry run (the SITL world and its sensors, the configured estimator, the excitation
boost, the DASC, the safety filter, the driver's clamp) in the same order, and a
test checks that it reproduces a lockstep run over Zenoh tick for tick. Pure: no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from groundstation.config import Config
from groundstation.core.batch_window import BatchPaperTpe, BatchWindowEstimator
from groundstation.core.controller import as_error
from groundstation.core.encircle import BoostState, team_commands
from groundstation.core.estimator import Estimate, PaperTpe
from groundstation.core.estimators import make_estimator
from groundstation.core.virtual_target import VirtualTarget
from groundstation.sitl.build import build_world


@dataclass
class TargetTrace:
    """Per-tick errors of one target [m], ticks 0 .. steps - 1, and its jump ticks."""

    est_err_m: np.ndarray
    as_err_m: np.ndarray
    jumps: list[int]
    health: list[str]
    agents_m: np.ndarray
    """(steps, N, 2) team positions [m, world xy] at each tick."""
    target_m: np.ndarray
    """(steps, 2) true target position [m]."""
    estimate_m: np.ndarray | None = None
    """(steps, 2) the estimate of each tick [m] (what the controller was given)."""
    covariance_m2: np.ndarray | None = None
    """(steps, 2, 2) the estimate's reported covariance [m^2] (the estimator's own scaling)."""
    ranges_m: np.ndarray | None = None
    """(steps, N) the ranges measured at each tick [m] (NaN: dropped), whenever they were delivered."""


def simulate(cfg: Config, steps: int | None = None, oracle: bool = False, range_latency_s: float = 0.0,
             latency_aware: bool = True, batched: bool = False) -> dict[str, TargetTrace]:
    """Run ``steps`` ticks (default ``sim.steps``) of the config's scenario; per-target traces.

    oracle: a study of the controller alone (not a real run): the controller is given the true
    target position and drift velocity (the displacement of the tick without its jump, per second)
    instead of the estimator's (which still runs, for its health; ``est_err_m`` is then 0).
    range_latency_s: each range reaches the estimator this long after it was taken [s] (a camera's
        latency): at the first tick at least that much later, with the agents' positions at the
        range's time (as the service's time alignment gives them). latency_aware: the estimator is
        told each range's measurement time (``range_t_s``; the paper's TPE has no time and ignores
        it); False: the range is taken as of the tick it arrives at, as the service does today.
    batched: every team's estimator update of a tick in one vectorized call
        (:mod:`groundstation.core.batch_window`: ``paper`` and ``window`` estimators, ranges on time;
        the same results to the last bit, ``tests/unit/test_batch_estimators.py``); the controller
        still runs team by team.
    Raises ValueError for what it does not model: a ranges-lost search (``service.search_yaw_rate_rad_s``).
    """
    steps = cfg.sim.steps if steps is None else steps
    if not (range_latency_s >= 0.0 and math.isfinite(range_latency_s)):
        raise ValueError(f"range_latency_s must be a finite number >= 0, got {range_latency_s}")
    if cfg.service.search_yaw_rate_rad_s and cfg.service.ranges_lost_hold_s > 0:
        raise ValueError("service.search_yaw_rate_rad_s: the offline loop models the ranges-lost hold but not "
                         "its search (groundstation/core/search.py); set it to 0 here, or run the service "
                         "(groundstation --sitl) to see the search")
    world = build_world(cfg)
    for v in world.vehicles.values():  # take-off, as the SITL driver does it
        v.armed, v.flying = True, True
        v.position_m[2] = cfg.limits.altitude_m
    teams = {t.id: (t, make_estimator(cfg.estimator.kind, cfg.estimator, cfg.estimator.window,
                                          t.initial_estimate_m)) for t in cfg.targets}
    batch = _make_batch(cfg, range_latency_s) if batched else None
    team_row = {t.id: i for i, t in enumerate(cfg.targets)}
    boost = {t.id: BoostState() for t in cfg.targets}
    last_v: dict[str, tuple[float, float, float]] = {}
    ranged_s: dict[str, float] = {}  # each agent's last commanded velocity, as the service keeps it
    # a virtual target's ranges come from the service's model, as in a lockstep run (the world senses nothing)
    virtual = {t.id: VirtualTarget(t.motion, cfg.dt_s, cfg.sim.seed, i, cfg.sim.range_noise_m,
                                   cfg.sim.dropout_probability) for i, t in enumerate(cfg.targets) if t.virtual}
    est_err = {t.id: np.full(steps, np.nan) for t in cfg.targets}
    as_err = {t.id: np.full(steps, np.nan) for t in cfg.targets}
    health: dict[str, list[str]] = {t.id: [] for t in cfg.targets}
    agents_m = {t.id: np.full((steps, len(t.agents), 2), np.nan) for t in cfg.targets}
    target_m = {t.id: np.full((steps, 2), np.nan) for t in cfg.targets}
    estimate_m = {t.id: np.full((steps, 2), np.nan) for t in cfg.targets}
    cov_m2 = {t.id: np.full((steps, 2, 2), np.nan) for t in cfg.targets}
    ranges_m = {t.id: np.full((steps, len(t.agents)), np.nan) for t in cfg.targets}
    # ranges taken but not yet delivered: (measurement time [s], positions (N, 2), ranges (N,))
    pending: dict[str, list[tuple[float, np.ndarray, np.ndarray]]] = {t.id: [] for t in cfg.targets}
    lim = cfg.limits.max_axis_speed_mps
    for k in range(steps):
        t_s = world.t_s
        sensed = {aid: {s.target_id: s for s in world.sense(aid)} for aid in world.vehicles}
        batch_est = _batch_step(batch, cfg, world, sensed, virtual, k, team_row) if batch is not None else {}
        for tid, (tcfg, estimator) in teams.items():
            members = [a for a in tcfg.agents if a in world.vehicles]
            if not members:
                continue
            pos = np.array([world.vehicles[a].position_m[:2] for a in members])
            if batch is not None:  # measured once, by the batched step
                rng = batch_est[tid][1][: len(members)]
            elif tid in virtual:
                vr = [virtual[tid].measure(p, k) for p in pos]
                rng = np.array([r.range_m if r is not None and r.range_m is not None else np.nan for r in vr])
            else:
                rng = np.array([(sensed[a][tid].range_m if sensed[a][tid].range_m is not None else np.nan)
                                for a in members])
            ranges_m[tid][k, : len(members)] = rng
            if range_latency_s > 0.0:
                pending[tid].append((t_s, pos.copy(), rng))
                due = [m for m in pending[tid] if m[0] + range_latency_s <= t_s + 1e-9]
                pending[tid] = [m for m in pending[tid] if m[0] + range_latency_s > t_s + 1e-9]
                if due:
                    at_pos = np.vstack([m[1] for m in due])
                    rng = np.concatenate([m[2] for m in due])
                    rng_t = np.concatenate([np.full(len(m[2]), m[0]) for m in due])
                else:  # nothing arrived this tick: a tick without ranges
                    at_pos, rng, rng_t = pos, np.full(len(members), np.nan), np.full(len(members), t_s)
            else:
                at_pos, rng_t = pos, None
            if int(np.count_nonzero(np.isfinite(rng))) >= 2 or tid not in ranged_s:
                ranged_s[tid] = t_s  # as the service: service.ranges_lost_hold_s
            if batch is not None:
                est = batch_est[tid][0]
            elif rng_t is not None and latency_aware and not isinstance(estimator, PaperTpe):
                est = estimator.update(at_pos, rng, t_s, cfg.sim.range_noise_m, range_t_s=rng_t)
            else:
                est = estimator.update(at_pos, rng, t_s, cfg.sim.range_noise_m)  # as the service in lockstep
            truth = world.targets[tid].position_m
            if oracle:
                tp = world.targets[tid].params
                a = tp.drift_rad_per_tick * world.tick
                drift = tp.drift_m * np.array([math.cos(a), math.sin(a)]) / cfg.dt_s
                est = dataclasses.replace(est, position_m=truth.copy(), velocity_mps=drift)
            est_err[tid][k] = float(np.linalg.norm(truth - est.position_m))
            as_err[tid][k] = float(np.linalg.norm(as_error(pos, truth)))
            health[tid].append(est.health.value)
            agents_m[tid][k, : len(members)] = pos
            target_m[tid][k] = truth
            estimate_m[tid][k] = est.position_m
            cov_m2[tid][k] = est.covariance
            tc = team_commands(k, pos, [float(world.vehicles[a].position_m[2]) for a in members], est.position_m,
                               est.health, boost[tid], cfg.controller, cfg.limits, cfg.dt_s,
                               [last_v.get(a) for a in members], est.velocity_mps)
            hold_s = cfg.service.ranges_lost_hold_s
            if hold_s > 0 and t_s - ranged_s[tid] > hold_s:  # ranges lost: the team holds position
                for a in members:
                    world.vehicles[a].command((0.0, 0.0, 0.0), None)
                    last_v[a] = (0.0, 0.0, 0.0)
                continue
            for a, f, yaw in zip(members, tc.commands, tc.yaw_rad, strict=True):
                last_v[a] = (f.vx_mps, f.vy_mps, f.vz_mps)
                world.vehicles[a].command((max(-lim, min(lim, f.vx_mps)), max(-lim, min(lim, f.vy_mps)),
                                           max(-lim, min(lim, f.vz_mps))), float(yaw))
        world.advance()
    return {tid: TargetTrace(est_err[tid], as_err[tid], list(world.targets[tid].jump_ticks), health[tid],
                             agents_m[tid], target_m[tid], estimate_m[tid], cov_m2[tid], ranges_m[tid])
            for tid in teams}


def _make_batch(cfg: Config, range_latency_s: float) -> BatchWindowEstimator | BatchPaperTpe:
    """One batched estimator for every team of ``cfg`` (rows in ``cfg.targets`` order, teams padded with
    missing ranges to the largest team)."""
    kind = cfg.estimator.kind
    if kind not in ("window", "paper"):
        raise ValueError(f"batched=True runs the 'window' and 'paper' estimators, not estimator.kind {kind!r}")
    if range_latency_s > 0.0:
        raise ValueError("batched=True takes ranges on time (range_latency_s = 0)")
    n_agents = max(2, *(len(t.agents) for t in cfg.targets)) if cfg.targets else 2
    s0 = np.array([t.initial_estimate_m for t in cfg.targets], dtype=float).reshape(-1, 2)
    if kind == "window":
        return BatchWindowEstimator(cfg.estimator.window, s0, n_agents, tpe=cfg.estimator)
    return BatchPaperTpe(cfg.estimator, s0, n_agents)


def _batch_step(batch: BatchWindowEstimator | BatchPaperTpe, cfg: Config, world: Any,
                sensed: dict[str, dict[str, Any]], virtual: dict[str, VirtualTarget], k: int,
                team_row: dict[str, int]) -> dict[str, tuple[Estimate, np.ndarray]]:
    """The estimates and ranges (A,) of tick ``k`` of every team with a member in the world: one batched update, the
    positions and ranges gathered as the per-team loop gathers them (a virtual target measured here,
    in team order, as the per-team loop does; its model draws only its own noise)."""
    a_n = batch.n_agents
    rows, pos_l, rng_l, ids = [], [], [], []
    for tcfg in cfg.targets:
        members = [a for a in tcfg.agents if a in world.vehicles]
        if not members:
            continue
        pos = np.full((a_n, 2), np.nan)
        rng = np.full(a_n, np.nan)
        pos[: len(members)] = [world.vehicles[a].position_m[:2] for a in members]
        tid = tcfg.id
        if tid in virtual:
            vr = [virtual[tid].measure(p, k) for p in pos[: len(members)]]
            rng[: len(members)] = [r.range_m if r is not None and r.range_m is not None else np.nan for r in vr]
        else:
            rng[: len(members)] = [(sensed[a][tid].range_m if sensed[a][tid].range_m is not None else np.nan)
                                   for a in members]
        rows.append(team_row[tid])
        pos_l.append(pos)
        rng_l.append(rng)
        ids.append(tid)
    if not rows:
        return {}
    out = batch.update(np.array(rows), np.array(pos_l), np.array(rng_l), world.t_s, cfg.sim.range_noise_m)
    return {tid: (out.estimate(i), rng_l[i]) for i, tid in enumerate(ids)}


def lost(trace: TargetTrace, settled: np.ndarray, threshold_m: float = 5.0) -> bool:
    """The target counts as lost when a settled tick has |e_hat| above ``threshold_m``."""
    e = trace.est_err_m
    return bool(np.any(np.where(settled, e, 0.0) > threshold_m)) or not math.isfinite(float(np.nanmax(e)))
