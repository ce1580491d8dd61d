"""``offline.simulate(..., batched=True)``: the batched estimators in the closed loop give the same
trajectories, estimates and health as the per-team loop, to the last bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from groundstation.app.offline import simulate
from groundstation.config import Config, multi_team_scenario


def _noisy(cfg: Config, kind: str, virtual_team: bool = False) -> Config:
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, range_noise_m=0.02, dropout_probability=0.1),
                      estimator=dataclasses.replace(cfg.estimator, kind=kind))
    if virtual_team:  # one team's target is the service's own model (ranges measured by the loop)
        targets = list(cfg.targets)
        targets[1] = dataclasses.replace(targets[1], virtual=True)
        cfg = cfg.replace(targets=tuple(targets))
    return cfg


@pytest.mark.parametrize(("kind", "virtual_team"), [("window", False), ("paper", False), ("window", True)])
def test_batched_simulate_equals_per_team(kind: str, virtual_team: bool) -> None:
    cfg = _noisy(multi_team_scenario(4, 2), kind, virtual_team)
    steps = 150
    per = simulate(cfg, steps=steps)
    bat = simulate(cfg, steps=steps, batched=True)
    assert per.keys() == bat.keys()
    for tid, a in per.items():
        b = bat[tid]
        np.testing.assert_array_equal(b.agents_m, a.agents_m)
        np.testing.assert_array_equal(b.estimate_m, a.estimate_m)
        np.testing.assert_array_equal(b.covariance_m2, a.covariance_m2)
        np.testing.assert_array_equal(b.ranges_m, a.ranges_m)
        np.testing.assert_array_equal(b.est_err_m, a.est_err_m)
        assert b.health == a.health
        assert b.jumps == a.jumps
    assert any(len(t.jumps) for t in per.values())  # the scenario's targets jump: re-acquisition ran


def test_batched_simulate_refuses_what_it_does_not_batch() -> None:
    cfg = multi_team_scenario(2, 2)
    with pytest.raises(ValueError, match="range_latency_s"):
        simulate(cfg, steps=2, batched=True, range_latency_s=0.2)
    track = cfg.replace(estimator=dataclasses.replace(cfg.estimator, kind="track"))
    with pytest.raises(ValueError, match="'track'"):
        simulate(track, steps=2, batched=True)


def test_simulate_refuses_the_search_it_does_not_model() -> None:
    cfg = multi_team_scenario(1, 2)
    searching = cfg.replace(service=dataclasses.replace(cfg.service, search_yaw_rate_rad_s=0.6))
    with pytest.raises(ValueError, match="search_yaw_rate_rad_s"):
        simulate(searching, steps=2)
    no_hold = searching.replace(service=dataclasses.replace(searching.service, ranges_lost_hold_s=0.0))
    assert simulate(no_hold, steps=2)  # no hold, so no search: nothing unmodelled


def test_bench_batch_prints_its_table(capsys: pytest.CaptureFixture[str]) -> None:
    from groundstation.app import bench_batch

    assert bench_batch.main(["--agents", "2", "4", "--steps", "5"]) == 0  # 0: the batched runs equalled the per-team
    out = capsys.readouterr().out.splitlines()
    rows = [line for line in out if line.strip().split("|")[0].strip().isdigit()]
    assert [int(r.split("|")[0]) for r in rows] == [2, 4]
    assert all(r.rstrip().endswith("yes") for r in rows)
