"""A lockstep run over Zenoh of a service that batches its teams' estimators (as many teams as it takes to
be on by default, ``groundstation.service.service.BATCH_MIN_TEAMS``) is the offline loop's per-team run,
tick for tick (the estimator batch in the service as a whole, its bus path included; the bit-for-bit
comparison of the two service paths is tests/unit/test_service_batched.py)."""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from groundstation.app.offline import simulate
from groundstation.app.run import RunOptions, run_sitl, with_loopback_port
from groundstation.config import multi_team_scenario
from groundstation.service.service import BATCH_MIN_TEAMS, Service


@pytest.mark.parametrize("zenoh_batch", [False, True])
def test_lockstep_with_batched_estimators_equals_the_per_team_offline_loop(tmp_path: Path, zenoh_batch: bool,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """zenoh_batch: telemetry, commands and the service's estimates as batches too (the recorder, wired in the
    dry run's process, takes the estimate batch's items as single estimates)."""
    calls: list[int] = []
    batch_update = Service._batch_update

    def counted(self: Service, steps: list, now: float) -> None:
        calls.append(len(steps))
        batch_update(self, steps, now)

    monkeypatch.setattr(Service, "_batch_update", counted)
    n_teams = BATCH_MIN_TEAMS["window"]
    cfg = multi_team_scenario(n_teams, 2)
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, seed=4, range_noise_m=0.05, dropout_probability=0.1),
                      zenoh=dataclasses.replace(cfg.zenoh, batch=zenoh_batch))
    steps = 80
    traces = simulate(cfg, steps)  # team by team
    run_sitl(with_loopback_port(cfg), RunOptions(steps=steps, speed=math.inf, headless=True, out_dir=tmp_path,
                                                 plots=False))
    assert len(calls) >= steps and max(calls) == n_teams  # the service did batch: every team in one call
    rows = list(csv.DictReader((tmp_path / "ticks.csv").open()))
    assert {r["target"] for r in rows} == set(traces)
    for tid, trace in traces.items():
        mine = [r for r in rows if r["target"] == tid][:steps]
        assert len(mine) == steps, tid
        np.testing.assert_allclose([float(r["est_err_m"]) for r in mine], trace.est_err_m, atol=1e-9)
        np.testing.assert_allclose([float(r["as_err_m"]) for r in mine], trace.as_err_m, atol=1e-9)
