"""groundstation/app/bench_vision.py runs and prints its figures (the figures themselves are its job)."""

from __future__ import annotations

import pytest

from groundstation.app.bench_vision import accuracy, main


def test_bench_vision_prints_the_pipeline_and_worker_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--frames", "12", "--skip-emulator", "--skip-accuracy", "--seconds", "1"]) == 0
    out = capsys.readouterr().out
    assert "frames/s" in out and "submission -> range" in out


def test_the_accuracy_sweep_ranges_every_view_within_the_bound() -> None:
    rows = accuracy()
    assert rows[0]["distance_m"] == 0.5 and rows[-1]["distance_m"] == 6.0
    for r in rows:
        assert r["ranged_share"] == 1.0, r
        assert r["max_abs_err_m"] <= r["budget_m"], r
