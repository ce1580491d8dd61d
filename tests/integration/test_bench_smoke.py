"""Smoke test of ``groundstation bench``: the speed benchmark, quick settings, 2 agents only.

Behaviour only (it returns 0 and prints a table with a ticks-per-second figure); no timing
is asserted, the machine may be slow or busy.
"""

from __future__ import annotations

import argparse
import re

import pytest

from groundstation.app import bench


@pytest.mark.timeout(60)
def test_quick_speed_bench_prints_ticks_per_second(capsys: pytest.CaptureFixture[str]) -> None:
    args = argparse.Namespace(which=["speed"], seeds=5, quick=True, log_level="WARNING", speed_teams=[1])
    assert bench.main(args) == 0
    out = capsys.readouterr().out
    assert "machine" in out and "eclipse-zenoh" in out
    assert "speed: lockstep" in out and "ticks/s" in out
    # the 2-agent row: agents, teams, ticks, wall [s], ticks/s, ...
    row = re.search(r"^\W*2\W+1\W+60\W+(\d+\.\d+)\W+(\d+\.\d+)\W", out, re.MULTILINE)
    assert row is not None, out
    wall_s, ticks_per_s = float(row.group(1)), float(row.group(2))
    assert wall_s > 0 and ticks_per_s > 0
    assert ticks_per_s == pytest.approx(60 / wall_s, rel=0.01)


def test_the_mavlink_benchmark_runs_one_vehicle() -> None:
    """groundstation/app/bench_mavlink.py on one emulated vehicle: it measures something (figures are its job)."""
    from groundstation.app.bench_mavlink import run

    r = run(1, 0.5, 2)
    assert r["vehicles"] == 1 and r["odom_median_hz"] > 0 and 0 < r["cmd_max_ms"] < 1000


@pytest.mark.timeout(90)
def test_quick_scale_bench_answers_two_agents(capsys: pytest.CaptureFixture[str]) -> None:
    """``groundstation bench scale --quick --agents 2``: the world in its own process, batches on; the table has
    the 2-agent row with its answered share and the service's cost per tick."""
    args = argparse.Namespace(which=["scale"], seeds=5, quick=True, log_level="WARNING", scale_agents=(2,),
                              scale_rate=10.0)
    assert bench.main(args) == 0
    out = capsys.readouterr().out
    assert "scale: real time" in out and "command: groundstation bench scale --seeds 5 --quick --agents 2" in out
    row = re.search(r"^\W*2\W+10 Hz\W+(\d+)\W+(\d+\.\d) %", out, re.MULTILINE)
    assert row is not None, out
    assert int(row.group(1)) > 0 and float(row.group(2)) > 50.0
