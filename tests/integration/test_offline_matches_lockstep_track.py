"""The track estimator through the service over Zenoh (lockstep) equals the offline loop tick for tick,
with eq. (10) and with the predictive DASC (the bench's track rows rest on this)."""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from groundstation.app.offline import simulate
from groundstation.app.run import RunOptions, run_sitl, with_loopback_port
from groundstation.config import paper_scenario


@pytest.mark.parametrize("predictive", [False, True])
def test_offline_equals_lockstep_track(predictive: bool, tmp_path: Path) -> None:
    cfg = paper_scenario()
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, seed=4, range_noise_m=0.05, dropout_probability=0.1),
                      estimator=dataclasses.replace(cfg.estimator, kind="track"),
                      controller=dataclasses.replace(cfg.controller, predictive=predictive))
    steps = 150
    trace = simulate(cfg, steps)["target"]
    run_sitl(with_loopback_port(cfg), RunOptions(steps=steps, speed=math.inf, headless=True, out_dir=tmp_path,
                                                 plots=False))
    rows = list(csv.DictReader((tmp_path / "ticks.csv").open()))[:steps]
    np.testing.assert_allclose([float(r["est_err_m"]) for r in rows], trace.est_err_m, atol=1e-9)
    np.testing.assert_allclose([float(r["as_err_m"]) for r in rows], trace.as_err_m, atol=1e-9)
    assert max(float(r["est_err_m"]) for r in rows[100:]) < 0.5  # tracking, not just equal
