"""Estimator benchmark: the paper's TPE, the window and the track estimators in the paper's scenario.

``groundstation bench estimators`` runs, for each condition of :data:`CONDITIONS` (range noise 0 and
0.05 m; on time, with 10 % range dropouts, with 0.1 s range latency told to the estimator, and, noise-
free, with that latency taken as of each range's arrival) and each estimator, ``--seeds`` seeds
(default 100) of ``--ticks`` ticks (default 1000) with the offline loop
(:mod:`groundstation.app.offline`, which reproduces a lockstep run tick for tick), in parallel worker
processes, and prints per estimator and controller:

- lost-target rate: fraction of seeds with a settled tick where |e_hat| > 5 m;
- settled p95 of |e_hat| and |e_s| over all settled ticks of all seeds [m];
- recovery ticks after jumps (median, p90) and the fraction never recovered;
- the fraction of settled errors inside the 95 % ellipse of the estimate's reported covariance;
- two bounds computed on the geometry flown and the ranges received, as the p95 of |e_hat| they
  imply pooled over the settled ticks (:func:`p95_of_bound_m`), only where the range noise is
  non-zero: the Cramer-Rao bound of the last ``CRB_WINDOW_TICKS`` ticks' ranges with the target's
  motion known (:func:`crb_rms_m`, the window estimator's horizon) and the posterior CRB of the track
  estimator's model, a coordinated turn with jumps of unknown size (:func:`pcrb_rms_m`).

``--controller paper`` (the default): the paper's TPE as published (gamma1 = 0.3, no excitation
boost), at the best gamma1 of a sweep (``GAMMA1_SWEEP``, a quarter of the seeds, noise-free, chosen by
lost-target rate and then settled p95) when that is not 0.3, and with the excitation boost; the
window and track estimators with the boost; all with eq. (10). ``predictive``: the window and track
estimators with the predictive DASC; ``both``: those two with either controller.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from groundstation.app.offline import lost, simulate
from groundstation.config import Config, paper_scenario
from groundstation.core.metrics import recovery_ticks, settled_mask
from groundstation.core.track_estimator import CHI2_95_2DOF, TrackParams, ct_predict

Condition = tuple[float, float, float, bool]
CONDITIONS: tuple[Condition, ...] = (
    (0.0, 0.0, 0.0, True), (0.0, 0.1, 0.0, True), (0.0, 0.0, 0.1, True), (0.0, 0.0, 0.1, False),
    (0.05, 0.0, 0.0, True), (0.05, 0.1, 0.0, True), (0.05, 0.0, 0.1, True))
"""(range noise [m], dropout probability, range latency [s], latency-aware) of each block of rows; not
latency-aware: each late range is taken as of the tick it arrives at (what the service does today)."""
GAMMA1_SWEEP = (0.3, 0.45, 0.6, 0.75, 0.9)
CRB_WINDOW_TICKS = 16
JUMP_PRIOR_M2 = 100.0
"""The position variance a jump adds in the posterior CRB [m^2]: an unknown displacement (10 m sd)."""


CONTROLLERS = ("paper", "predictive", "both")
"""``--controller``: the paper's eq. (10) (every estimator), the predictive DASC (window and track),
or both side by side (window and track with eq. 10 and with the predictive DASC)."""

Job = tuple[str, float, bool, float, float, int, int, bool, float, bool]
"""(estimator kind, gamma1, excitation boost on, noise [m], dropout, seed, ticks, predictive DASC, latency [s],
latency-aware)"""


def _config(estimator: str, gamma1: float, boost: bool, noise_m: float, dropout: float, seed: int,
            ticks: int, predictive: bool = False) -> Config:
    cfg = paper_scenario()
    ctrl = cfg.controller if boost else dataclasses.replace(cfg.controller, excitation_boost_rad_per_tick=0.0)
    if predictive:
        ctrl = dataclasses.replace(ctrl, predictive=True)
    return cfg.replace(
        estimator=dataclasses.replace(cfg.estimator, kind=estimator, gamma1=gamma1),
        controller=ctrl,
        sim=dataclasses.replace(cfg.sim, seed=seed, steps=ticks, range_noise_m=noise_m,
                                dropout_probability=dropout),
    )


def _unit_rows(agents_m: np.ndarray, target_m: np.ndarray, ranges_m: np.ndarray | None) -> np.ndarray:
    """(n, 2) unit vectors from the agents to the target of the ranges that were measured."""
    d = target_m[None, :] - agents_m
    n = np.linalg.norm(d, axis=1)
    ok = (n > 1e-9) & np.all(np.isfinite(agents_m), axis=1)
    if ranges_m is not None:
        ok &= np.isfinite(ranges_m[: len(ok)])
    return d[ok] / n[ok][:, None]


def crb_rms_m(agents_m: np.ndarray, target_m: np.ndarray, k: int, sigma_m: float, window: int,
              ranges_m: np.ndarray | None = None) -> float:
    """RMS-error CRB [m] of the target position at tick ``k`` from ranges of ticks k-window+1..k,
    the target's motion known (the window estimator's bound); only the ranges measured (not dropped)."""
    info = np.zeros((2, 2))
    for j in range(max(0, k - window + 1), k + 1):
        u = _unit_rows(agents_m[j], target_m[j], None if ranges_m is None else ranges_m[j])
        info += u.T @ u
    info /= sigma_m * sigma_m
    if np.linalg.eigvalsh(info)[0] <= 1e-12:
        return math.inf
    return float(math.sqrt(np.trace(np.linalg.inv(info))))


def pcrb_rms_m(agents_m: np.ndarray, target_m: np.ndarray, ranges_m: np.ndarray | None, jumps: list[int],
               sigma_m: float, dt_s: float, drift_m: float, turn_rad_per_tick: float, latency_ticks: int = 0,
               params: TrackParams | None = None) -> np.ndarray:
    """Posterior CRB (RMS position error [m], per tick) of the tracking estimator's model on the geometry flown.

    The recursion of Tichavsky et al. (1998) for the coordinated-turn model linearised along the true path,
    with the filter's priors on the velocity and turn rate and, by default, no process noise (the paper's
    drift is deterministic: a bound for the target as simulated, which the filter's small process noise
    only loosens): ``P(k+1|k) = F P F^T + Q`` (plus
    :data:`JUMP_PRIOR_M2` on the position at a jump: an unknown displacement), then
    ``J = P(k+1|k)^-1 + H^T H / sigma^2`` over the ranges measured at tick k+1. With ``latency_ticks`` the
    estimate of tick k has the ranges up to k - latency_ticks, predicted on. A bound for any estimator
    that knows the model (turning drift, jumps of unknown size) and the noise.
    """
    p = params or dataclasses.replace(TrackParams(), accel_psd_m2ps3=0.0, turn_psd_rad2ps3=0.0)
    steps = target_m.shape[0]
    jset = set(int(j) for j in jumps)
    w = turn_rad_per_tick / dt_s
    P = np.diag([JUMP_PRIOR_M2, JUMP_PRIOR_M2, p.velocity_sigma0_mps ** 2, p.velocity_sigma0_mps ** 2,
                 p.turn_sigma0_radps ** 2])
    filt = np.empty((steps, 5, 5))
    for k in range(steps):
        u = _unit_rows(agents_m[k], target_m[k], None if ranges_m is None else ranges_m[k])
        H = np.zeros((len(u), 5))
        H[:, :2] = u
        J = np.linalg.inv(P) + H.T @ H / (sigma_m * sigma_m)
        P = np.linalg.inv(J)
        filt[k] = P
        a = turn_rad_per_tick * k
        x = np.array([*target_m[k], drift_m * math.cos(a) / dt_s, drift_m * math.sin(a) / dt_s, w])
        P = ct_predict(x, P, dt_s, p)[1]
        if k in jset:
            P[:2, :2] += JUMP_PRIOR_M2 * np.eye(2)
    out = np.full(steps, math.inf)
    for k in range(latency_ticks, steps):
        P = filt[k - latency_ticks]
        for j in range(k - latency_ticks, k):
            a = turn_rad_per_tick * j
            x = np.array([*target_m[j], drift_m * math.cos(a) / dt_s, drift_m * math.sin(a) / dt_s, w])
            P = ct_predict(x, P, dt_s, p)[1]
        out[k] = math.sqrt(float(P[0, 0] + P[1, 1]))
    return out


def run_one(job: Job) -> dict[str, Any]:
    """One seed of one setting; returns its raw figures."""
    estimator, gamma1, boost, noise, dropout, seed, ticks, predictive, latency, aware = job
    cfg = _config(estimator, gamma1, boost, noise, dropout, seed, ticks, predictive)
    trace = simulate(cfg, range_latency_s=latency, latency_aware=aware)["target"]
    t = np.arange(ticks)
    settled = settled_mask(t, trace.jumps)
    out: dict[str, Any] = {
        "lost": lost(trace, settled),
        "est": trace.est_err_m[settled].tolist(),
        "as": trace.as_err_m[settled].tolist(),
        "recovery": recovery_ticks(t, trace.est_err_m, trace.as_err_m, trace.jumps),
        "crb": [],
        "pcrb": [],
        "nees": [],
    }
    if trace.estimate_m is not None and trace.covariance_m2 is not None:
        err = (trace.target_m - trace.estimate_m)[settled]
        out["nees"] = [float(e @ np.linalg.solve(c, e)) if np.linalg.det(c) > 0 else math.inf
                       for e, c in zip(err, trace.covariance_m2[settled], strict=True)]
    if noise > 0:
        idx = np.flatnonzero(settled)[:: max(1, int(settled.sum()) // 50)]  # a sample of settled ticks
        out["crb"] = [crb_rms_m(trace.agents_m, trace.target_m, int(k), noise, CRB_WINDOW_TICKS, trace.ranges_m)
                      for k in idx]
        tp = cfg.targets[0].motion
        pc = pcrb_rms_m(trace.agents_m, trace.target_m, trace.ranges_m, trace.jumps, noise, cfg.dt_s, tp.drift_m,
                        tp.drift_rad_per_tick, round(latency / cfg.dt_s))
        out["pcrb"] = pc[settled].tolist()
    return out


def p95_of_bound_m(rms_m: np.ndarray) -> float:
    """The 95th percentile of |e| pooled over ticks [m] when tick k's error is a 2-D isotropic Gaussian
    of RMS ``rms_m[k]`` (P(|e| > q) = exp(-q^2 / rms^2)): solves mean_k exp(-q^2 / rms_k^2) = 0.05.
    For a constant RMS r it is r sqrt(ln 20) = 1.73 r."""
    r = np.asarray(rms_m, dtype=float)
    r = r[np.isfinite(r) & (r > 0)]
    if not r.size:
        return math.nan
    lo, hi = 0.0, float(r.max()) * 3.0
    for _ in range(60):
        q = 0.5 * (lo + hi)
        if float(np.mean(np.exp(-(q * q) / (r * r)))) > 0.05:
            lo = q
        else:
            hi = q
    return 0.5 * (lo + hi)


def _aggregate(results: list[dict[str, Any]]) -> dict[str, Any]:
    est = np.concatenate([np.array(r["est"]) for r in results]) if results else np.zeros(0)
    as_ = np.concatenate([np.array(r["as"]) for r in results]) if results else np.zeros(0)
    rec = [x for r in results for x in r["recovery"]]
    got = [x for x in rec if x is not None]
    crb = [x for r in results for x in r["crb"] if math.isfinite(x)]
    pcrb = np.array([x for r in results for x in r["pcrb"] if math.isfinite(x)])
    nees = np.array([x for r in results for x in r["nees"]])
    return {
        "seeds": len(results),
        "lost_rate": float(np.mean([r["lost"] for r in results])) if results else math.nan,
        "est_p95_m": float(np.percentile(est, 95)) if est.size else math.nan,
        "as_p95_m": float(np.percentile(as_, 95)) if as_.size else math.nan,
        "recovery_median": float(np.median(got)) if got else math.nan,
        "recovery_p90": float(np.percentile(got, 90)) if got else math.nan,
        "never_recovered": (len(rec) - len(got)) / len(rec) if rec else math.nan,
        "crb_rms_m": float(np.median(crb)) if crb else None,
        "crb_p95_m": p95_of_bound_m(np.array(crb)) if crb else None,
        "pcrb_p95_m": p95_of_bound_m(pcrb) if pcrb.size else None,
        "in95": float(np.mean(nees < CHI2_95_2DOF)) if nees.size else None,
    }


def _map(jobs: list[Job], workers: int, label: str) -> list[dict[str, Any]]:
    t0 = time.monotonic()
    out: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for i, r in enumerate(pool.map(run_one, jobs, chunksize=4), 1):
            out.append(r)
            if i % max(1, len(jobs) // 10) == 0 or i == len(jobs):
                print(f"  {label}: {i}/{len(jobs)} runs ({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)
    return out


def run(seeds: int = 100, ticks: int = 1000, workers: int | None = None, controller: str = "paper",
        conditions: tuple[Condition, ...] = CONDITIONS) -> dict[str, Any]:
    """The whole benchmark; returns ``{"best_gamma1": g, "rows": [...]}``.

    controller: ``paper`` (eq. 10 with every estimator: the paper's TPE as published, at the best
    gamma1 of a sweep, with the excitation boost; the window and the track estimators), ``predictive``
    (the window and track estimators with the predictive DASC only: the paper's TPE has no velocity, so
    the predictive controller is eq. 10 for it) or ``both`` (the window and track estimators with eq. 10
    and with the predictive DASC, per condition); the last two skip the sweep.
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r} (one of {list(CONTROLLERS)})")
    workers = workers or max(1, min(4, os.cpu_count() or 1))
    if controller != "paper":
        setups: list[tuple[str, str, float, bool, bool]] = []
        for kind in ("window", "track"):
            if controller == "both":
                setups.append((f"{kind}, eq. 10", kind, 0.3, True, False))
            setups.append((f"{kind}, predictive", kind, 0.3, True, True))
        return {"best_gamma1": None, "sweep": [], "rows": _rows(setups, conditions, seeds, ticks, workers),
                "seeds": seeds, "ticks": ticks}
    sweep_seeds = max(4, seeds // 4)
    scores = []
    for g in GAMMA1_SWEEP:
        res = _aggregate(_map([("paper", g, False, 0.0, 0.0, s, ticks, False, 0.0, True) for s in range(sweep_seeds)],
                              workers, f"gamma1 sweep {g}"))
        scores.append((res["lost_rate"], res["est_p95_m"], g))
    best_g = min(scores)[2]
    setups = [("paper, gamma1 0.3 (as published)", "paper", 0.3, False, False)]
    if best_g != 0.3:
        setups.append((f"paper, gamma1 {best_g} (best of sweep)", "paper", best_g, False, False))
    setups += [("paper, gamma1 0.3 + excitation boost", "paper", 0.3, True, False),
               ("window, eq. 10", "window", 0.3, True, False),
               ("track, eq. 10", "track", 0.3, True, False)]
    return {"best_gamma1": best_g, "sweep": [{"gamma1": g, "lost_rate": lr, "est_p95_m": p} for lr, p, g in scores],
            "rows": _rows(setups, conditions, seeds, ticks, workers), "seeds": seeds, "ticks": ticks}


def _rows(setups: list[tuple[str, str, float, bool, bool]], conditions: tuple[Condition, ...],
          seeds: int, ticks: int, workers: int) -> list[dict[str, Any]]:
    rows = []
    for noise, drop, lat, aware in conditions:
        for name, kind, g, boost, pred in setups:
            res = _aggregate(_map([(kind, g, boost, noise, drop, s, ticks, pred, lat, aware) for s in range(seeds)],
                                  workers, f"{name}, noise {noise} m, dropout {drop}, latency {lat} s"
                                  f"{'' if aware else ' (not latency-aware)'}"))
            rows.append({"estimator": name, "noise_m": noise, "dropout": drop, "latency_s": lat,
                         "latency_aware": aware, **res})
    return rows


def print_table(result: dict[str, Any], console: Any = None) -> None:
    from rich.console import Console

    console = console or Console(width=max(190, Console().width))
    if result["sweep"]:
        _print_sweep(result, console)
    _print_rows(result, console)


def _print_sweep(result: dict[str, Any], console: Any) -> None:
    from rich.table import Table

    sweep = Table(title=f"paper TPE gamma1 sweep (noise-free, {max(4, result['seeds'] // 4)} seeds)")
    for c in ("gamma1", "lost rate", "settled p95 |e_hat| [m]"):
        sweep.add_column(c, justify="right")
    for s in result["sweep"]:
        sweep.add_row(f"{s['gamma1']}", f"{s['lost_rate']:.2f}", f"{s['est_p95_m']:.3f}")
    console.print(sweep)


def _print_rows(result: dict[str, Any], console: Any) -> None:
    from rich.table import Table

    t = Table(title=f"estimators, paper scenario, {result['seeds']} seeds x {result['ticks']} ticks (window and "
                    "track: with the excitation boost)")
    for c in ("estimator", "noise [m]", "dropout", "latency [s]", "lost rate", "p95 |e_hat| [m]", "p95 |e_s| [m]",
              "recovery median", "recovery p90", "never recovered", "in 95% ellipse", "CRB16 p95 [m]",
              "PCRB p95 [m]"):
        t.add_column(c, justify="right")
    for r in result["rows"]:
        crb, pcrb, in95 = r["crb_p95_m"], r["pcrb_p95_m"], r["in95"]
        lat = f"{r.get('latency_s', 0.0)}" + ("" if r.get("latency_aware", True) else " late-as-now")
        t.add_row(r["estimator"], f"{r['noise_m']}", f"{r['dropout']:.0%}", lat,
                  f"{r['lost_rate']:.2f}", f"{r['est_p95_m']:.4f}", f"{r['as_p95_m']:.4f}",
                  f"{r['recovery_median']:.1f}", f"{r['recovery_p90']:.1f}", f"{r['never_recovered']:.1%}",
                  "—" if in95 is None else f"{in95:.1%}",
                  "—" if crb is None else f"{crb:.3f}", "—" if pcrb is None else f"{pcrb:.3f}")
    console.print(t)
    console.print("goals (issue 11): lost rate 0; noise-free p95 |e_hat| <= 0.005 m and |e_s| <= 0.01 m; with 0.05 m "
                  "noise p95 |e_hat| <= 0.06 m; with 10 % dropouts or 0.1 s latency within 1.5x of the on-time "
                  "figure; median recovery <= 4 ticks. 'in 95% ellipse': settled errors inside the reported "
                  "covariance's 95 % ellipse (the paper TPE's covariance is the RLS's own scaling, not a "
                  "covariance). CRB16: the 16-tick window with the motion known; PCRB: the posterior CRB of the "
                  "track model (turning drift, jumps of unknown size); both as the p95 of |e| they imply over "
                  "the settled ticks. 'late-as-now': 0.1 s late ranges taken as of their arrival.")


def main(seeds: int, ticks: int, controller: str = "paper") -> int:
    result = run(seeds=seeds, ticks=ticks, controller=controller)
    print_table(result)
    return 0


# ----------------------------------------------------------------------------- floors (issue 11)

FLOOR_ROWS: tuple[tuple[str, float | None, bool, bool, float], ...] = (
    # (label, target turn rate [rad/tick] (None: the paper's 0.01), predictive DASC, oracle, sim response lag [s])
    ("window, eq. 10 (the default)", None, False, False, 0.0),
    ("window, eq. 10, straight drift (turn 0)", 0.0, False, False, 0.0),
    ("window, eq. 10, turn 0.02 rad/tick (twice the paper's)", 0.02, False, False, 0.0),
    ("true position and velocity, eq. 10", None, False, True, 0.0),
    ("true position and velocity, predictive", None, True, True, 0.0),
    ("window, predictive", None, True, False, 0.0),
    ("window, predictive, straight drift (turn 0)", 0.0, True, False, 0.0),
    ("window, eq. 10, agents' response lag 0.05 s", None, False, False, 0.05),
    ("window, predictive, agents' response lag 0.05 s", None, True, False, 0.05),
)


def floor_one(job: tuple[int, int, int]) -> dict[str, Any]:
    """One seed of one row of :data:`FLOOR_ROWS` (noise-free): the settled errors, |e_hat| scored
    against s(k) and against s(k-1)."""
    row, seed, ticks = job
    _, turn, predictive, oracle, lag_s = FLOOR_ROWS[row]
    cfg = _config("window", 0.3, True, 0.0, 0.0, seed, ticks, predictive)
    t0 = cfg.targets[0]
    if turn is not None:
        cfg = cfg.replace(targets=(dataclasses.replace(t0, motion=dataclasses.replace(t0.motion,
                                                                                      drift_rad_per_tick=turn)),))
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, response_lag_s=lag_s))
    trace = simulate(cfg, oracle=oracle)["target"]
    t = np.arange(ticks)
    settled = settled_mask(t, trace.jumps) & (t > 0)
    assert trace.estimate_m is not None
    prev = np.roll(trace.target_m, 1, axis=0)
    return {"est": np.linalg.norm(trace.target_m - trace.estimate_m, axis=1)[settled].tolist(),
            "est_prev": np.linalg.norm(prev - trace.estimate_m, axis=1)[settled].tolist(),
            "as": trace.as_err_m[settled].tolist(),
            "recovery": recovery_ticks(t, trace.est_err_m, trace.as_err_m, trace.jumps)}


def floors(seeds: int = 20, ticks: int = 1000, workers: int | None = None) -> list[dict[str, Any]]:
    """Where the noise-free floors come from (docs/architecture.md): every row of :data:`FLOOR_ROWS`."""
    workers = workers or max(1, min(2, os.cpu_count() or 1))
    out = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for row, (label, *_rest) in enumerate(FLOOR_ROWS):
            res = list(pool.map(floor_one, [(row, s, ticks) for s in range(seeds)]))
            got = [x for r in res for x in r["recovery"] if x is not None]
            out.append({"row": label,
                        **{f"{key}_p95_m": float(np.percentile(np.concatenate([r[key] for r in res]), 95))
                           for key in ("est", "est_prev", "as")},
                        "recovery_median": float(np.median(got)) if got else math.nan})
            r = out[-1]
            print(f"{label:55s} p95 |e_hat| vs s(k) {r['est_p95_m']:.4f}, vs s(k-1) {r['est_prev_p95_m']:.4f}; "
                  f"p95 |e_s| {r['as_p95_m']:.4f}; recovery median {r['recovery_median']:.1f}", flush=True)
    return out


if __name__ == "__main__":  # python -m groundstation.app.bench_estimators floors [SEEDS [TICKS]]
    if len(sys.argv) > 1 and sys.argv[1] == "floors":
        floors(*(int(a) for a in sys.argv[2:4]))
