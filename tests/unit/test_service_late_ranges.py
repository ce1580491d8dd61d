"""A late range is used as of when it was taken (issue 11 part 3), in the real-time service.

The service's callbacks are called directly with a recording stand-in for the bus (as in
test_service_inputs.py) and a fake clock. The target drifts at 0.2 m/s; each range reaches the service
0.3 s after it was taken (a camera's latency and more) and carries its measurement time ``t``; odometry
arrives at once. Told each range's time (the sender's ``t`` plus the offset the agent's gate learnt), the
window estimator places the range in its window where it was taken and carries the fit to now with its
drift velocity: the estimate is of where the target is now. Taken as of its arrival, the same range puts
the target where it was 0.3 s ago: 0.06 m behind.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_service_inputs import make

from groundstation.service.service import Service, Team, make_estimator

DT_S = 0.1
LATE_S = 0.3
V_MPS = np.array([0.2, 0.0])


def target(t: float) -> np.ndarray:
    return np.array([1.0, 2.0]) + V_MPS * t


def agents(t: float) -> list[np.ndarray]:
    a = t / DT_S * math.pi / 24  # the anti-synchronised pair turning around the target
    z = 2.0 * np.array([math.sin(a), math.cos(a)])
    return [target(t) - z, target(t) + z]


def fly(svc: Service, now: list[float], ticks: int) -> float:
    """Real time: odometry now, ranges LATE_S late; the final |estimate - truth| [m]."""
    seq = 0
    for k in range(ticks):
        t = 50.0 + k * DT_S
        now[0] = t
        for aid, p in zip(("a1", "a2"), agents(t), strict=True):
            v = (agents(t + 1e-3)[0 if aid == "a1" else 1] - p) / 1e-3
            svc._on_agent_msg("odom", {"agent": aid}, {"v": 1, "t": t, "seq": k, "x": float(p[0]),
                              "y": float(p[1]), "z": 1.0, "yaw": 0.0, "vx": float(v[0]), "vy": float(v[1]),
                              "vz": 0.0})
        t_r = t - LATE_S
        if t_r >= 50.0:
            for aid, p in zip(("a1", "a2"), agents(t_r), strict=True):
                seq += 1
                svc._on_agent_msg("range", {"agent": aid, "target": "target"},
                                  {"v": 1, "t": t_r, "seq": seq, "range_m": float(np.linalg.norm(p - target(t_r))),
                                   "sigma_m": 0.0})
        svc.step(k, t)
    est = svc.teams["target"].estimate
    assert est is not None
    return float(np.linalg.norm(est.position_m - target(now[0])))


def test_a_late_range_is_used_at_its_measurement_time() -> None:
    svc, _, now = make("realtime")
    assert svc.teams["target"].takes_range_times  # the default window estimator
    err_m = fly(svc, now, 80)
    assert err_m < 0.01, err_m


def test_taken_as_of_its_arrival_it_lags_by_the_latency(monkeypatch: pytest.MonkeyPatch) -> None:
    """The control: the same run with the range times withheld lags by about v x latency."""
    monkeypatch.setattr(Team, "takes_range_times", property(lambda self: False))
    svc, _, now = make("realtime")
    err_m = fly(svc, now, 80)
    assert err_m == pytest.approx(float(np.linalg.norm(V_MPS)) * LATE_S, rel=0.5), err_m


def test_the_papers_tpe_has_no_time_and_is_called_as_before() -> None:
    svc, _, now = make("realtime")
    svc.cfg = svc.cfg.replace(estimator=dataclasses.replace(svc.cfg.estimator, kind="paper"))
    team = svc.teams["target"]
    svc.teams["target"] = Team(team.target, team.members, make_estimator(svc.cfg, team.target))
    assert not svc.teams["target"].takes_range_times
    assert math.isfinite(fly(svc, now, 20))
