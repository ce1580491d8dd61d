"""Issue 12's "wrong or misleading output": what the run summary, the recorder and `config` say.

- a jump too close to the end of the run to judge is ``"too_close_to_end"``, not null (never recovered);
- |e_s| is computed per tick with that tick's team, an outside agent by its odometry;
- an outside agent's odometry (no tick, its own rate) is filed under the tick received nearest to it;
- ``groundstation config --config FILE`` does not call the user's file the built-in default.
"""

from __future__ import annotations

import csv
import io
import math
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.app.cli import main
from groundstation.app.liveview import _recovery_str
from groundstation.app.recorder import Recorder
from groundstation.core.metrics import TOO_CLOSE_TO_END, judge_recovery, recovery_ticks, target_summary
from groundstation.wire.protocol import Keys


def test_a_jump_two_ticks_before_the_end_is_too_close_to_judge() -> None:
    ticks = np.arange(0, 301)
    est = np.full(ticks.size, 0.01)
    as_ = np.full(ticks.size, 0.01)
    est[(ticks > 100) & (ticks <= 300)] = 1.0  # after the jump at 100: never recovered (200 ticks)
    s = target_summary(ticks, est, as_, [50, 100, 298])
    assert s["recovery_ticks"][0] == 1
    assert s["recovery_ticks"][1] is None  # judged, and never recovered before the next jump
    assert s["recovery_ticks"][2] == TOO_CLOSE_TO_END
    # a last jump with 20 ticks left that does not recover is judged: null
    assert judge_recovery(ticks, [None], [280]) == [None]
    assert judge_recovery(ticks, [None], [281]) == [TOO_CLOSE_TO_END]
    assert judge_recovery(ticks, [3], [299]) == [3]  # recovered in time: the number stands
    assert recovery_ticks(ticks, est, as_, [298]) == [None]  # the plain function keeps int | None


def test_the_summary_table_says_too_close_to_the_end() -> None:
    text = _recovery_str([4, 14, None, TOO_CLOSE_TO_END])
    assert "2/3 recovered" in text and "1 never recovered" in text and "1 too close to the end to judge" in text
    assert "too close" not in _recovery_str([4, None])


class _NoBus:
    keys = Keys()


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _feed(rec: Recorder, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
    rec._on_msg(kind, ids, {"v": 1, "seq": 0, **msg})


def _odom(x: float, y: float, t: float) -> dict[str, Any]:
    return {"t": t, "x": x, "y": y, "z": 1.0, "yaw": 0.0, "vx": 0.0, "vy": 0.0, "vz": 0.0}


def _estimate(k: int, team: list[str]) -> dict[str, Any]:
    return {"t": 0.1 * k, "tick": k, "x": 0.0, "y": 0.0, "cov": [[1, 0], [0, 1]], "min_info_eig": 1.0,
            "health": "ok", "agents": team, "team": team}


def test_as_error_per_tick_with_that_ticks_team_and_the_outside_agent_nearest_in_time(tmp_path: Path) -> None:
    """A SITL pair (a1, a2) at ±2 m on x; an outside agent e1 at 20 Hz on a 10 Hz tick joins at tick 2 and
    leaves after tick 3. Every tick's |e_s| uses the team of that tick; e1's position is its sample
    received nearest to the tick's truth (the first one after it), not the last one filed under the tick."""
    clock = _Clock()
    rec = Recorder(_NoBus(), {"target": ["a1", "a2"]}, clock=clock)  # type: ignore[arg-type]
    for k in range(6):
        clock.now = 10.0 + 0.1 * k
        team = ["a1", "a2", "e1"] if k in (2, 3) else ["a1", "a2"]
        # the three-agent formation 120° apart on the 2 m circle around the origin: centroid at the target
        pos = {"a1": (2.0, 0.0), "a2": (-2.0, 0.0)} if len(team) == 2 else {
            "a1": (2.0, 0.0), "a2": (-1.0, math.sqrt(3.0)), "e1": (-1.0, -math.sqrt(3.0))}
        _feed(rec, "truth", {}, {"t": 0.1 * k, "tick": k, "targets": {"target": {"x": 0.0, "y": 0.0}},
                                 "agents": {a: {"x": p[0], "y": p[1], "z": 1.0} for a, p in pos.items() if a != "e1"},
                                 "jumped": []})
        for a in ("a1", "a2"):
            _feed(rec, "odom", {"agent": a}, {**_odom(*pos[a], 0.1 * k), "tick": k})
        clock.now += 0.002
        _feed(rec, "estimate", {"target": "target"}, _estimate(k, team))
        if k in (2, 3):
            # at 20 Hz: one sample on its slot just after the truth, one 50 ms later (a rotation step further)
            clock.now += 0.001
            _feed(rec, "odom", {"agent": "e1"}, _odom(*pos["e1"], 500.0 + 0.1 * k))
            clock.now += 0.04  # (nearer this tick than the next)
            _feed(rec, "odom", {"agent": "e1"}, _odom(pos["e1"][0] + 0.26, pos["e1"][1] - 0.1, 500.05 + 0.1 * k))
    tab = rec.target_table()["target"]
    assert list(tab["tick"]) == [0, 1, 2, 3, 4, 5]
    assert np.allclose(tab["as_err_m"], 0.0, atol=1e-9), tab["as_err_m"]  # every tick, with its own team
    _, agents_csv = rec.write(tmp_path)
    rows = [r for r in csv.DictReader(agents_csv.open()) if r["agent"] == "e1"]
    assert [r["tick"] for r in rows] == ["2", "3"]
    for r in rows:
        assert float(r["x_m"]) == -1.0 and abs(float(r["y_m"]) + math.sqrt(3.0)) < 1e-12
        assert 0.0 < float(r["odom_offset_s"]) < 0.01  # its sample 3 ms after the truth's receipt
    a1 = [r for r in csv.DictReader(agents_csv.open()) if r["agent"] == "a1"]
    assert all(r["odom_offset_s"] == "" for r in a1)  # tick-stamped odometry: its own tick


def test_config_of_a_file_is_not_called_the_built_in_default(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text("[sim]\nseed = 7\n")
    out = io.StringIO()
    with redirect_stdout(out):
        assert main(["config", "--config", str(f)]) == 0
    head = out.getvalue().splitlines()[:3]
    assert not any("built-in default" in ln for ln in head), head
    assert any(str(f) in ln for ln in head), head
    out = io.StringIO()
    with redirect_stdout(out):
        assert main(["config"]) == 0
    assert "built-in default" in out.getvalue().splitlines()[1]


def test_errors_png_title_and_time_axis_label_do_not_overlap(tmp_path: Path, monkeypatch: Any) -> None:
    from test_plots import write_synthetic_run  # tests/unit is on sys.path (not a package): works run alone too

    from groundstation.app import plots

    figs: list[Any] = []
    real_save = plots._save

    def keep(fig: Any, out_path: Path) -> Path:
        figs.append(fig)
        return real_save(fig, out_path)

    monkeypatch.setattr(plots, "_save", keep)
    plots.plot_errors(write_synthetic_run(tmp_path / "run"))
    fig = figs[0]
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    renderer = FigureCanvasAgg(fig).get_renderer()
    fig.tight_layout()
    ax_e = fig.axes[0]
    top = [a for a in ax_e.child_axes if a.xaxis.get_label_text() == "t [s]"]
    assert top, "no top time axis"
    label = top[0].xaxis.label.get_window_extent(renderer)
    title = ax_e.title if ax_e.get_title() else ax_e._left_title
    box = title.get_window_extent(renderer)
    assert not box.overlaps(label), (box, label)
    ticks = [t.get_window_extent(renderer) for t in top[0].get_xticklabels() if t.get_text()]
    assert not any(box.overlaps(t) for t in ticks), "the title sits on the top tick labels"
