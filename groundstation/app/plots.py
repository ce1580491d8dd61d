"""Figures of a finished run, after the paper's error and trajectory figures.

Input is a run folder written by the recorder:

* ``ticks.csv``  -- one row per tick per target: ``tick,t_s,target,target_x_m,target_y_m,est_x_m,est_y_m,
  est_err_m,as_err_x_m,as_err_y_m,as_err_m,health,min_info_eig,n_agents,jump``
* ``agents.csv`` -- one row per tick per agent: ``tick,t_s,agent,target,x_m,y_m,z_m,yaw_rad,range_m,
  cmd_vx_mps,cmd_vy_mps,cmd_mode``

Units: positions [m, world xy], errors [m], time [s], ticks [-]. Numeric fields may be empty or ``nan``.

The module has no import-time side effects: matplotlib is imported and switched to the ``Agg`` backend inside
the plotting functions only. Figures are built with :class:`matplotlib.figure.Figure` directly (not pyplot), so
no global figure state is kept and nothing leaks between calls.
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover - typing only
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

log = logging.getLogger("groundstation.app.plots")

TICKS_CSV = "ticks.csv"
AGENTS_CSV = "agents.csv"
ERRORS_PNG = "errors.png"
TRAJECTORY_PNG = "trajectory.png"

PAPER_EST_ERR_BOUND_M = 0.12
"""Settled bound on |e_hat| reported by the paper [m]."""
PAPER_AS_ERR_BOUND_M = 0.38
"""Settled bound on |e_s| reported by the paper [m]."""

DEFAULT_SNAPSHOTS: tuple[int, ...] = (30, 75, 185, 300)
"""Snapshot ticks of the paper's trajectory figure."""

FIGSIZE_IN = (9.0, 6.0)
DPI = 120

_TARGET_COLOURS = ("black", "tab:brown", "tab:gray", "darkred", "darkgreen", "navy")
_SNAPSHOT_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "h", "<", ">")


# --------------------------------------------------------------------------------------------------------------
# CSV reading
# --------------------------------------------------------------------------------------------------------------


@dataclass
class _Series:
    """Rows of one target or one agent, sorted by tick. Missing numbers are NaN."""

    tick: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=int))
    cols: dict[str, np.ndarray] = field(default_factory=dict)
    text: dict[str, list[str]] = field(default_factory=dict)

    def col(self, name: str) -> np.ndarray:
        """Numeric column ``name`` (all NaN when the column was absent)."""
        return self.cols.get(name, np.full(self.tick.shape, np.nan))

    def at(self, name: str, tick: int) -> float:
        """Value of numeric column ``name`` at ``tick`` (NaN when the tick is absent)."""
        idx = np.flatnonzero(self.tick == tick)
        if idx.size == 0:
            return math.nan
        return float(self.col(name)[idx[0]])


def _to_float(value: Any) -> float:
    """Parse a CSV cell as float; empty, ``nan`` or garbage gives NaN."""
    if value is None:
        return math.nan
    try:
        out = float(str(value).strip())
    except ValueError:
        return math.nan
    return out if math.isfinite(out) else math.nan


def _to_tick(value: Any) -> int | None:
    """Parse a CSV cell as a tick index; None when it is not an integer."""
    f = _to_float(value)
    if math.isnan(f) or f != int(f):
        return None
    return int(f)


def _read_rows(path: Path) -> list[dict[str, str]]:
    """All rows of a CSV file with a header line, as dicts (short rows padded with ``None``)."""
    with path.open("r", encoding="utf-8", errors="replace", newline="") as fh:
        reader = csv.DictReader(fh)
        if not reader.fieldnames:
            raise ValueError(f"{path}: empty or missing header")
        return list(reader)


def _group(
    rows: Iterable[dict[str, str]], key: str, numeric: tuple[str, ...], text: tuple[str, ...] = ()
) -> dict[str, _Series]:
    """Group rows by column ``key`` into per-entity series sorted by tick; rows without a valid tick are skipped."""
    raw: dict[str, list[tuple[int, dict[str, str]]]] = {}
    for row in rows:
        tick = _to_tick(row.get("tick"))
        ident = row.get(key)
        if tick is None or ident is None or str(ident).strip() == "":
            continue
        raw.setdefault(str(ident).strip(), []).append((tick, row))
    out: dict[str, _Series] = {}
    for ident, items in raw.items():
        items.sort(key=lambda it: it[0])
        series = _Series(tick=np.array([t for t, _ in items], dtype=int))
        for name in numeric:
            series.cols[name] = np.array([_to_float(r.get(name)) for _, r in items], dtype=float)
        for name in text:
            series.text[name] = [str(r.get(name) or "") for _, r in items]
        out[ident] = series
    return out


def _load_ticks(run_dir: Path) -> dict[str, _Series]:
    """Per-target series from ``ticks.csv``; raises ValueError when nothing usable is in it."""
    rows = _read_rows(Path(run_dir) / TICKS_CSV)
    numeric = ("t_s", "target_x_m", "target_y_m", "est_x_m", "est_y_m", "est_err_m", "as_err_m", "jump")
    targets = _group(rows, "target", numeric, ("health",))
    if not targets:
        raise ValueError(f"{Path(run_dir) / TICKS_CSV}: no usable rows")
    return targets


def _load_agents(run_dir: Path) -> dict[str, _Series]:
    """Per-agent series from ``agents.csv``; raises ValueError when nothing usable is in it."""
    rows = _read_rows(Path(run_dir) / AGENTS_CSV)
    agents = _group(rows, "agent", ("t_s", "x_m", "y_m", "range_m"), ("target",))
    if not agents:
        raise ValueError(f"{Path(run_dir) / AGENTS_CSV}: no usable rows")
    return agents


def _jump_ticks(series: _Series) -> list[int]:
    """Ticks k_m flagged as jump instants of one target."""
    jump = series.col("jump")
    return [int(k) for k in series.tick[np.nan_to_num(jump, nan=0.0) > 0.5]]


def _tick_to_time(targets: dict[str, _Series]) -> tuple[float, float] | None:
    """Affine map t_s = t0 + dt * tick fitted from the data, as (t0 [s], dt [s]); None when not well defined."""
    ticks = np.concatenate([s.tick for s in targets.values()]).astype(float)
    times = np.concatenate([s.col("t_s") for s in targets.values()])
    ok = np.isfinite(times)
    if ok.sum() < 2 or np.ptp(ticks[ok]) == 0:
        return None
    dt, t0 = np.polyfit(ticks[ok], times[ok], 1)
    if not (math.isfinite(dt) and dt > 0):
        return None
    resid = times[ok] - (t0 + dt * ticks[ok])
    if np.max(np.abs(resid)) > 0.5 * dt:  # not a fixed step (e.g. realtime jitter): skip the seconds axis
        return None
    return float(t0), float(dt)


# --------------------------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------------------------


def _new_figure() -> Figure:
    """A fresh Agg-backed figure of the house size and resolution."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    return Figure(figsize=FIGSIZE_IN, dpi=DPI)


def _save(fig: Figure, out_path: Path) -> Path:
    """Lay out and write ``fig`` to ``out_path`` (parent folders created) and return the path."""
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out_path, dpi=DPI)
    return out_path


def _target_colour(i: int, n: int) -> str:
    """Colour of the i-th of n targets."""
    return _TARGET_COLOURS[i % len(_TARGET_COLOURS)] if n > 1 else "black"


def plot_errors(run_dir: Path, out_path: Path | None = None) -> Path:
    """Plot |e_hat| and |e_s| [m] against the tick k, the paper's error figure.

    Two stacked subplots sharing the tick axis (a seconds axis is added on top when the step is fixed): the target
    estimation error |e_hat| = |s - s_hat| and the anti-synchronization error |e_s|, one line per target, with
    dashed vertical lines at the jump instants k_m and the paper's settled bounds (0.12 m and 0.38 m).

    Args:
        run_dir: run folder holding ``ticks.csv``.
        out_path: PNG to write; default ``run_dir / "errors.png"``.

    Returns:
        The path written.

    Raises:
        OSError, ValueError: when ``ticks.csv`` is missing or holds no usable rows.
    """
    run_dir = Path(run_dir)
    out_path = Path(out_path) if out_path is not None else run_dir / ERRORS_PNG
    targets = _load_ticks(run_dir)

    fig = _new_figure()
    ax_e, ax_s = fig.subplots(2, 1, sharex=True)
    panels: tuple[tuple[Axes, str, str, float, str], ...] = (
        (ax_e, "est_err_m", r"$\|\hat{e}(k)\|$ [m]", PAPER_EST_ERR_BOUND_M, "estimation error"),
        (ax_s, "as_err_m", r"$\|e_s(k)\|$ [m]", PAPER_AS_ERR_BOUND_M, "anti-synchronization error"),
    )
    n = len(targets)
    multi = n > 1
    for ax, col, ylabel, bound, title in panels:
        any_data = False
        for i, (tid, series) in enumerate(targets.items()):
            values = series.col(col)
            colour = f"C{i}" if multi else "tab:blue"
            label = f"{tid}" if multi else ylabel.removesuffix(" [m]")
            if np.isfinite(values).any():
                any_data = True
                ax.plot(series.tick, values, color=colour, lw=1.4, label=label)
            for j, k in enumerate(_jump_ticks(series)):
                jump_label = None
                if j == 0 and (i == 0 or multi):
                    jump_label = f"jump $k_m$ ({tid})" if multi else "jump $k_m$"
                ax.axvline(k, color=colour if multi else "tab:gray", ls="--", lw=0.9, alpha=0.7, label=jump_label)
        ax.axhline(bound, color="tab:red", ls=":", lw=1.3, label=f"paper settled bound {bound:.2f} m")
        if not any_data:
            ax.text(
                0.5,
                0.5,
                "no ground-truth error recorded",
                transform=ax.transAxes,
                ha="center",
                va="center",
                color="tab:gray",
            )
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10, loc="left")
        ax.set_ylim(bottom=0.0)
        ax.grid(True, alpha=0.35)
        ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    ax_s.set_xlabel("tick k [-]")
    all_ticks = np.concatenate([s.tick for s in targets.values()])
    ax_s.set_xlim(float(all_ticks.min()), float(max(all_ticks.max(), all_ticks.min() + 1)))

    affine = _tick_to_time(targets)
    if affine is not None:
        t0, dt = affine
        top = ax_e.secondary_xaxis("top", functions=(lambda k: t0 + dt * k, lambda t: (t - t0) / dt))
        # the time label at the right, the panel title at the left above the top tick labels: apart
        top.set_xlabel("t [s]", loc="right", labelpad=1)
        ax_e.set_title(panels[0][4], fontsize=10, loc="left", pad=16)
    fig.suptitle("Estimation and anti-synchronization errors", fontsize=12)
    return _save(fig, out_path)


def _pick_snapshots(available: np.ndarray, wanted: tuple[int, ...]) -> list[int]:
    """The wanted snapshot ticks present in ``available``; else ~4 evenly spaced ticks of ``available``."""
    avail = np.unique(available)
    if avail.size == 0:
        return []
    have = set(avail.tolist())
    present = sorted({int(k) for k in wanted if int(k) in have})
    if present:
        return present
    idx = np.unique(np.round(np.linspace(0, avail.size - 1, min(4, avail.size))).astype(int))
    return [int(avail[i]) for i in idx]


def plot_trajectory(
    run_dir: Path,
    out_path: Path | None = None,
    snapshots: tuple[int, ...] = DEFAULT_SNAPSHOTS,
) -> Path:
    """Plot agent and target paths in the world xy plane [m], the paper's trajectory figure.

    Solid lines are the true target paths (black) and agent paths (colours), the dashed line is the estimated target
    path. At each snapshot tick the agents and the target are marked (one marker shape per snapshot, annotated with
    k) and thin lines join each agent to its target. Snapshot ticks absent from the data are dropped; when none is
    present, about four evenly spaced ticks are used instead.

    Args:
        run_dir: run folder holding ``agents.csv`` and (optionally, for the target) ``ticks.csv``.
        out_path: PNG to write; default ``run_dir / "trajectory.png"``.
        snapshots: snapshot ticks k.

    Returns:
        The path written.

    Raises:
        OSError, ValueError: when neither CSV file holds usable rows.
    """
    run_dir = Path(run_dir)
    out_path = Path(out_path) if out_path is not None else run_dir / TRAJECTORY_PNG
    try:
        targets = _load_ticks(run_dir)
    except (OSError, ValueError) as exc:
        log.debug("trajectory without target rows: %s", exc)
        targets = {}
    try:
        agents = _load_agents(run_dir)
    except (OSError, ValueError):
        if not targets:
            raise
        agents = {}

    fig = _new_figure()
    ax = fig.subplots(1, 1)
    n_t = len(targets)
    target_colour = {tid: _target_colour(i, n_t) for i, tid in enumerate(targets)}
    agent_colour = {aid: f"C{i % 10}" for i, aid in enumerate(agents)}

    for tid, s in targets.items():
        suffix = f" {tid}" if n_t > 1 else ""
        tx, ty = s.col("target_x_m"), s.col("target_y_m")
        ex, ey = s.col("est_x_m"), s.col("est_y_m")
        if np.isfinite(tx).any():
            ax.plot(tx, ty, color=target_colour[tid], lw=1.8, label=f"target{suffix}")
        if np.isfinite(ex).any():
            ax.plot(ex, ey, color=target_colour[tid], lw=1.1, ls="--", alpha=0.75, label=f"estimate{suffix}")
    for aid, s in agents.items():
        ax.plot(s.col("x_m"), s.col("y_m"), color=agent_colour[aid], lw=1.0, alpha=0.85, label=f"agent {aid}")

    all_ticks = np.concatenate([s.tick for s in (*targets.values(), *agents.values())])
    snaps = _pick_snapshots(all_ticks, tuple(snapshots))
    for j, k in enumerate(snaps):
        marker = _SNAPSHOT_MARKERS[j % len(_SNAPSHOT_MARKERS)]
        # target positions at k (truth, else estimate) for the joining lines and the annotation
        target_xy: dict[str, tuple[float, float]] = {}
        for tid, s in targets.items():
            x, y = s.at("target_x_m", k), s.at("target_y_m", k)
            if not (math.isfinite(x) and math.isfinite(y)):
                x, y = s.at("est_x_m", k), s.at("est_y_m", k)
            if math.isfinite(x) and math.isfinite(y):
                target_xy[tid] = (x, y)
                ax.plot(x, y, marker=marker, ms=9, color=target_colour[tid], mfc="white", mew=2.0, ls="none", zorder=5)
        for aid, s in agents.items():
            x, y = s.at("x_m", k), s.at("y_m", k)
            if not (math.isfinite(x) and math.isfinite(y)):
                continue
            ax.plot(x, y, marker=marker, ms=7, color=agent_colour[aid], mec="black", mew=0.6, ls="none", zorder=6)
            idx = np.flatnonzero(s.tick == k)
            tid = s.text.get("target", [""] * s.tick.size)[idx[0]] if idx.size else ""
            txy = target_xy.get(tid) or (next(iter(target_xy.values())) if len(target_xy) == 1 else None)
            if txy is not None:
                ax.plot([x, txy[0]], [y, txy[1]], color=agent_colour[aid], lw=0.6, ls=":", alpha=0.8, zorder=4)
        anchors = list(target_xy.values())
        if not anchors:  # no target position: annotate next to the first agent marker
            for s in agents.values():
                x, y = s.at("x_m", k), s.at("y_m", k)
                if math.isfinite(x) and math.isfinite(y):
                    anchors = [(x, y)]
                    break
        for anchor in anchors:
            ax.annotate(
                f"k={k}",
                anchor,
                xytext=(8, 8),
                textcoords="offset points",
                fontsize=9,
                fontweight="bold",
                bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "0.6", "alpha": 0.85},
                zorder=7,
            )
        # legend proxy for the snapshot marker shape
        ax.plot([], [], marker=marker, ms=7, color="0.4", mfc="white", ls="none", label=f"snapshot k={k}")

    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Agent and target trajectories (world xy)")
    ax.grid(True, alpha=0.35)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, framealpha=0.9, borderaxespad=0.0)
    return _save(fig, out_path)


def write_plots(run_dir: Path) -> list[Path]:
    """Write ``errors.png`` and ``trajectory.png`` into ``run_dir``; never raises.

    A plot that fails (missing, truncated or garbage CSV, plotting error) is logged as a warning on the
    ``groundstation.app.plots`` logger and skipped, so a bad plot never costs a run its other outputs.

    Returns:
        The PNG paths that were written (possibly empty).
    """
    written: list[Path] = []
    run_dir = Path(run_dir)
    for name, func in (("errors", plot_errors), ("trajectory", plot_trajectory)):
        try:
            written.append(func(run_dir))
        except Exception as exc:  # a failing plot must not lose the run's other outputs  # noqa: BLE001 - visualisation must never stop the run
            log.warning("could not write %s plot for %s: %s: %s", name, run_dir, type(exc).__name__, exc)
    return written
