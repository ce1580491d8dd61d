"""groundstation/app/bench_vision_dry_run.py scores a run folder as documented (a synthetic folder: no dry run)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from groundstation.app.bench_vision_dry_run import score

TICK_FIELDS = ["tick", "t_s", "target", "target_x_m", "target_y_m", "est_x_m", "est_y_m", "est_err_m"]
AGENT_FIELDS = ["tick", "t_s", "agent", "target", "x_m", "y_m", "z_m", "yaw_rad", "range_m"]


def _folder(tmp_path: Path) -> Path:
    """Ticks 0..99, the encircle phase 10..89; the target at the origin, the estimate 1 m east of it; agent a1 at
    (0, 5) heading south (at the target) with a range every other tick, a2 at (5, 0) heading 20 deg off west."""
    with (tmp_path / "ticks.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, TICK_FIELDS)
        w.writeheader()
        for k in range(100):
            w.writerow({"tick": k, "t_s": k / 10, "target": "t", "target_x_m": 0.0, "target_y_m": 0.0,
                        "est_x_m": 1.0, "est_y_m": 0.0, "est_err_m": 1.0})
    with (tmp_path / "agents.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, AGENT_FIELDS)
        w.writeheader()
        for k in range(100):
            w.writerow({"tick": k, "t_s": k / 10, "agent": "a1", "target": "t", "x_m": 0.0, "y_m": 5.0, "z_m": 1.0,
                        "yaw_rad": -math.pi / 2, "range_m": 5.0 if k % 2 else ""})
            w.writerow({"tick": k, "t_s": k / 10, "agent": "a2", "target": "t", "x_m": 5.0, "y_m": 0.0, "z_m": 1.0,
                        "yaw_rad": math.pi - math.radians(20.0), "range_m": ""})
    (tmp_path / "summary.json").write_text(json.dumps({
        "estimation_error_m": {"settled_p95": 1.0}, "as_error_m": {"settled_p95": 2.0}, "scored_ticks": [10, 90],
        "recovery_ticks": [5, None, "too_close_to_end"], "jumps": [20, 50, 85],
        "failsafe_events": [{"trigger": "ranges_lost"}, {"trigger": "host_shutdown"}]}))
    return tmp_path


def test_a_run_folder_is_scored(tmp_path: Path) -> None:
    s = score(_folder(tmp_path))
    assert s["est_p95_m"] == 1.0 and s["as_p95_m"] == 2.0
    assert s["not_recovered"] == 1 and s["jumps"] == 3 and s["ranges_lost"] == 1
    assert s["range_share"] == {"a1": 0.5, "a2": 0.0}
    # a1 faces the target; the estimate, 1 m east, is atan(1/5) = 11.3 deg to its left (heading less bearing: -11.3)
    assert s["heading_true_deg"]["a1"]["p50"] == pytest.approx(0.0, abs=0.05)
    assert s["heading_est_deg"]["a1"]["p50"] == pytest.approx(-math.degrees(math.atan2(1.0, 5.0)), abs=0.05)
    # a2 is 20 deg off the target (clockwise of it) and 20 deg off the estimate (straight west of it too)
    assert s["heading_true_deg"]["a2"]["p50"] == pytest.approx(-20.0, abs=0.05)
    assert s["heading_est_deg"]["a2"]["p50"] == pytest.approx(-20.0, abs=0.05)
    assert s["in_view"] == {"a1": 1.0, "a2": 1.0}
    assert "vision" not in s  # a sensor run's summary has no vision_ranges
