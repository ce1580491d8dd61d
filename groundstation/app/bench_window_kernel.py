"""Benchmark: the window estimator's compiled kernel (``groundstation/core/window_kernel.py``), math only.

``python -m groundstation.app.bench_window_kernel [--ticks 400] [--teams 1 32 128 500] [--no-compile]``

Prints
- **compile**: the first estimator's construction in a fresh process with an empty numba cache (cold:
  numba compiles the kernel) and again with that cache filled (warm: numba loads it), each including
  ``import numba``; a temporary ``NUMBA_CACHE_DIR``, so the project's own cache is not touched;
- **one update** of a two-agent team (``WindowEstimator.update``: the Python wrapper and the kernel), µs
  median / p90 / max over the ticks of a circling run with 1 cm noise, a drifting target and a jump every
  50 ticks, split into the steady ticks (one Gauss-Newton start) and the several-start ones (the 16 ticks
  after the start and after each jump);
- **batched**: ``BatchWindowEstimator.update`` of K such teams in one call, ms median and µs per team.

Wall time with ``time.perf_counter`` in this process. No I/O but the printout (and the compile runs'
child processes).
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence

import numpy as np

from groundstation.core.batch_window import BatchWindowEstimator
from groundstation.core.window_estimator import WindowEstimator, WindowParams

_CHILD = ("import time; t0 = time.perf_counter(); "
          "from groundstation.core.window_estimator import WindowEstimator, WindowParams; "
          "WindowEstimator(WindowParams()); print(time.perf_counter() - t0)")


def compile_times_s() -> tuple[float, float]:
    """(cold, warm) seconds to the first estimator in a fresh process: empty numba cache, then filled."""
    out = []
    with tempfile.TemporaryDirectory(prefix="gs-numba-cache-") as d:
        env = {**os.environ, "NUMBA_CACHE_DIR": d}
        for _ in range(2):
            r = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, timeout=300,
                               check=True)
            out.append(float(r.stdout.strip().splitlines()[-1]))
    return out[0], out[1]


def scenario(n_teams: int, ticks: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ticks, N, 2, 2) positions [m], (ticks, N, 2) ranges [m] of two-agent teams circling their targets at
    3 m (1 cm noise, 2 % of ranges dropped), the targets drifting and jumping 2 m every 50 ticks; (N, 2)
    initial estimates (1 m off)."""
    g = np.random.default_rng(seed)
    target = g.uniform(-50, 50, (n_teams, 2))
    drift = g.normal(0, 0.01, (n_teams, 2))
    phase = g.uniform(0, 2 * math.pi, n_teams)
    pos = np.zeros((ticks, n_teams, 2, 2))
    rng = np.zeros((ticks, n_teams, 2))
    for k in range(ticks):
        if k and k % 50 == 0:
            ang = g.uniform(0, 2 * math.pi, n_teams)
            target = target + 2.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        target = target + drift
        a = phase[:, None] + 0.05 * k + np.array([0.0, math.pi / 2])[None, :]
        pos[k] = target[:, None, :] + 3.0 * np.stack([np.cos(a), np.sin(a)], axis=2)
        rng[k] = np.linalg.norm(pos[k] - target[:, None, :], axis=2) + g.normal(0, 0.01, (n_teams, 2))
    rng[g.random(rng.shape) < 0.02] = np.nan
    return pos, rng, pos[0].mean(axis=1) + 1.0


def per_team_us(ticks: int) -> dict[str, np.ndarray]:
    """µs of each ``WindowEstimator.update`` of one team, by branch (steady / several starts)."""
    pos, rng, s0 = scenario(1, ticks)
    est = WindowEstimator(WindowParams(), tuple(s0[0]))
    steady, multi = [], []
    since = 0
    for k in range(ticks):
        t0 = time.perf_counter()
        est.update(pos[k, 0], rng[k, 0], 0.1 * k, 0.01)
        dt = (time.perf_counter() - t0) * 1e6
        since = 0 if est.last_jump else since + 1
        (multi if k < 16 or since < 16 else steady).append(dt)
    return {"steady": np.array(steady), "several starts": np.array(multi)}


def batched_ms(n_teams: int, ticks: int) -> np.ndarray:
    """ms of each ``BatchWindowEstimator.update`` of ``n_teams`` teams."""
    pos, rng, s0 = scenario(n_teams, ticks, seed=1)
    batch = BatchWindowEstimator(WindowParams(), s0, 2)
    rows = np.arange(n_teams)
    out = []
    for k in range(ticks):
        t0 = time.perf_counter()
        batch.update(rows, pos[k], rng[k], 0.1 * k, 0.01)
        out.append((time.perf_counter() - t0) * 1e3)
    return np.array(out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m groundstation.app.bench_window_kernel",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=400, help="ticks per run")
    ap.add_argument("--teams", type=int, nargs="+", default=[1, 32, 128, 500], help="batch sizes (two-agent teams)")
    ap.add_argument("--no-compile", action="store_true", help="skip the cold/warm compile runs (~10 s)")
    a = ap.parse_args(argv)
    if a.ticks < 1 or any(n < 1 for n in a.teams):
        ap.error("--ticks and every --teams must be >= 1")
    load = "{:.2f} / {:.2f} / {:.2f}".format(*os.getloadavg())
    print(f"window kernel, {a.ticks} ticks, teams of 2; load average at start {load}")
    if not a.no_compile:
        cold, warm = compile_times_s()
        print(f"compile: first estimator in a fresh process, cold (empty cache) {cold:.2f} s, "
              f"warm (cached) {warm:.2f} s")
    WindowEstimator(WindowParams())  # (this process: compiled or loaded before timing)
    for name, us in per_team_us(a.ticks).items():
        if len(us):
            print(f"one update, {name:>14}: median {np.median(us):7.1f} us, p90 {np.percentile(us, 90):7.1f} us, "
                  f"max {us.max():7.1f} us ({len(us)} ticks)")
    print("teams | batched update: median [ms] | p90 [ms] | us/team")
    for n in a.teams:
        ms = batched_ms(n, a.ticks)
        print(f"{n:5d} | {np.median(ms):27.3f} | {np.percentile(ms, 90):8.3f} | {1e3 * np.median(ms) / n:7.2f}")
    print("load average at the end {:.2f} / {:.2f} / {:.2f}".format(*os.getloadavg()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
