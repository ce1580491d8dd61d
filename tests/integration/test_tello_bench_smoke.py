"""Smoke test of ``python -m groundstation.app.bench_tello`` (the Tello driver's benchmark): each measurement runs
on one emulated drone and returns figures; no timing is asserted (the machine may be busy)."""

from __future__ import annotations

import math

from groundstation.app import bench_tello


def test_the_tello_benchmark_measures_something() -> None:
    s = bench_tello.rc_stream(1, 1.0)
    assert s["rate_median_hz"] > 0 and s["gap_max_ms"] >= s["gap_mean_ms"] > 0
    lat = bench_tello.state_to_rc(1.0)
    assert lat["samples"] >= 3 and 0 < lat["p50_ms"] <= lat["max_ms"] < 1000
    dr = bench_tello.drift(3.0)
    assert math.isfinite(dr["rms_m"]) and 0 <= dr["final_m"] < 1.0
