"""A team that holds for want of ranges searches (``service.search_yaw_rate_rad_s``): over the bus, in lockstep.

Every range lost from tick 0 (dropout probability 1): for ``ranges_lost_hold_s`` the team circles its aging
estimate; then each agent holds position (zero velocity, the SITL vehicles stand still) and turns: it sweeps round
at the configured rate from its heading (an estimate without information is not faced; the facing is checked in
tests/unit/test_search.py), the second agent the other way round. Without the option the hold is the plain ``hold``
(test_failsafe.py).
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import math
from pathlib import Path

from groundstation.app.run import RunOptions, run_sitl
from groundstation.core.frames import wrap_angle
from integration.test_failsafe import CommandWatcher, quick_failsafe_config

RATE = 0.8
DT = 0.1


def test_a_team_without_ranges_holds_position_and_sweeps_its_heading(tmp_path: Path) -> None:
    cfg = quick_failsafe_config(seed=3)
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, dropout_probability=1.0),
                      service=dataclasses.replace(cfg.service, ranges_lost_hold_s=2.0, search_yaw_rate_rad_s=RATE))
    watcher = CommandWatcher(cfg)
    try:
        summary = run_sitl(cfg, RunOptions(steps=100, speed=math.inf, headless=True, plots=False,
                                           out_dir=tmp_path / "run", on_tick=watcher.on_tick))
        if watcher.error is not None:
            raise watcher.error
        with watcher._lock:
            cmds = {a: list(watcher.cmds.get(a, [])) for a in ("a1", "a2")}
    finally:
        watcher.close()
    lost = [e for e in summary["failsafe_events"] if e["trigger"] == "ranges_lost"]
    assert lost and lost[0]["action"] == "hold" and "turns to look for it" in lost[0]["text"], lost
    rows = list(csv.DictReader((tmp_path / "run" / "agents.csv").open()))
    ticks = list(csv.DictReader((tmp_path / "run" / "ticks.csv").open()))
    for a, ms in cmds.items():
        first = next(i for i, m in enumerate(ms) if i > 5 and m["vx"] == m["vy"] == m["vz"] == 0.0)
        assert 17 <= first <= 24, first  # 2 s of 0.1 s ticks circling first
        end = next(i for i, m in enumerate(ms) if m["mode"] != "velocity")  # the run's end: hold, then land
        assert [m["mode"] for m in ms[end:]] in (["hold", "land"], ["land"]), [m["mode"] for m in ms[end:]]
        search = ms[first:end]
        assert all(m["vx"] == m["vy"] == m["vz"] == 0.0 and m["yaw"] is not None for m in search)
        steps = [wrap_angle(b["yaw"] - c["yaw"]) for c, b in itertools.pairwise(search)]
        # the team never ranged: its estimate holds no information, so the sweep starts from the heading at once
        k0 = search[0]["tick"]
        assert all(r["health"] == "no_data" for r in ticks if r["est_x_m"])
        me = next(r for r in rows if r["agent"] == a and int(r["tick"]) == k0)
        assert abs(wrap_angle(search[0]["yaw"] - float(me["yaw_rad"]))) < 0.15, (search[0]["yaw"], me["yaw_rad"])
        # and goes on at RATE, the second agent the other way round
        rate = RATE if a == "a1" else -RATE
        sweep = [i for i, s in enumerate(steps) if abs(s - rate * DT) < 1e-6]
        assert sweep and len(sweep) == len(steps) - sweep[0], steps  # once sweeping, on and on
        assert len(sweep) >= 40, len(sweep)
        # the vehicle stands still and turns (its odometry, from the SITL world)
        mine = [r for r in rows if r["agent"] == a and r["yaw_rad"]]
        tail = mine[-30:]
        x0, y0 = float(tail[0]["x_m"]), float(tail[0]["y_m"])
        assert all(math.dist((float(r["x_m"]), float(r["y_m"])), (x0, y0)) < 0.02 for r in tail), a
        turned = sum(wrap_angle(float(q["yaw_rad"]) - float(p["yaw_rad"])) for p, q in itertools.pairwise(tail))
        assert abs(turned / (DT * (len(tail) - 1)) - rate) < 0.1, turned
