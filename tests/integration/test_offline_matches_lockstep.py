"""The offline loop (used by the estimator benchmark) reproduces a lockstep run over Zenoh tick for tick."""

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


@pytest.mark.parametrize("kind", ["paper", "window"])
def test_offline_equals_lockstep(kind: str, tmp_path: Path) -> None:
    cfg = paper_scenario()
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, seed=4, range_noise_m=0.05, dropout_probability=0.1),
                      estimator=dataclasses.replace(cfg.estimator, kind=kind))
    steps = 150
    trace = simulate(cfg, steps)["target"]
    run_sitl(with_loopback_port(cfg), RunOptions(steps=steps, speed=math.inf, headless=True, out_dir=tmp_path,
                                                 plots=False))
    rows = list(csv.DictReader((tmp_path / "ticks.csv").open()))[:steps]
    np.testing.assert_allclose([float(r["est_err_m"]) for r in rows], trace.est_err_m, atol=1e-9)
    np.testing.assert_allclose([float(r["as_err_m"]) for r in rows], trace.as_err_m, atol=1e-9)
    assert [int(r["tick"]) for r in rows if r["jump"] == "1"] == [j for j in trace.jumps if j < steps]
