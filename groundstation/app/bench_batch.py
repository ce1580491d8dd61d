"""Benchmark: the estimators per team against batched (``groundstation/core/batch_window.py``), math only.

``python -m groundstation.app.bench_batch [--agents 2 64 256 1000] [--steps 40] [--kind window]``

For each swarm size (teams of two, ``multi_team_scenario``) it prints µs per agent per tick of

- **loop**: ``offline.simulate`` (the SITL world and its sensors, the estimator, ``team_commands``: the
  loop the issue 10 table measured, 530 µs/agent at 1000 agents), per team and ``batched=True``;
- **estimator**: the estimator updates alone, replaying the positions and ranges of that run, per team
  (one ``update`` a team) and batched (one ``update`` a tick for all teams).

The two runs' trajectories are compared (they must be equal to the last bit; the table says so).
Wall time with ``time.perf_counter``, one process, best of ``--reps``. No I/O but the printout.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Sequence

import numpy as np

from groundstation.app.offline import TargetTrace, simulate
from groundstation.config import Config, multi_team_scenario
from groundstation.core.batch_window import BatchPaperTpe, BatchWindowEstimator
from groundstation.core.estimators import make_estimator


def _cfg(n_agents: int, kind: str) -> Config:
    cfg = multi_team_scenario(max(1, n_agents // 2), 2)
    return cfg.replace(estimator=dataclasses.replace(cfg.estimator, kind=kind),
                       sim=dataclasses.replace(cfg.sim, range_noise_m=0.01, dropout_probability=0.05))


def _loop_s(cfg: Config, steps: int, batched: bool, reps: int) -> tuple[float, dict[str, TargetTrace]]:
    best, out = float("inf"), {}
    for _ in range(reps):
        t0 = time.perf_counter()
        out = simulate(cfg, steps=steps, batched=batched)
        best = min(best, time.perf_counter() - t0)
    return best, out


def _estimator_s(cfg: Config, traces: dict[str, TargetTrace], steps: int, reps: int
                 ) -> tuple[float, float, BatchWindowEstimator | BatchPaperTpe]:
    """(per team, batched) seconds to replay the run's positions and ranges through the estimators, and
    the last batched estimator (its counts of the rare branches)."""
    ids = [t.id for t in cfg.targets]
    pos = np.stack([traces[i].agents_m for i in ids], axis=1)  # (steps, teams, 2, 2)
    rng = np.stack([traces[i].ranges_m for i in ids], axis=1)  # (steps, teams, 2)
    e = cfg.estimator
    s0 = np.array([t.initial_estimate_m for t in cfg.targets], dtype=float)
    per_best = bat_best = float("inf")
    rows = np.arange(len(ids))
    for _ in range(reps):
        ests = [make_estimator(e.kind, e, e.window, t.initial_estimate_m) for t in cfg.targets]
        t0 = time.perf_counter()
        for k in range(steps):
            t_s = k * cfg.dt_s
            for j, est in enumerate(ests):
                est.update(pos[k, j], rng[k, j], t_s, cfg.sim.range_noise_m)
        per_best = min(per_best, time.perf_counter() - t0)
        batch = (BatchWindowEstimator(e.window, s0, 2, tpe=e) if e.kind == "window" else BatchPaperTpe(e, s0, 2))
        t0 = time.perf_counter()
        for k in range(steps):
            batch.update(rows, pos[k], rng[k], k * cfg.dt_s, cfg.sim.range_noise_m)
        bat_best = min(bat_best, time.perf_counter() - t0)
    return per_best, bat_best, batch


def _same(a: dict[str, TargetTrace], b: dict[str, TargetTrace]) -> bool:
    return a.keys() == b.keys() and all(
        np.array_equal(a[k].agents_m, b[k].agents_m) and np.array_equal(a[k].estimate_m, b[k].estimate_m)
        and a[k].health == b[k].health for k in a)


def run(agents: Sequence[int], steps: int, reps: int, kind: str) -> list[dict[str, float]]:
    """One row per swarm size: µs per agent per tick of each stage, and whether the runs agreed."""
    rows = []
    print(f"estimator {kind!r}, teams of 2, {steps} ticks, best of {reps}; µs per agent per tick")
    print(f"{'agents':>6} | {'loop per team':>13} | {'loop batched':>12} | {'estimator per team':>18} | "
          f"{'estimator batched':>17} | {'speed-up (est.)':>15} | same")
    for n in agents:
        cfg = _cfg(n, kind)
        n_ag = sum(len(t.agents) for t in cfg.targets)
        loop_per, tr_per = _loop_s(cfg, steps, False, reps)
        loop_bat, tr_bat = _loop_s(cfg, steps, True, reps)
        est_per, est_bat, batch = _estimator_s(cfg, tr_per, steps, reps)
        k = 1e6 / (n_ag * steps)
        row = {"agents": n_ag, "loop_per_team_us": loop_per * k, "loop_batched_us": loop_bat * k,
               "est_per_team_us": est_per * k, "est_batched_us": est_bat * k, "same": float(_same(tr_per, tr_bat))}
        rows.append(row)
        print(f"{n_ag:>6} | {row['loop_per_team_us']:>13.1f} | {row['loop_batched_us']:>12.1f} | "
              f"{row['est_per_team_us']:>18.1f} | {row['est_batched_us']:>17.1f} | "
              f"{est_per / est_bat:>14.1f}x | {'yes' if row['same'] else 'NO'}", flush=True)
        if isinstance(batch, BatchWindowEstimator):
            updates = len(cfg.targets) * steps
            print(f"{'':>6}   rare branches: several starts in {batch.multi_start_teams} of {updates} team updates "
                  f"({100.0 * batch.multi_start_teams / updates:.0f} %), per-problem solves {batch.fallbacks}")
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m groundstation.app.bench_batch", description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[2, 64, 256, 1000], help="swarm sizes (teams of 2)")
    ap.add_argument("--steps", type=int, default=40, help="ticks per run (the first 16 after start are "
                    "the several-start re-acquisition branch)")
    ap.add_argument("--reps", type=int, default=1, help="runs per case; the best is shown")
    ap.add_argument("--kind", choices=["window", "paper"], default="window", help="estimator.kind")
    a = ap.parse_args(argv)
    if a.steps < 1 or a.reps < 1 or any(n < 2 for n in a.agents):
        ap.error("--steps and --reps must be >= 1 and every --agents >= 2")
    rows = run(a.agents, a.steps, a.reps, a.kind)
    return 0 if all(r["same"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
