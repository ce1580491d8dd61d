"""With the predictive DASC on, the offline loop still reproduces a lockstep run over Zenoh tick for tick.

The service and the offline loop must hand ``team_commands`` the same estimate velocity and the same
previous commands; a horizon > 0 exercises the agents' predicted positions (their last commands) too.
"""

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


@pytest.mark.parametrize("latency_s", [0.0, 0.05])
def test_offline_equals_lockstep_predictive(latency_s: float, tmp_path: Path) -> None:
    cfg = paper_scenario()
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, seed=4, range_noise_m=0.05, dropout_probability=0.1),
                      controller=dataclasses.replace(cfg.controller, predictive=True, command_latency_s=latency_s))
    steps = 150
    trace = simulate(cfg, steps)["target"]
    run_sitl(with_loopback_port(cfg), RunOptions(steps=steps, speed=math.inf, headless=True, out_dir=tmp_path,
                                                 plots=False))
    rows = list(csv.DictReader((tmp_path / "ticks.csv").open()))[:steps]
    np.testing.assert_allclose([float(r["est_err_m"]) for r in rows], trace.est_err_m, atol=1e-9)
    np.testing.assert_allclose([float(r["as_err_m"]) for r in rows], trace.as_err_m, atol=1e-9)
    assert [int(r["tick"]) for r in rows if r["jump"] == "1"] == [j for j in trace.jumps if j < steps]
    # the option is really on in both: eq. (10) flies differently
    eq10 = simulate(cfg.replace(controller=dataclasses.replace(cfg.controller, predictive=False)), steps)["target"]
    assert float(np.max(np.abs(eq10.as_err_m - trace.as_err_m))) > 1e-3
