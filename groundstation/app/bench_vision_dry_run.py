"""Benchmark: the Tello vision dry run, several runs (issue 13 part 6): does the team keep the target?

Runs ``groundstation --sitl --driver tello --ranging vision|sensor --mocap|--dead-reckoning --duration D --headless``
``--no-plots`` ``--runs`` times (each in its own process and run folder, on a free loopback port, one after another)
and scores each run from its
``summary.json``, ``ticks.csv`` and ``agents.csv``:

* ``est_p95_m`` / ``as_p95_m``: the settled p95 ``|e_hat|`` and ``|e_s|`` (``summary.json``, docs/metrics.md);
* ``range_share``: per agent, the share of its ticks with a range (``agents.csv``'s ``range_m``);
* ``heading_est_deg`` / ``heading_true_deg``: per agent, the median and 10th / 90th percentiles of its heading
  less the bearing to the estimate / to the true target, over the last 60 % of the encircle phase's ticks with an
  estimate (meaningful on ``--mocap``, where the odometry's yaw is the truth); ``in_view``: the share of those ticks
  with the true target within 30 deg of its heading (the camera sees +-35 deg);
* ``not_recovered``: jumps the estimate never recovered from (``recovery_ticks`` null); ``ranges_lost``: the
  ranges-lost failsafe's events (the team held and searched);
* the load average (``os.getloadavg``) before each run.

It prints one JSON line per run, then one with the runs' figures side by side. Loopback only (the dry run's own).
Run::

    .venv/bin/python -m groundstation.app.bench_vision_dry_run --runs 3
    .venv/bin/python -m groundstation.app.bench_vision_dry_run --runs 3 --dead-reckoning
    .venv/bin/python -m groundstation.app.bench_vision_dry_run --runs 2 --ranging sensor --duration 20
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from groundstation.bus import free_loopback_port


def _quantiles(xs: list[float]) -> dict[str, float] | None:
    if len(xs) < 10:
        return None
    q = statistics.quantiles(xs, n=10)
    return {"p10": round(q[0], 1), "p50": round(statistics.median(xs), 1), "p90": round(q[-1], 1)}


def score(run_dir: Path) -> dict[str, Any]:
    """The figures of one finished dry run's folder (see the module docstring)."""
    s = json.loads((run_dir / "summary.json").read_text())
    ticks: dict[int, tuple[float, float, float, float]] = {}
    for r in csv.DictReader((run_dir / "ticks.csv").open()):
        if r["est_x_m"]:
            ticks[int(r["tick"])] = (float(r["est_x_m"]), float(r["est_y_m"]), float(r["target_x_m"]),
                                     float(r["target_y_m"]))
    k0, k1 = s.get("scored_ticks") or [0, 1 << 62]  # the encircle phase (docs/metrics.md)
    flown = sorted(k for k in ticks if k0 <= k < k1)
    first_settled = flown[int(0.4 * len(flown))] if flown else k1
    per: dict[str, dict[str, list[float] | int]] = {}
    for r in csv.DictReader((run_dir / "agents.csv").open()):
        a = per.setdefault(r["agent"], {"est": [], "true": [], "ticks": 0, "ranged": 0})
        a["ticks"] += 1  # type: ignore[operator]
        a["ranged"] += 1 if r["range_m"] else 0  # type: ignore[operator]
        k = int(r["tick"])
        if not first_settled <= k < k1 or k not in ticks or not r["yaw_rad"]:
            continue
        ex, ey, tx, ty = ticks[k]
        x, y, yaw = float(r["x_m"]), float(r["y_m"]), float(r["yaw_rad"])
        a["est"].append(math.degrees(math.remainder(yaw - math.atan2(ey - y, ex - x), math.tau)))  # type: ignore[union-attr]
        a["true"].append(math.degrees(math.remainder(yaw - math.atan2(ty - y, tx - x), math.tau)))  # type: ignore[union-attr]
    out: dict[str, Any] = {
        "est_p95_m": round(s["estimation_error_m"]["settled_p95"], 3),
        "as_p95_m": round(s["as_error_m"]["settled_p95"], 3),
        "not_recovered": sum(1 for r in s.get("recovery_ticks", []) if r is None),
        "jumps": len(s.get("jumps", [])),
        "ranges_lost": sum(1 for e in s.get("failsafe_events", []) if e.get("trigger") == "ranges_lost"),
        "range_share": {a: round(v["ranged"] / max(1, v["ticks"]), 2) for a, v in per.items()},  # type: ignore[operator]
        "heading_est_deg": {a: _quantiles(v["est"]) for a, v in per.items()},  # type: ignore[arg-type]
        "heading_true_deg": {a: _quantiles(v["true"]) for a, v in per.items()},  # type: ignore[arg-type]
        "in_view": {a: round(sum(abs(e) <= 30 for e in v["true"]) / max(1, len(v["true"])), 2)  # type: ignore[union-attr,arg-type]
                    for a, v in per.items()},
    }
    vr = s.get("vision_ranges")
    if vr:
        out["vision"] = {a: {k: (round(v[k], 4) if isinstance(v.get(k), float) else v.get(k))
                             for k in ("frames", "ranges", "err_p50_m", "err_p95_m")} for a, v in vr.items()}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--duration", type=float, default=30.0, help="each run's encircling time [s]")
    p.add_argument("--ranging", choices=("vision", "sensor"), default="vision")
    p.add_argument("--dead-reckoning", action="store_true",
                   help="the Tellos fly on dead reckoning (default: the motion-capture bridge's poses, --mocap)")
    p.add_argument("--config", help="a config file (default: the built-in default scenario)")
    p.add_argument("--out", help="where the run folders go (default: a temporary folder)")
    p.add_argument("extra", nargs="*", help="further arguments of the dry run (after --)")
    a = p.parse_args(argv)
    base = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="bench-vision-"))
    base.mkdir(parents=True, exist_ok=True)
    config = base / "config.toml"  # the config on a free loopback port (other dry runs may use the default's)
    text = Path(a.config).read_text() if a.config else subprocess.run(
        [sys.executable, "-m", "groundstation", "config"], capture_output=True, text=True, check=True,
        timeout=60).stdout
    config.write_text(re.sub(r"tcp/127\.0\.0\.1:\d+", f"tcp/127.0.0.1:{free_loopback_port()}", text))
    rows = []
    for i in range(a.runs):
        out = base / f"run{i}"
        load = os.getloadavg()[0]
        cmd = [sys.executable, "-m", "groundstation", "--sitl", "--driver", "tello", "--ranging", a.ranging,
               "--duration", str(a.duration), "--headless", "--no-plots", "--out", str(out),
               "--config", str(config), "--dead-reckoning" if a.dead_reckoning else "--mocap", *a.extra]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=a.duration * 4 + 120)
        if proc.returncode != 0:
            print(json.dumps({"run": i, "error": proc.returncode, "tail": proc.stderr[-500:]}), flush=True)
            continue
        row = {"run": i, "load_avg_1m": round(load, 2), **score(out)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if rows:
        print(json.dumps({"ranging": a.ranging, "position": "dead_reckoning" if a.dead_reckoning else "mocap",
                          "runs": len(rows), "out": str(base),
                          "est_p95_m": [r["est_p95_m"] for r in rows], "as_p95_m": [r["as_p95_m"] for r in rows],
                          "not_recovered": [r["not_recovered"] for r in rows],
                          "ranges_lost": [r["ranges_lost"] for r in rows],
                          "load_avg_1m": [r["load_avg_1m"] for r in rows]}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
