"""The paper's scenario end to end: ``run_sitl`` in lockstep over real loopback Zenoh sessions.

Accuracy over ten seeds, the shape of ``summary.json``, determinism of lockstep runs and
the contents of the run folder.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from groundstation.app.run import RunOptions, run_sitl, with_loopback_port
from groundstation.config import Config, paper_scenario
from integration.stack_helpers import assert_same_run_file

STEPS = 300
SEEDS = range(10)
ERROR_BLOCK_KEYS = ("settled_max", "settled_p95", "rms", "peak")


def seeded(seed: int, estimator: str = "paper") -> Config:
    """The paper's scenario with the paper's estimator (unless told otherwise)."""
    cfg = with_loopback_port(paper_scenario())
    return cfg.replace(sim=dataclasses.replace(cfg.sim, seed=seed),
                       estimator=dataclasses.replace(cfg.estimator, kind=estimator))


def run(seed: int, out_dir: Path | None = None, plots: bool = False, estimator: str = "paper") -> dict[str, Any]:
    return run_sitl(seeded(seed, estimator), RunOptions(steps=STEPS, speed=math.inf, headless=True, out_dir=out_dir,
                                                        plots=plots))


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[int, tuple[dict[str, Any], Path]]:
    """One lockstep run per seed (no plots), with its run folder."""
    out: dict[int, tuple[dict[str, Any], Path]] = {}
    for s in SEEDS:
        d = tmp_path_factory.mktemp(f"seed{s}")
        out[s] = (run(s, d), d)
    return out


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


# --------------------------------------------------------------------------- accuracy


def test_median_settled_errors_over_ten_seeds(runs: dict[int, tuple[dict[str, Any], Path]]) -> None:
    est = [runs[s][0]["estimation_error_m"]["settled_max"] for s in SEEDS]
    as_ = [runs[s][0]["as_error_m"]["settled_max"] for s in SEEDS]
    assert all(_is_number(e) and math.isfinite(e) for e in est + as_), (est, as_)
    assert statistics.median(est) <= 0.2, est
    assert statistics.median(as_) <= 0.5, as_


def test_window_estimator_beats_the_paper_over_ten_seeds() -> None:
    """The default estimator, over the bus: well inside the paper's 0.12 m / 0.38 m."""
    sums = [run(s, estimator="window") for s in SEEDS]
    assert all(x["estimator"] == "window" for x in sums)
    assert statistics.median(x["estimation_error_m"]["settled_max"] for x in sums) <= 0.05
    assert statistics.median(x["as_error_m"]["settled_max"] for x in sums) <= 0.12
    assert all(x["lost_ticks"] == 0 for x in sums)


# --------------------------------------------------------------------------- summary shape


@pytest.mark.parametrize("seed", SEEDS)
def test_summary_has_required_keys_and_types(runs: dict[int, tuple[dict[str, Any], Path]], seed: int) -> None:
    s, _ = runs[seed]
    assert isinstance(s["steps"], int) and s["steps"] == STEPS
    assert _is_number(s["dt_s"]) and s["dt_s"] == pytest.approx(0.1)
    assert isinstance(s["seed"], int) and s["seed"] == seed
    assert s["agents"] == ["a1", "a2"]
    assert s["targets"] == ["target"]

    jumps = s["jumps"]
    assert isinstance(jumps, list) and jumps, jumps
    assert all(isinstance(j, int) and not isinstance(j, bool) for j in jumps)
    assert jumps[0] == 0
    assert jumps == sorted(set(jumps)) and all(0 <= j <= STEPS for j in jumps)
    assert all(b - a >= 20 for a, b in itertools.pairwise(jumps)), "jumps closer than the minimum gap"

    for block in ("estimation_error_m", "as_error_m"):
        stats = s[block]
        assert isinstance(stats, dict)
        for k in ERROR_BLOCK_KEYS:
            assert _is_number(stats[k]) and math.isfinite(stats[k]) and stats[k] >= 0, (block, k, stats)
        assert stats["settled_p95"] <= stats["settled_max"] <= stats["peak"]

    rec = s["recovery_ticks"]
    assert isinstance(rec, list) and len(rec) == len(jumps)
    assert all(r is None or r == "too_close_to_end" or (isinstance(r, int) and not isinstance(r, bool) and r > 0)
               for r in rec), rec
    assert all(r != "too_close_to_end" for r in rec[:-1]), rec  # only the last jump can be too late to judge

    assert _is_number(s["wall_s"]) and s["wall_s"] > 0
    assert _is_number(s["realtime_factor"]) and s["realtime_factor"] > 0
    assert s["realtime_factor"] == pytest.approx(STEPS * s["dt_s"] / s["wall_s"])

    bus = s["bus"]
    for k in ("published", "received", "rejected"):
        assert isinstance(bus[k], int), (k, bus)
    assert bus["rejected"] == 0
    assert bus["published"] > 0 and bus["received"] > 0


# --------------------------------------------------------------------------- determinism


def _read(p: Path) -> bytes:
    return p.read_bytes()


def test_same_seed_gives_identical_ticks_csv(runs: dict[int, tuple[dict[str, Any], Path]], tmp_path: Path) -> None:
    again = tmp_path / "again"
    summary = run(0, again)
    first = runs[0][1]
    # identical, row by row (the service's answer to the extra final tick is racy: see assert_same_run_file)
    assert_same_run_file(again / "ticks.csv", first / "ticks.csv", STEPS)
    assert_same_run_file(again / "agents.csv", first / "agents.csv", STEPS)
    assert summary["jumps"] == runs[0][0]["jumps"]


def test_different_seed_gives_different_ticks_csv(runs: dict[int, tuple[dict[str, Any], Path]]) -> None:
    a, b = runs[0][1] / "ticks.csv", runs[1][1] / "ticks.csv"
    assert _read(a) != _read(b)
    assert runs[0][0]["jumps"] != runs[1][0]["jumps"]


# --------------------------------------------------------------------------- run folder


def test_run_folder_contents(tmp_path: Path) -> None:
    out = tmp_path / "run"
    summary = run(2, out, plots=True)
    for name in ("summary.json", "errors.png", "trajectory.png", "ticks.csv", "agents.csv"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for png in ("errors.png", "trajectory.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png

    on_disk = json.loads((out / "summary.json").read_text())  # strict JSON: NaN would not load back
    assert on_disk == json.loads(json.dumps(summary))
    assert on_disk["steps"] == STEPS and on_disk["seed"] == 2

    with (out / "ticks.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == STEPS + 1
    assert [int(r["tick"]) for r in rows] == list(range(STEPS + 1))
    assert {r["target"] for r in rows} == {"target"}
    jumps = [int(r["tick"]) for r in rows if r["jump"] == "1"]
    assert jumps == summary["jumps"]

    with (out / "agents.csv").open(newline="") as fh:
        arows = list(csv.DictReader(fh))
    assert len(arows) == 2 * (STEPS + 1)
    assert {r["agent"] for r in arows} == {"a1", "a2"}


def test_the_run_file_comparison_only_forgives_a_missing_final_answer(
        runs: dict[int, tuple[dict[str, Any], Path]], tmp_path: Path) -> None:
    """Self-check of assert_same_run_file, on a real run's ticks.csv."""
    src = runs[0][1] / "ticks.csv"
    with src.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    fields = list(rows[0])

    def variant(name: str, change: Callable[[list[dict[str, str]]], None]) -> Path:
        rs = [dict(r) for r in rows]
        change(rs)
        d = tmp_path / name
        d.mkdir()
        with (d / "ticks.csv").open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields)
            w.writeheader()
            w.writerows(rs)
        return d / "ticks.csv"

    def answered(rs: list[dict[str, str]]) -> None:  # the source run may itself have hit the race
        if rs[-1]["est_x_m"] == "":
            rs[-1].update(est_x_m="0.5", est_y_m="0.5", est_err_m="0.1", health="ok", min_info_eig="0.3")

    def unanswered(rs: list[dict[str, str]]) -> None:
        rs[-1].update(est_x_m="", est_y_m="", est_err_m="", health="", min_info_eig="")

    base = variant("base", answered)
    assert_same_run_file(base, base, STEPS)
    assert_same_run_file(base, variant("missing", unanswered), STEPS)
    assert_same_run_file(variant("missing2", unanswered), base, STEPS)
    bad = {
        "an earlier estimate": lambda rs: rs[150].update(est_x_m="1.0"),
        "a different final estimate": lambda rs: rs[-1].update(est_x_m="1.0"),
        "the final truth": lambda rs: rs[-1].update(target_x_m="1.0"),
        "a missing row": lambda rs: rs.pop(10),
    }
    for name, change in bad.items():
        with pytest.raises(AssertionError):
            assert_same_run_file(base, variant(name.replace(" ", "_"), lambda rs, c=change: (answered(rs), c(rs))),
                                 STEPS)
