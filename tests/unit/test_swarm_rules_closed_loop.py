"""The swarm rules in closed loop (offline.simulate runs the service's own team_commands on the SITL world)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

from groundstation.app.offline import simulate
from groundstation.config import paper_scenario
from groundstation.core.swarm_safety import inside

BOX = ((-3.0, -1.0), (4.0, -1.0), (4.0, 5.0), (-3.0, 5.0))


def _with_limits(**kw):
    cfg = paper_scenario()
    return cfg.replace(limits=dataclasses.replace(cfg.limits, **kw))


def test_the_team_stays_inside_the_polygon_while_the_target_escapes_it() -> None:
    trace = simulate(_with_limits(geofence_polygon_m=BOX), steps=300)["target"]
    assert not all(inside(BOX, tuple(p)) for p in trace.target_m)  # the target leaves the fence
    for k, agents in enumerate(trace.agents_m):
        for p in agents:
            assert inside(BOX, (float(p[0]), float(p[1]))), (k, p)
    free = simulate(paper_scenario(), steps=300)["target"]  # without it they would have left
    assert not all(inside(BOX, (float(p[0]), float(p[1]))) for a in free.agents_m for p in a)


def test_agents_that_have_been_apart_never_come_closer_than_the_separation() -> None:
    sep_m = 1.5
    trace = simulate(_with_limits(min_separation_m=sep_m), steps=300)["target"]
    apart = False
    for agents in trace.agents_m:
        d = min(math.dist(a, b) for a, b in itertools.combinations(agents.tolist(), 2))
        apart = apart or d >= sep_m
        if apart:
            assert d >= sep_m - 1e-6, d


def test_the_acceleration_limit_bounds_each_change_of_velocity() -> None:
    a_mps2 = 3.0
    cfg = _with_limits(max_accel_mps2=a_mps2)
    trace = simulate(cfg, steps=120)["target"]
    v = np.diff(trace.agents_m, axis=0) / cfg.dt_s  # (steps-1, N, 2): the velocity flown each tick
    dv = np.linalg.norm(np.diff(v, axis=0), axis=2)
    speeding_up = np.linalg.norm(v[1:], axis=2) > np.linalg.norm(v[:-1], axis=2) + 1e-9
    assert np.all(dv[speeding_up] <= a_mps2 * cfg.dt_s + 1e-6)
    free = simulate(paper_scenario(), steps=120)["target"]
    vf = np.diff(free.agents_m, axis=0) / cfg.dt_s
    assert np.max(np.linalg.norm(np.diff(vf, axis=0), axis=2)) > 5 * a_mps2 * cfg.dt_s
