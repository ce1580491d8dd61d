"""Benchmark: the controller's cost per tick, per team (``team_commands``) and batched (``batch_team_commands``).

``python -m groundstation.app.bench_control_kernel [--ticks 200] [--teams 1 32 500] [--no-compile]``

Prints, for two-agent teams circling drifting targets (the default ``DascParams`` and ``SafetyLimits``, a
tick of 0.1 s, the estimate health turning poor now and then so the excitation boost switches):

- **compile**: the first ``BoostState`` in a fresh process (which loads the controller's compiled kernel,
  ``groundstation/core/control_kernel.py``) with an empty numba cache (cold) and with it filled (warm), each
  including ``import numba``; a temporary ``NUMBA_CACHE_DIR``, so the project's own cache is not touched
  (skipped where the kernel does not exist, e.g. run against an older tree);
- **per team**: one tick's ``team_commands`` for each of K teams, as the service calls it (its limits one per
  agent, the last commands and the estimate velocity passed): ms median / p90 a tick, and µs a team;
- **batched**: one ``batch_team_commands`` call for the K teams: ms median / p90, µs a team.

Only the public functions are called, so the same file times an older tree (``PYTHONPATH=<tree> python
path/to/bench_control_kernel.py``: the before/after figures of docs/benchmarks.md). Wall time with
``time.perf_counter`` in this process; no I/O but the printout (and the compile runs' child processes).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence

import numpy as np

from groundstation.core.batch_control import batch_team_commands
from groundstation.core.controller import DascParams
from groundstation.core.encircle import BoostState, team_commands
from groundstation.core.estimator import EstimateHealth
from groundstation.core.safety import SafetyLimits

STEP_S = 0.1
_CHILD = ("import time; t0 = time.perf_counter(); "
          "from groundstation.core.encircle import BoostState; BoostState(); print(time.perf_counter() - t0)")


def compile_times_s() -> tuple[float, float] | None:
    """(cold, warm) seconds to the first ``BoostState`` in a fresh process (empty numba cache, then filled), or
    None where there is no controller kernel."""
    if importlib.util.find_spec("groundstation.core.control_kernel") is None:
        return None
    out = []
    with tempfile.TemporaryDirectory(prefix="gs-numba-cache-") as d:
        env = {**os.environ, "NUMBA_CACHE_DIR": d}
        for _ in range(2):
            r = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, timeout=300,
                               check=True)
            out.append(float(r.stdout.strip().splitlines()[-1]))
    return out[0], out[1]


def scenario(n_teams: int, ticks: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ticks, K, 2, 2) positions [m] of two-agent teams circling at 2-3 m, (ticks, K, 2) altitudes [m],
    (ticks, K, 2) estimates [m] (drifting targets, 5 cm estimate noise), (ticks, K) health codes (index into
    ``list(EstimateHealth)``: OK, with 10 % of the ticks unexcited)."""
    g = np.random.default_rng(seed)
    target = g.uniform(-50, 50, (n_teams, 2))
    drift = g.normal(0, 0.02, (n_teams, 2))
    phase = g.uniform(0, 2 * math.pi, n_teams)
    radius = g.uniform(2.0, 3.0, n_teams)
    pos = np.zeros((ticks, n_teams, 2, 2))
    est = np.zeros((ticks, n_teams, 2))
    for k in range(ticks):
        target = target + drift
        a = phase[:, None] + math.pi / 24 * k + np.array([0.0, math.pi])[None, :]
        pos[k] = target[:, None, :] + radius[:, None, None] * np.stack([np.sin(a), np.cos(a)], axis=2)
        est[k] = target + g.normal(0, 0.05, (n_teams, 2))
    alt = 1.0 + g.normal(0, 0.05, (ticks, n_teams, 2))
    healths = list(EstimateHealth)
    health = np.where(g.random((ticks, n_teams)) < 0.1, healths.index(EstimateHealth.UNEXCITED),
                      healths.index(EstimateHealth.OK))
    return pos, alt, est, health


def per_team_ms(n_teams: int, ticks: int) -> np.ndarray:
    """ms of each tick's ``team_commands`` for every team (the service's arguments)."""
    pos, alt, est, health = scenario(n_teams, ticks)
    healths = list(EstimateHealth)
    ctrl, lim = DascParams(), SafetyLimits()
    limits = [lim, lim]
    boosts = [BoostState() for _ in range(n_teams)]
    last: list[list[tuple[float, float, float] | None]] = [[None, None] for _ in range(n_teams)]
    vel = np.zeros(2)
    out = []
    for k in range(ticks):
        xs, zs, ss, hs = pos[k], alt[k].tolist(), est[k], [healths[h] for h in health[k]]
        t0 = time.perf_counter()
        for j in range(n_teams):
            tc = team_commands(k, xs[j], zs[j], ss[j], hs[j], boosts[j], ctrl, limits, STEP_S, last[j], vel)
            last[j] = [(c.vx_mps, c.vy_mps, c.vz_mps) for c in tc.commands]
        out.append((time.perf_counter() - t0) * 1e3)
    return np.array(out)


def batched_ms(n_teams: int, ticks: int) -> np.ndarray:
    """ms of each tick's ``batch_team_commands`` of the teams."""
    pos, alt, est, health = scenario(n_teams, ticks)
    healths = list(EstimateHealth)
    ctrl, lim = DascParams(), SafetyLimits()
    boosts = [BoostState() for _ in range(n_teams)]
    out = []
    for k in range(ticks):
        xs, zs, ss, hs = pos[k], alt[k], est[k], [healths[h] for h in health[k]]
        t0 = time.perf_counter()
        batch_team_commands(k, xs, zs, ss, hs, boosts, ctrl, lim, STEP_S)
        out.append((time.perf_counter() - t0) * 1e3)
    return np.array(out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m groundstation.app.bench_control_kernel",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=200, help="ticks per run")
    ap.add_argument("--teams", type=int, nargs="+", default=[1, 32, 500], help="team counts (two-agent teams)")
    ap.add_argument("--no-compile", action="store_true", help="skip the cold/warm compile runs (~5 s)")
    a = ap.parse_args(argv)
    if a.ticks < 1 or any(n < 1 for n in a.teams):
        ap.error("--ticks and every --teams must be >= 1")
    load = "{:.2f} / {:.2f} / {:.2f}".format(*os.getloadavg())
    print(f"controller, {a.ticks} ticks, teams of 2; load average at start {load}")
    if not a.no_compile:
        times = compile_times_s()
        print("compile: no controller kernel in this tree" if times is None else
              f"compile: first BoostState in a fresh process, cold (empty cache) {times[0]:.2f} s, "
              f"warm (cached) {times[1]:.2f} s")
    BoostState()  # (this process: the kernel, where there is one, compiled or loaded before timing)
    print("teams | per team: median [ms] | p90 [ms] | us/team | batched: median [ms] | p90 [ms] | us/team")
    for n in a.teams:
        per, bat = per_team_ms(n, a.ticks), batched_ms(n, a.ticks)
        print(f"{n:5d} | {np.median(per):21.3f} | {np.percentile(per, 90):8.3f} | {1e3 * np.median(per) / n:7.2f} | "
              f"{np.median(bat):20.3f} | {np.percentile(bat, 90):8.3f} | {1e3 * np.median(bat) / n:7.2f}")
    print("load average at the end {:.2f} / {:.2f} / {:.2f}".format(*os.getloadavg()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
