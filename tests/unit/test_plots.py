"""Tests of groundstation.app.plots on a synthetic run folder (no SITL, no bus)."""

from __future__ import annotations

import csv
import logging
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from groundstation.app import plots

TICK_COLUMNS = (
    "tick,t_s,target,target_x_m,target_y_m,est_x_m,est_y_m,est_err_m,as_err_x_m,as_err_y_m,as_err_m,health,"
    "min_info_eig,n_agents,jump"
).split(",")
AGENT_COLUMNS = "tick,t_s,agent,target,x_m,y_m,z_m,yaw_rad,range_m,cmd_vx_mps,cmd_vy_mps,cmd_mode".split(",")


def _fmt(value: float | None) -> str:
    """CSV cell as the recorder writes it: empty for unknown."""
    if value is None or not math.isfinite(value):
        return ""
    return f"{value:.6f}"


def write_synthetic_run(
    run_dir: Path,
    steps: int = 300,
    dt_s: float = 0.1,
    targets: tuple[str, ...] = ("target",),
    jumps: tuple[int, ...] = (70, 170),
    truth: bool = True,
) -> Path:
    """Write ``ticks.csv`` and ``agents.csv`` of a made-up run into ``run_dir`` and return it.

    Each target drifts at constant velocity and jumps at ``jumps``; the estimation error (noise-free) is the jump
    displacement decaying exponentially; two agents per target circle the estimate anti-synchronously at 2 m.
    Agent ``*-b`` drops its range reading every 40 ticks.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    tau = 12.0  # decay constant of the errors [ticks]
    radius = 2.0  # [m]
    omega = 0.05  # angular rate [rad/tick]
    tick_rows: list[list[str]] = []
    agent_rows: list[list[str]] = []
    for ti, tid in enumerate(targets):
        s0 = np.array([ti * 12.0, ti * 4.0])
        v = np.array([0.02, 0.008])  # [m/tick]
        theta = {k: np.array([3.0, -2.0]) * (1 if i % 2 == 0 else -0.8) for i, k in enumerate(jumps)}
        offset = np.zeros(2)
        agents = (f"{tid}-a", f"{tid}-b") if len(targets) > 1 else ("a1", "a2")
        prev = {a: None for a in agents}
        for k in range(steps + 1):
            if k in theta:
                offset = offset + theta[k]
            s = s0 + v * k + offset
            e = np.array([0.4, -0.3]) * math.exp(-k / tau)
            for km, th in theta.items():
                if k >= km:
                    e = e + th * math.exp(-(k - km) / tau)
            est = s - e
            e_s = 0.08 * np.array([1.0, 0.5]) + 0.5 * e
            tick_rows.append(
                [
                    str(k),
                    f"{k * dt_s:.3f}",
                    tid,
                    _fmt(s[0] if truth else None),
                    _fmt(s[1] if truth else None),
                    _fmt(est[0]),
                    _fmt(est[1]),
                    _fmt(float(np.linalg.norm(e)) if truth else None),
                    _fmt(e_s[0] if truth else None),
                    _fmt(e_s[1] if truth else None),
                    _fmt(float(np.linalg.norm(e_s)) if truth else None),
                    "unexcited" if k < 5 else "ok",
                    "nan" if k < 5 else "0.8",
                    "2",
                    "1" if k in theta else "0",
                ]
            )
            for ai, aid in enumerate(agents):
                phase = omega * k + ai * math.pi
                p = est + radius * np.array([math.cos(phase), math.sin(phase)])
                rng = float(np.linalg.norm(p - s))
                dropout = ai == 1 and k % 40 == 39
                vel = (p - prev[aid]) / dt_s if prev[aid] is not None else np.zeros(2)
                prev[aid] = p
                agent_rows.append(
                    [
                        str(k),
                        f"{k * dt_s:.3f}",
                        aid,
                        tid,
                        _fmt(p[0]),
                        _fmt(p[1]),
                        "1.000000",
                        _fmt(phase + math.pi / 2),
                        "" if dropout else _fmt(rng),
                        _fmt(vel[0]),
                        _fmt(vel[1]),
                        "velocity",
                    ]
                )
    for name, header, rows in (("ticks.csv", TICK_COLUMNS, tick_rows), ("agents.csv", AGENT_COLUMNS, agent_rows)):
        with (run_dir / name).open("w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(header)
            writer.writerows(sorted(rows, key=lambda r: int(r[0])))
    return run_dir


def assert_nontrivial_png(path: Path) -> None:
    """The file is a PNG larger than 300x300 px that is not a single colour."""
    import matplotlib.image as mpimg

    assert path.is_file()
    img = mpimg.imread(path)
    assert img.ndim == 3
    assert img.shape[0] > 300 and img.shape[1] > 300
    flat = img.reshape(-1, img.shape[2])
    assert float(np.ptp(flat, axis=0).max()) > 0.1
    assert len(np.unique(flat[:: max(1, flat.shape[0] // 20000)], axis=0)) > 10


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    return write_synthetic_run(tmp_path / "run")


def test_plot_errors_writes_png(run_dir: Path) -> None:
    out = plots.plot_errors(run_dir)
    assert out == run_dir / "errors.png"
    assert_nontrivial_png(out)


def test_plot_trajectory_writes_png(run_dir: Path) -> None:
    out = plots.plot_trajectory(run_dir)
    assert out == run_dir / "trajectory.png"
    assert_nontrivial_png(out)


def test_custom_out_path_and_absent_snapshots(run_dir: Path, tmp_path: Path) -> None:
    out = plots.plot_trajectory(run_dir, tmp_path / "sub" / "traj.png", snapshots=(5000, 6000))
    assert out == tmp_path / "sub" / "traj.png"
    assert_nontrivial_png(out)
    out = plots.plot_errors(run_dir, tmp_path / "sub" / "err.png")
    assert_nontrivial_png(out)


def test_pick_snapshots() -> None:
    ticks = np.arange(0, 301)
    assert plots._pick_snapshots(ticks, (30, 75, 185, 300)) == [30, 75, 185, 300]
    assert plots._pick_snapshots(np.arange(0, 101), (30, 75, 185, 300)) == [30, 75]
    assert plots._pick_snapshots(ticks, (1000,)) == [0, 100, 200, 300]
    assert plots._pick_snapshots(np.array([3, 4]), ()) == [3, 4]
    assert plots._pick_snapshots(np.array([], dtype=int), (1,)) == []


def test_two_targets_and_no_ground_truth(tmp_path: Path) -> None:
    multi = write_synthetic_run(tmp_path / "multi", steps=120, targets=("t1", "t2"), jumps=(40, 90))
    assert len(plots.write_plots(multi)) == 2
    assert_nontrivial_png(multi / "errors.png")
    assert_nontrivial_png(multi / "trajectory.png")
    blind = write_synthetic_run(tmp_path / "blind", steps=80, truth=False)
    assert_nontrivial_png(plots.plot_errors(blind))
    assert_nontrivial_png(plots.plot_trajectory(blind))


def test_write_plots_writes_both(run_dir: Path) -> None:
    written = plots.write_plots(run_dir)
    assert written == [run_dir / "errors.png", run_dir / "trajectory.png"]


def test_write_plots_never_raises_on_bad_data(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    # truncated mid-line: whatever parses is plotted
    trunc = write_synthetic_run(tmp_path / "trunc", steps=60)
    for name in ("ticks.csv", "agents.csv"):
        data = (trunc / name).read_bytes()
        (trunc / name).write_bytes(data[: len(data) // 3 + 7])
    assert isinstance(plots.write_plots(trunc), list)

    # garbage
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "ticks.csv").write_bytes(bytes(range(256)) * 8)
    (garbage / "agents.csv").write_text('tick,agent\n"unterminated,\x00\nfoo,bar,baz\n')
    with caplog.at_level(logging.WARNING, logger="groundstation.app.plots"):
        assert plots.write_plots(garbage) == []
    assert any("could not write" in r.getMessage() for r in caplog.records)

    # header only, empty file, missing folder
    hdr = tmp_path / "hdr"
    hdr.mkdir()
    (hdr / "ticks.csv").write_text(",".join(TICK_COLUMNS) + "\n")
    (hdr / "agents.csv").write_text("")
    assert plots.write_plots(hdr) == []
    assert plots.write_plots(tmp_path / "does-not-exist") == []


def test_import_has_no_side_effects() -> None:
    code = "import sys, groundstation.app.plots; assert 'matplotlib' not in sys.modules, 'matplotlib imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
