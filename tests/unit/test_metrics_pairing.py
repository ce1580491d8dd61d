"""An estimate without a tick (real time through a hardware driver) is scored against the truth at its own
measurement time (the ranges that made it), not against the newest truth tick received when it arrived."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.app.recorder import Recorder
from groundstation.core.metrics import truth_index_at
from groundstation.wire.protocol import Keys


class _NoBus:
    keys = Keys()


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _feed(rec: Recorder, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
    rec._on_msg(kind, ids, {"v": 1, "seq": 0, **msg})


def test_the_truth_in_force_is_the_newest_at_or_before() -> None:
    times = [10.0, 10.1, 10.2]
    assert truth_index_at(10.05, times) == 0
    assert truth_index_at(10.1, times) == 1  # a truth is in force from its own time on
    assert truth_index_at(10.199, times) == 1
    assert truth_index_at(9.0, times) == 0  # before the first: the first
    assert truth_index_at(11.0, times) == 2
    with pytest.raises(ValueError, match="no truth samples"):
        truth_index_at(1.0, [])


def _run(rec: Recorder, clock: _Clock) -> None:
    """A target moving 0.02 m per 0.1 s tick along x; truth of tick k received at 100 + 0.1 k on the recorder's
    clock. Two agents range it at 100.15 (between ticks 1 and 2; their clock is 50 s behind the recorder's);
    their receipt 1 ms later is the least latency seen, so on the recorder's clock they were taken at 100.151,
    when tick 1's truth was in force (x = 0.02: the world's target moves in whole ticks). The estimate made
    from them (exactly that) arrives at 100.32, after tick 3."""
    for k in range(6):
        clock.now = 100.0 + 0.1 * k
        _feed(rec, "truth", {}, {"t": 0.1 * k, "tick": k, "targets": {"target": {"x": 0.02 * k, "y": 0.0}},
                                 "agents": {"a1": {"x": 2.0, "y": 0.0, "z": 1.0},
                                            "a2": {"x": -2.0, "y": 0.0, "z": 1.0}},
                                 "jumped": []})
        if k == 1:
            clock.now = 100.151  # received 1 ms after its measurement
            for a in ("a1", "a2"):
                _feed(rec, "range", {"agent": a, "target": "target"}, {"t": 50.15, "range_m": 2.0, "sigma_m": 0.0})
        if k == 3:
            clock.now = 100.32
            _feed(rec, "estimate", {"target": "target"}, {
                "t": 100.32, "x": 0.02, "y": 0.0, "cov": [[1, 0], [0, 1]], "min_info_eig": 1.0, "health": "ok",
                "agents": ["a1", "a2"], "team": ["a1", "a2"]})


def test_an_estimate_is_scored_against_the_truth_at_its_measurement_time(tmp_path: Path) -> None:
    clock = _Clock()
    rec = Recorder(_NoBus(), {"target": ["a1", "a2"]}, clock=clock)  # type: ignore[arg-type]
    _run(rec, clock)
    tab = rec.target_table()["target"]
    err = dict(zip(tab["tick"].astype(int).tolist(), tab["est_err_m"].tolist(), strict=True))
    assert err[1] == pytest.approx(0.0, abs=1e-9)  # filed under tick 1, in force at 100.151
    assert math.isnan(err[3])  # not under tick 3, the newest when it arrived (0.03 m off there)
    ticks_csv, _ = rec.write(tmp_path)
    row = next(r for r in csv.DictReader(ticks_csv.open()) if r["tick"] == "1")
    assert float(row["est_dt_s"]) == pytest.approx(0.051, abs=1e-9)
    assert float(row["target_x_m"]) == pytest.approx(0.02)  # the tick's own truth stays in the table

    old = Recorder(_NoBus(), {"target": ["a1", "a2"]}, clock=clock)  # type: ignore[arg-type]
    old.estimate_pairing = "received"
    _run(old, clock)
    tab = old.target_table()["target"]
    err = dict(zip(tab["tick"].astype(int).tolist(), tab["est_err_m"].tolist(), strict=True))
    assert err[3] == pytest.approx(0.04)  # the old filing: the newest truth tick, two ticks of motion off
    assert math.isnan(err[1])


def test_a_tick_stamped_estimate_keeps_its_tick() -> None:
    clock = _Clock()
    rec = Recorder(_NoBus(), {"target": ["a1", "a2"]}, clock=clock)  # type: ignore[arg-type]
    for k in range(3):
        clock.now = 100.0 + 0.1 * k
        _feed(rec, "truth", {}, {"t": 0.1 * k, "tick": k, "targets": {"target": {"x": 0.02 * k, "y": 0.0}},
                                 "agents": {}, "jumped": []})
    clock.now = 100.25
    _feed(rec, "estimate", {"target": "target"}, {
        "t": 0.0, "tick": 0, "x": 0.0, "y": 0.0, "cov": [[1, 0], [0, 1]], "min_info_eig": 1.0, "health": "ok",
        "agents": [], "team": []})
    tab = rec.target_table()["target"]
    assert tab["est_err_m"][0] == pytest.approx(0.0) and np.isnan(tab["est_err_m"][1:]).all()


def test_a_tick_stamped_range_times_its_estimate_at_that_ticks_truth_even_across_a_jump() -> None:
    """An external range source publishes tick k's range just before the world's tick-k truth (the same world
    state); the target jumps between ticks 1 and 2. The estimate from tick 2's ranges (exactly s(2)) is scored
    against s(2), filed under tick 2, not against s(1) (its range was received a hair before tick 2's truth)."""
    clock = _Clock()
    rec = Recorder(_NoBus(), {"target": ["a1", "a2"]}, clock=clock)  # type: ignore[arg-type]
    pos = {0: 0.0, 1: 0.02, 2: 1.0, 3: 1.02}
    for k in range(4):
        clock.now = 100.0 + 0.1 * k - 1e-6
        for a in ("a1", "a2"):
            _feed(rec, "range", {"agent": a, "target": "target"},
                  {"t": clock.now, "tick": k, "range_m": 2.0, "sigma_m": 0.0})
        clock.now += 1e-6
        _feed(rec, "truth", {}, {"t": 0.1 * k, "tick": k, "targets": {"target": {"x": pos[k], "y": 0.0}},
                                 "agents": {}, "jumped": ["target"] if k == 1 else []})
        clock.now += 0.03
        _feed(rec, "estimate", {"target": "target"}, {
            "t": clock.now, "x": pos[k], "y": 0.0, "cov": [[1, 0], [0, 1]], "min_info_eig": 1.0, "health": "ok",
            "agents": ["a1", "a2"], "team": ["a1", "a2"]})
    tab = rec.target_table()["target"]
    assert list(tab["tick"]) == [0, 1, 2, 3]
    assert np.allclose(tab["est_err_m"], 0.0, atol=1e-9), tab["est_err_m"]
