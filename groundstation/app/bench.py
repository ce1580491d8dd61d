"""``groundstation bench``: accuracy over seeds, lockstep speed, real-time loop latency.

Every benchmark runs end to end: the service and the SITL world in separate Zenoh
sessions of this process, talking over loopback TCP only (an explicit
``tcp/127.0.0.1:<free port>`` endpoint, scouting off), and every session is closed
at the end of its run.

- accuracy: the paper's scenario (300 ticks, lockstep, as fast as possible) over
  ``--seeds`` seeds, through :func:`groundstation.app.run.run_sitl` (so with the
  recorder), against the paper's settled bounds (0.12 m and 0.38 m);
- speed: lockstep ticks per second of :func:`~groundstation.app.run.run_sitl` for 2,
  8 and 64 agents (1, 4 and 32 two-agent teams); the goal is 300 ticks in under
  1 s with 2 agents;
- wire (``python -m groundstation.app.bench wire``): the per-message cost of the contract, encode and decode
  of each kind, in this process without a bus;
- ``speed --profile``: one more lockstep run per size with the stage counters of
  :mod:`groundstation.profiling` on, and a table of where a tick's time goes; ``speed --batch``: with
  ``zenoh.batch`` (docs/protocol.md, Batches);
- latency: in real time, from the instant the world starts publishing the
  tick-k telemetry (just before its first odometry, see
  :attr:`groundstation.drivers.sitl_runner.SimRunner.on_published`) to the arrival, on the world's own
  session, of each agent's first command stamped ``tick == k`` (same process,
  so one clock). Goals: p99 under 3 ms (2 agents, 50 Hz) and 10 ms (64 agents,
  20 Hz).

Multi-team scenarios: each SITL agent ranges to its own team's target
(:func:`groundstation.sitl.build.build_world`).

Exit code: 0 when every benchmark produced its figures (goals met or not: the
tables say), 1 when some case could not be measured.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.metadata
import io
import logging
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from groundstation.config import Config, multi_team_scenario, paper_scenario
from groundstation.core.metrics import LOST_TARGET_M, SETTLE_AFTER_JUMP_TICKS

log = logging.getLogger("groundstation.app.bench")

PAPER_EST_ERR_BOUND_M = 0.12
PAPER_AS_ERR_BOUND_M = 0.38

ACCURACY_STEPS = 300
SPEED_TEAMS = (1, 4, 32)
SPEED_STEPS = 300
SPEED_GOAL_S = 1.0  # 300 ticks, 2 agents
SPEED_REPS = 3


@dataclass(frozen=True)
class LatencyCase:
    """One real-time latency case: ``teams`` two-agent teams, ticks of ``dt_s`` at ``rate_hz``."""

    teams: int
    dt_s: float
    rate_hz: float
    goal_p99_ms: float
    split: bool = False
    """The world in its own process (as drivers are in a deployment) instead of a thread."""
    batch: bool = False
    """``zenoh.batch = true`` whatever ``--batch`` says (the scale cases)."""
    probe_obs: bool = True
    """Time the odometry's arrival at the service's session (a second, raw subscriber there: it keeps each
    sample's bytes, decoded after the run; left out of the scale cases, whose tables do not show it)."""

    @property
    def agents(self) -> int:
        return 2 * self.teams


LATENCY_CASES = (LatencyCase(1, 0.02, 50.0, 3.0), LatencyCase(1, 0.02, 50.0, 3.0, split=True),
                 LatencyCase(32, 0.05, 20.0, 10.0), LatencyCase(32, 0.05, 20.0, 10.0, split=True))
LATENCY_S = 10.0
LATENCY_WARMUP_TICKS = 10
SCALE_TEAMS = (1, 32, 128, 500)
"""``groundstation bench scale``: 2, 64, 256 and 1000 agents (issue 10's goal: 1000 at 10 Hz, p99 < 20 ms)."""
SCALE_RATE_HZ = 10.0
SCALE_GOAL_P99_MS = 20.0


def scale_cases(agents: Sequence[int] | None = None, rate_hz: float = SCALE_RATE_HZ) -> tuple[LatencyCase, ...]:
    """The scale cases: two-agent teams (``agents`` / 2 of them), ticks of ``1 / rate_hz``, the world in its own
    process, batches on."""
    teams = SCALE_TEAMS if agents is None else tuple(max(1, a // 2) for a in agents)
    return tuple(LatencyCase(t, 1.0 / rate_hz, rate_hz, SCALE_GOAL_P99_MS, split=True, batch=True, probe_obs=False)
                 for t in teams)


# --------------------------------------------------------------------------- machine


def machine_info() -> dict[str, str]:
    """CPU model, cores, OS, Python, zenoh and numpy versions."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count() or 0

    def ver(dist: str) -> str:
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            return "not installed"

    try:
        load = "{:.2f} / {:.2f} / {:.2f}".format(*os.getloadavg())
    except OSError:
        load = "n/a"
    return {
        "cpu": cpu,
        "cores": f"{os.cpu_count()} logical ({usable} usable by this process)",
        "os": platform.platform(),
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "eclipse-zenoh": ver("eclipse-zenoh"),
        "numpy": ver("numpy"),
        "load average (1/5/15 min) at start": load,
    }


# --------------------------------------------------------------------------- helpers


class _Progress:
    """A rich progress bar on a terminal, else a line on stderr every ``every`` items."""

    def __init__(self, console: Console, label: str, total: int, every: int = 1) -> None:
        self.console, self.label, self.total, self.every = console, label, total, max(1, every)
        self.done = 0
        self.t0 = time.monotonic()
        self._bar: Any = None
        self._task: Any = None

    def __enter__(self) -> _Progress:
        if self.console.is_terminal:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), console=self.console, transient=True)
            self._bar.start()
            self._task = self._bar.add_task(self.label, total=self.total)
        return self

    def advance(self, note: str = "") -> None:
        self.done += 1
        if self._bar is not None:
            self._bar.update(self._task, advance=1, description=f"{self.label} {note}".rstrip())
        elif self.done % self.every == 0 or self.done == self.total:
            print(f"bench: {self.label}: {self.done}/{self.total} done ({time.monotonic() - self.t0:.0f} s)"
                  + (f" {note}" if note else ""), file=sys.stderr, flush=True)

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()


class _WorldFailure(logging.Filter):
    """Catches run_sitl's 'the SITL world failed' record (keeps the reason, drops the traceback)."""

    def __init__(self) -> None:
        super().__init__()
        self.reason: str | None = None

    def filter(self, record: logging.LogRecord) -> bool:
        if record.getMessage().startswith("the SITL world failed"):
            exc = record.exc_info[1] if record.exc_info else None
            self.reason = f"{type(exc).__name__}: {exc}" if exc else "the SITL world failed"
            return False
        return True


def _lockstep_run(cfg: Config, steps: int, on_tick: Any = None) -> tuple[dict[str, Any], str | None]:
    """One headless lockstep run as fast as possible through run_sitl; (summary, failure or None).
    ``on_tick(k)``: called by the world after each tick."""
    from groundstation.app.run import RunOptions, run_sitl, with_loopback_port

    cfg = with_loopback_port(cfg.replace(service=dataclasses.replace(cfg.service, mode="lockstep")))
    catcher = _WorldFailure()
    run_log = logging.getLogger("groundstation.app.run")
    run_log.addFilter(catcher)
    status = io.StringIO()
    try:
        # run_sitl's headless mode prints a status line every 5 s on stderr: keep our progress readable
        with contextlib.redirect_stderr(status):
            summary = run_sitl(cfg, RunOptions(steps=steps, speed=math.inf, headless=True, plots=False,
                                               on_tick=on_tick))
    except Exception as exc:  # noqa: BLE001 - a failed case is reported, the others go on
        return {}, f"{type(exc).__name__}: {exc}"
    finally:
        run_log.removeFilter(catcher)
        other = [ln for ln in status.getvalue().splitlines() if ln and not ln.startswith("tick ")]
        if other:
            print("\n".join(other), file=sys.stderr)
    if catcher.reason or not summary or summary.get("steps") != steps:
        done = summary.get("steps") if summary else 0
        return summary, catcher.reason or f"the run ended after {done} of {steps} ticks"
    return summary, None


def _q(values: Sequence[float], pct: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), pct)) if len(values) else math.nan


def _fmt(x: float | None, digits: int = 3) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _yes(ok: bool) -> str:
    return "[green]met[/]" if ok else "[red]NOT met[/]"


# --------------------------------------------------------------------------- accuracy


@dataclass
class AccuracyResult:
    seeds: int
    failed: dict[int, str] = field(default_factory=dict)
    stats: dict[str, list[float]] = field(default_factory=dict)
    per_seed: list[dict[str, Any]] = field(default_factory=list)
    recovery: list[int] = field(default_factory=list)
    judged_jumps: int = 0
    unrecovered: int = 0
    lost_seeds: list[int] = field(default_factory=list)
    transient_seeds: list[int] = field(default_factory=list)
    timeouts: int = 0
    estimator: str = "paper"


ACC_ROWS = (
    ("estimation_error_m", "settled_max", "|ê| settled max [m]", PAPER_EST_ERR_BOUND_M),
    ("estimation_error_m", "settled_p95", "|ê| settled p95 [m]", PAPER_EST_ERR_BOUND_M),
    ("as_error_m", "settled_max", "|e_s| settled max [m]", PAPER_AS_ERR_BOUND_M),
    ("as_error_m", "settled_p95", "|e_s| settled p95 [m]", PAPER_AS_ERR_BOUND_M),
)


def bench_accuracy(seeds: int, console: Console, err: Console, steps: int = ACCURACY_STEPS,
                   estimator: str = "paper") -> AccuracyResult:
    res = AccuracyResult(seeds=seeds, stats={f"{b}.{s}": [] for b, s, _, _ in ACC_ROWS})
    res.estimator = estimator
    with _Progress(err, f"accuracy ({estimator})", seeds, every=max(1, seeds // 10)) as prog:
        for seed in range(seeds):
            cfg = paper_scenario()
            cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, seed=seed, steps=steps),
                              estimator=dataclasses.replace(cfg.estimator, kind=estimator))
            summary, failure = _lockstep_run(cfg, steps)
            prog.advance(f"seed {seed}")
            if failure:
                res.failed[seed] = failure
                continue
            row: dict[str, Any] = {"seed": seed}
            for block, stat, _, _ in ACC_ROWS:
                v = summary.get(block, {}).get(stat)
                row[f"{block}.{stat}"] = v
                if v is not None:
                    res.stats[f"{block}.{stat}"].append(float(v))
            res.per_seed.append(row)
            jumps = summary.get("jumps", [])
            rec = summary.get("recovery_ticks", [])
            for km, r in zip(jumps, rec, strict=False):
                if r is not None and not isinstance(r, str):  # str: too close to the end to judge
                    res.recovery.append(int(r))
                if km + SETTLE_AFTER_JUMP_TICKS <= steps:  # a jump near the end cannot be judged
                    res.judged_jumps += 1
                    res.unrecovered += r is None
            est_max = summary.get("estimation_error_m", {}).get("settled_max")
            if est_max is not None and est_max > LOST_TARGET_M:
                res.lost_seeds.append(seed)
            if summary.get("lost_ticks", 0) > 0:
                res.transient_seeds.append(seed)
            res.timeouts += int(summary.get("lockstep_timeouts", 0) or 0)
    _print_accuracy(res, console, steps)
    return res


def _print_accuracy(res: AccuracyResult, console: Console, steps: int) -> None:
    n_ok = res.seeds - len(res.failed)
    t = Table(title=f"accuracy: paper scenario, estimator {res.estimator!r}, {steps} ticks, lockstep, "
                    f"{n_ok} seeds (0..{res.seeds - 1})")
    for col in ("metric", "median", "p90", "max", "paper", "seeds within paper"):
        t.add_column(col, justify="left" if col == "metric" else "right")
    for block, stat, label, bound in ACC_ROWS:
        vals = res.stats[f"{block}.{stat}"]
        within = sum(v <= bound for v in vals)
        t.add_row(escape(label), _fmt(_q(vals, 50)), _fmt(_q(vals, 90)), _fmt(max(vals) if vals else None),
                  f"{bound:.2f}", f"{within}/{len(vals)}")
    console.print(t)
    rec = res.recovery
    t2 = Table(title="accuracy: jumps and losses", show_header=False)
    t2.add_column("what")
    t2.add_column("value", justify="right")
    t2.add_row("recovery ticks (recovered jumps): median / p90 / max",
               f"{_fmt(statistics.median(rec), 1) if rec else 'n/a'} / {_fmt(_q(rec, 90), 1)} / "
               f"{max(rec) if rec else 'n/a'}")
    frac = res.unrecovered / res.judged_jumps if res.judged_jumps else math.nan
    t2.add_row(f"jumps never recovered (of jumps ≥ {SETTLE_AFTER_JUMP_TICKS} ticks before the end)",
               f"{res.unrecovered}/{res.judged_jumps} = {_fmt(100 * frac, 1)} %")
    t2.add_row(f"seeds with the estimate lost (settled |ê| > {LOST_TARGET_M:g} m)",
               f"{len(res.lost_seeds)}/{n_ok}" + (escape(f" {res.lost_seeds[:10]}") if res.lost_seeds else ""))
    t2.add_row(f"seeds with |ê| > {LOST_TARGET_M:g} m at any tick (summary lost_ticks > 0; transients after jumps)",
               f"{len(res.transient_seeds)}/{n_ok}")
    t2.add_row("lockstep timeouts (all seeds)", str(res.timeouts))
    failed = escape(f" {dict(list(res.failed.items())[:3])}") if res.failed else ""
    t2.add_row("failed runs", f"{len(res.failed)}{failed}")
    console.print(t2)
    key = "estimation_error_m.settled_max"
    worst = sorted((r for r in res.per_seed if r.get(key) is not None), key=lambda r: -r[key])[:5]
    if worst:
        console.print("worst seeds by settled |ê| max: " + ", ".join(f"{r['seed']} ({r[key]:.3f} m)" for r in worst)
                      + "  (replay: groundstation --sitl --speed max --headless --seed N)")


# --------------------------------------------------------------------------- speed


@dataclass
class SpeedResult:
    teams: int
    agents: int
    steps: int
    walls_s: list[float] = field(default_factory=list)
    timeouts: int = 0
    failure: str | None = None

    @property
    def wall_s(self) -> float:
        return statistics.median(self.walls_s) if self.walls_s else math.nan

    @property
    def ticks_per_s(self) -> float:
        return self.steps / self.wall_s if self.walls_s and self.wall_s > 0 else math.nan


@dataclass
class StageProfile:
    """Where the time of one lockstep tick goes (:mod:`groundstation.profiling`), for one team count."""

    agents: int
    ticks: int
    wall_s: float
    stages: dict[str, tuple[int, int]] = field(default_factory=dict)
    """stage -> (nanoseconds, calls) over ``ticks`` ticks."""
    failure: str | None = None


PROFILE_WARMUP_TICKS = 5


def _speed_cfg(n: int, batch: bool) -> Config:
    cfg = multi_team_scenario(n, 2)
    return cfg.replace(zenoh=dataclasses.replace(cfg.zenoh, batch=True)) if batch else cfg


def profile_speed(teams: Sequence[int], steps: int, err: Console, batch: bool = False) -> list[StageProfile]:
    """One more lockstep run per team count with the stage counters on, from tick ``PROFILE_WARMUP_TICKS`` to
    the end of the run (the counters cost a few percent)."""
    from groundstation.profiling import PROFILE

    out: list[StageProfile] = []
    with _Progress(err, "profile", len(teams)) as prog:
        for n in teams:
            marks: dict[str, float] = {}

            def on_tick(k: int, last: int = steps - 1, marks: dict[str, float] = marks) -> None:
                if k == PROFILE_WARMUP_TICKS - 1:
                    marks["t0"] = time.perf_counter()
                    PROFILE.start()
                elif k == last and PROFILE.on:
                    marks["stages"] = PROFILE.stop()  # type: ignore[assignment]
                    marks["t1"] = time.perf_counter()

            try:
                _summary, failure = _lockstep_run(_speed_cfg(n, batch), steps, on_tick=on_tick)
            finally:
                PROFILE.on = False
            res = StageProfile(agents=2 * n, ticks=steps - PROFILE_WARMUP_TICKS, wall_s=math.nan, failure=failure)
            if failure is None and "t1" in marks:
                res.wall_s = marks["t1"] - marks["t0"]
                res.stages = marks["stages"]  # type: ignore[assignment]
            elif failure is None:
                res.failure = "the run ended before the profile did"
            out.append(res)
            prog.advance(f"{2 * n} agents")
    return out


def print_profile(results: Sequence[StageProfile], console: Console) -> None:
    """The table of :func:`profile_speed`: per stage, ms per tick, share of the tick, calls per tick, us per call."""
    from groundstation.profiling import STAGES

    for r in results:
        if r.failure:
            console.print(f"[red]profile failed[/]: {r.agents} agents: {escape(r.failure)}")
            continue
        tick_ms = 1000 * r.wall_s / r.ticks
        t = Table(title=escape(f"profile: one lockstep tick, {r.agents} agents, {tick_ms:.2f} ms/tick "
                               f"(mean of {r.ticks} ticks)"))
        for col in ("stage", "ms/tick", "% of tick", "calls/tick", "us/call"):
            t.add_column(escape(col), justify="left" if col == "stage" else "right")
        total = 0.0
        for stage in (*STAGES, *sorted(set(r.stages) - set(STAGES))):
            ns, calls = r.stages.get(stage, (0, 0))
            ms = ns / 1e6 / r.ticks
            total += ms
            t.add_row(stage, f"{ms:.3f}", f"{100 * ms / tick_ms:.1f}", f"{calls / r.ticks:.1f}",
                      f"{ns / 1e3 / calls:.1f}" if calls else "-")
        rest = tick_ms - total
        t.add_row("rest", f"{rest:.3f}", f"{100 * rest / tick_ms:.1f}", "", "")
        console.print(t)
    console.print(escape("stages (groundstation/profiling.py): publish = telemetry built and encoded (host, world); "
                         "transport = Zenoh put of every message (with the lock handover and the delivery to the "
                         "session's own subscribers); decode = classify + verify + parse + validate on arrival; "
                         "ingest = the service's telemetry handlers; estimate = estimator updates; control = the "
                         "rest of the service's step; command = the service's outputs encoded; apply = the host's "
                         "command handling and tick. rest = the world's physics, Zenoh's own threads and the waits "
                         "between threads (negative: stages on different threads overlapped)."))


def bench_speed(teams: Sequence[int], steps: int, reps: int, console: Console, err: Console,
                batch: bool = False) -> list[SpeedResult]:
    """Lockstep speed per team count (median of ``reps`` runs); ``batch``: with ``zenoh.batch`` on."""
    results: list[SpeedResult] = []
    with _Progress(err, "speed", len(teams) * reps) as prog:
        for n in teams:
            r = SpeedResult(teams=n, agents=2 * n, steps=steps)
            results.append(r)
            cfg = _speed_cfg(n, batch)
            for i in range(reps):
                summary, failure = _lockstep_run(cfg, steps)
                if failure:
                    r.failure = failure
                    for _ in range(i, reps):
                        prog.advance(f"{r.agents} agents: failed")
                    break
                r.walls_s.append(float(summary["wall_s"]))
                r.timeouts += int(summary.get("lockstep_timeouts", 0) or 0)
                prog.advance(f"{r.agents} agents, run {i + 1}: {steps / summary['wall_s']:.0f} ticks/s")
    _print_speed(results, reps, console, batch)
    return results


def speed_ok(results: Sequence[SpeedResult]) -> bool:
    """Every size was measured."""
    return all(r.failure is None for r in results)


def _print_speed(results: list[SpeedResult], reps: int, console: Console, batch: bool = False) -> None:
    t = Table(title=f"speed: lockstep, speed=max, headless, no plots, median of {reps} run(s)"
                    + (", zenoh.batch = true" if batch else ""))
    for col in ("agents", "teams", "ticks", "wall [s]", "ticks/s", "ms/tick", "300 ticks [s]",
                "runs [s]", "timeouts", "goal"):
        t.add_column(escape(col), justify="left" if col == "goal" else "right")
    for r in results:
        if r.failure:
            t.add_row(str(r.agents), str(r.teams), str(r.steps), "-", "-", "-", "-", "-", "-",
                      "[red]failed (see below)[/]")
            continue
        per300 = 300 / r.ticks_per_s
        goal = ""
        if r.agents == 2:
            goal = f"300 ticks < {SPEED_GOAL_S:g} s: {_yes(per300 < SPEED_GOAL_S)}"
        t.add_row(str(r.agents), str(r.teams), str(r.steps), _fmt(r.wall_s), f"{r.ticks_per_s:.1f}",
                  f"{1000 / r.ticks_per_s:.2f}", _fmt(per300, 2), " ".join(f"{w:.2f}" for w in r.walls_s),
                  str(r.timeouts), goal)
    console.print(t)
    console.print("wall: the tick loop (summary wall_s), without opening and closing the sessions.")
    for r in results:
        if r.failure:
            console.print(f"[red]failed[/]: {r.agents} agents: {escape(r.failure)}")


# --------------------------------------------------------------------------- wire

WIRE_SAMPLES: dict[str, dict[str, Any]] = {
    "odom": {"v": 1, "t": 3.0, "seq": 30, "x": 4.237, "y": 3.649, "z": 1.0, "yaw": -2.351, "vx": 4.261, "vy": -2.077,
             "vz": 0.0, "frame": "world", "tick": 30, "pos_sigma_m": 0.0, "pos_source": "simulation"},
    "range": {"v": 1, "t": 3.0, "seq": 30, "range_m": 2.029, "sigma_m": 0.0, "tick": 30},
    "vrange": {"v": 1, "t": 3.0, "seq": 30, "range_m": 3.514, "sigma_m": 0.0, "virtual": True, "tick": 30},
    "status": {"v": 1, "t": 3.0, "seq": 6, "armed": True, "flying": True, "battery_pct": 100.0, "mode": "in_air",
               "link_ok": True, "holding": False, "detail": "", "landed_state": "in_air", "authority": "ours",
               "preflight": ""},
    "cmd": {"v": 1, "t": 3.0, "seq": 30, "mode": "velocity", "vx": 5.0, "vy": -1.607, "vz": 0.0, "yaw": -0.705,
            "ttl_s": 0.25, "tick": 30},
    "estimate": {"v": 1, "t": 3.0, "seq": 30, "x": 5.615, "y": 2.701, "cov": [[1226.131, 33.861], [33.861, 0.992]],
                 "min_info_eig": 0.001, "health": "unexcited", "agents": ["a1", "a2"], "team": ["a1", "a2"],
                 "tick": 30, "estimator": "paper"},
    "clock": {"v": 1, "t": 3.0, "seq": 30, "tick": 30, "dt_s": 0.1, "agents": [f"a{i}" for i in range(1, 65)],
              "ranges": {f"a{i}": [f"t{(i + 1) // 2}"] for i in range(1, 65)}},
    "tick_done": {"v": 1, "t": 3.0, "seq": 30, "tick": 30, "agents": [f"a{i}" for i in range(1, 65)]},
    "truth": {"v": 1, "t": 3.0, "seq": 30, "tick": 30,
              "targets": {f"t{i}": {"x": 2.595 + i, "y": 2.622} for i in range(1, 33)},
              "agents": {f"a{i}": {"x": 3.729 + i, "y": 4.305, "z": 1.0} for i in range(1, 65)}, "jumped": []},
    "target_truth": {"v": 1, "t": 3.0, "seq": 30, "tick": 30, "x": 2.595, "y": 2.622, "jumped": False,
                     "virtual": True, "last_jump_tick": 24},
    "event": {"v": 1, "t": 12.5, "seq": 3, "level": "info", "source": "service",
              "text": "agent 'ext1' joined the team of target 'target'", "code": "agent_joined", "agent": "ext1",
              "target": "target"},
    "control": {"v": 1, "t": 9.9, "seq": 1, "id": "3b53e3ad", "action": "hold", "agents": ["a1"], "reason": "wind"},
    "control_ack": {"v": 1, "t": 9.93, "seq": 0, "id": "3b53e3ad", "action": "hold", "source": "drivers", "ok": True,
                    "agents": ["a1"], "detail": "hold: a1"},
}
WIRE_SAMPLES["telemetry_batch"] = {"v": 1, "t": 3.0, "seq": 30, "items": [
    item for i in range(1, 65) for item in (
        {"key": f"agent/a{i}/odom", "msg": {**WIRE_SAMPLES["odom"], "x": 4.237 + i}},
        {"key": f"agent/a{i}/range/t{(i + 1) // 2}", "msg": WIRE_SAMPLES["range"]})]}
WIRE_SAMPLES["cmd_batch"] = {"v": 1, "t": 3.0, "seq": 30, "items": [
    {"key": f"agent/a{i}/cmd", "msg": {**WIRE_SAMPLES["cmd"], "vx": 5.0 - 0.1 * i}} for i in range(1, 65)]}
"""One typical message per kind (clock, tick_done and truth as at 64 agents in 32 teams; the batches: 64 agents'
odometry and ranges, 64 commands)."""


@dataclass
class WireResult:
    kind: str
    size_b: int
    encode_us: float
    decode_us: float


def _per_call_us(fn: Any, budget_s: float) -> float:
    """Best of 5 rounds of ``fn()`` [us per call], each round about ``budget_s / 5``."""
    n = 1
    while True:  # calibrate: a round of n calls takes at least 10 ms
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        dt = time.perf_counter() - t0
        if dt >= 0.01:
            break
        n *= 4
    n = max(1, int(n * (budget_s / 5) / dt))
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def bench_wire(console: Console, quick: bool = False) -> list[WireResult]:
    """Encode (``protocol.encode``: validate + serialize) and decode (``protocol.decode``: parse + validate) of
    one message per kind (:data:`WIRE_SAMPLES`), in this process, no bus: the cost per message of the contract."""
    from groundstation.wire import protocol

    budget = 0.05 if quick else 0.5
    out: list[WireResult] = []
    for kind, msg in WIRE_SAMPLES.items():
        data = protocol.encode(kind, msg)
        out.append(WireResult(kind, len(data), _per_call_us(lambda k=kind, m=msg: protocol.encode(k, m), budget),
                              _per_call_us(lambda k=kind, d=data: protocol.decode(k, d), budget)))
    t = Table(title="wire: per message, one process, no bus (best of 5 rounds)")
    for col in ("kind", "bytes", "encode [us]", "decode [us]", "both [us]"):
        t.add_column(escape(col), justify="left" if col == "kind" else "right")
    for r in out:
        t.add_row(r.kind, str(r.size_b), f"{r.encode_us:.2f}", f"{r.decode_us:.2f}", f"{r.encode_us + r.decode_us:.2f}")
    console.print(t)
    console.print("encode: protocol.encode (validate, then JSON); decode: protocol.decode (JSON, then validate); "
                  "clock, tick_done and truth as at 64 agents; telemetry_batch: 64 odom + 64 range, cmd_batch: 64 "
                  "cmd (each item validated as alone).")
    return out


# --------------------------------------------------------------------------- latency


class _LatencyProbe:
    """Publication instants per tick (world side), first command arrival per (agent, tick) and odometry arrival
    per tick at the service's session.

    The arrivals are stamped by raw Zenoh subscribers (:meth:`listen_commands`, :meth:`listen_odometry`) that
    only keep the instant and the sample's bytes; :meth:`resolve` decodes them after the run. A probe that
    decoded as samples came (as it did before) did the receiver's decoding a second time, on the same GIL as
    the receiver, while it was being measured: at 64 agents it added the decoding of every batch to the
    service's tick (the odometry probe) and to the driver host's (the command probe)."""

    def __init__(self) -> None:
        self.published: dict[int, float] = {}
        self.publish_span_s: dict[int, float] = {}
        self.arrived: dict[tuple[str, int], float] = {}
        self.other_cmds = 0
        self.odom_in: dict[int, list[float]] = {}  # tick -> arrival instants of its odometry at the service session
        self._raw_cmds: list[tuple[float, str, bytes]] = []
        self._raw_odom: list[tuple[float, str, bytes]] = []
        self._subs: list[Any] = []

    def on_published(self, tick: int, t: float) -> None:
        self.publish_span_s.setdefault(tick, time.perf_counter() - t)
        self.published.setdefault(tick, t)

    def listen_commands(self, bus: Any) -> None:
        """Stamp every command (single or batched) arriving on ``bus``'s session."""
        keys = bus.keys
        for expr in (f"{keys.prefix}/agent/*/cmd", keys.all_batch_cmd()):
            self._subs.append(bus.session.declare_subscriber(expr, self._keep(self._raw_cmds)))

    def listen_odometry(self, bus: Any) -> None:
        """Stamp every odometry (single or in a telemetry batch) arriving on ``bus``'s session."""
        keys = bus.keys
        for expr in (f"{keys.prefix}/agent/*/odom", keys.all_batch_telemetry()):
            self._subs.append(bus.session.declare_subscriber(expr, self._keep(self._raw_odom)))

    @staticmethod
    def _keep(into: list[tuple[float, str, bytes]]) -> Any:
        def on_sample(sample: Any) -> None:
            into.append((time.perf_counter(), str(sample.key_expr), sample.payload.to_bytes()))
        return on_sample

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subs.clear()

    def resolve(self, keys: Any) -> None:
        """Decode what the raw subscribers kept (after the run) into :attr:`arrived` and :attr:`odom_in`."""
        self.close()
        for t, _key, kind, ids, msg in self._messages(keys, self._raw_cmds):
            tick = msg.get("tick")
            if kind != "cmd" or tick is None:
                self.other_cmds += 1
                continue
            self.arrived.setdefault((ids["agent"], int(tick)), t)
        for t, _key, kind, _ids, msg in self._messages(keys, self._raw_odom):
            tick = msg.get("tick")
            if kind == "odom" and tick is not None:
                self.odom_in.setdefault(int(tick), []).append(t)
        self._raw_cmds.clear()
        self._raw_odom.clear()

    @staticmethod
    def _messages(keys: Any, raw: list[tuple[float, str, bytes]]) -> Any:
        from groundstation.wire.protocol import BATCH_KINDS, ProtocolError, classify_kind_cached, decode, decode_batch

        for t, key, payload in raw:
            try:
                kind, ids = classify_kind_cached(keys, key)
                if kind in BATCH_KINDS:
                    for e in decode_batch(kind, payload)[1]:
                        if e.error is None:
                            yield t, e.key, e.kind, e.ids, e.msg
                else:
                    yield t, key, kind, ids, decode(kind, payload)
            except ProtocolError:
                continue


@dataclass
class LatencyResult:
    case: LatencyCase
    ticks: int
    failure: str | None = None
    latencies_ms: list[float] = field(default_factory=list)
    expected: int = 0
    publish_span_ms: list[float] = field(default_factory=list)
    obs_in_ms: list[float] = field(default_factory=list)
    service_steps: int = 0
    step_ms: list[float] = field(default_factory=list)
    """The service's steps' durations [ms] (wall clock, in the service's process)."""
    service_cpu_s: float | None = None
    """CPU time of the service's process over the run (all its threads: Zenoh's, the decoding, the steps) [s]."""

    def q(self, pct: float) -> float:
        return _q(self.latencies_ms, pct)


def _latency_run(cfg: Config, steps: int) -> tuple[_LatencyProbe, int, str | None]:
    """One real-time run on the launcher's stack (two sessions, two threads); (probe, service steps, failure)."""
    from groundstation.app.launcher import Stack
    from groundstation.app.run import with_loopback_port

    stack = Stack(with_loopback_port(cfg), speed=1.0, record=False)
    keys = stack.keys
    probe = _LatencyProbe()
    failure: list[str] = []
    try:
        stack.open(takeoff=True)
        assert stack.svc_bus is not None and stack.drv_bus is not None and stack.runner is not None
        probe.listen_odometry(stack.svc_bus)
        probe.listen_commands(stack.drv_bus)
        stack.runner.on_published = probe.on_published
        svc_thread = stack.start_service()
        sim_thread = stack.start_world(steps, 1.0)
        sim_thread.join(steps * cfg.dt_s + 30.0)
        if sim_thread.is_alive():
            failure.append("the world did not finish in time")
        elif not svc_thread.is_alive():
            failure.append("the service stopped during the run")
        failure.extend(f"{type(e).__name__}: {e}" for e in stack.errors)
    except RuntimeError as exc:
        failure.append(str(exc))
    finally:
        probe.close()
        stack.close("benchmark ended")
    probe.resolve(keys)
    return probe, stack.service.ticks_done if stack.service is not None else 0, failure[0] if failure else None


def _world_process(cfg: Config, steps: int, conn: Any) -> None:
    """Child process of :func:`_latency_run_split`: the SITL world and the driver-side probe."""
    from groundstation.app.launcher import Stack

    probe = _LatencyProbe()
    failure = None
    stack = Stack(cfg, speed=1.0, record=False, role="drivers")
    try:
        stack.open(takeoff=True)
        assert stack.drv_bus is not None and stack.runner is not None
        probe.listen_commands(stack.drv_bus)
        stack.runner.on_published = probe.on_published
        conn.send("started")
        conn.recv()  # the service has seen the agents
        stack.start_world(steps, 1.0).join()
        if stack.errors:
            failure = f"{type(stack.errors[0]).__name__}: {stack.errors[0]}"
    except Exception as exc:  # noqa: BLE001 - reported as the case's failure
        failure = f"{type(exc).__name__}: {exc}"
    finally:
        probe.close()
        stack.close("benchmark ended")
    probe.resolve(stack.keys)
    conn.send((probe.published, probe.publish_span_s, probe.arrived, failure))
    conn.close()


def _latency_run_split(cfg: Config, steps: int, probe_obs: bool = True,
                       timing: dict[str, Any] | None = None) -> tuple[_LatencyProbe, int, str | None]:
    """As :func:`_latency_run`, but the world runs in its own process (spawned), as drivers would
    in a deployment: no GIL shared between the world and the service. ``time.perf_counter`` is
    CLOCK_MONOTONIC on Linux, so the two processes' instants compare."""
    import multiprocessing as mp

    from groundstation.app.launcher import Stack
    from groundstation.app.run import with_loopback_port

    cfg = with_loopback_port(cfg)
    probe = _LatencyProbe()
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    failure: str | None = None
    stack = Stack(cfg, speed=1.0, record=False, role="service").open()
    service, svc_bus, keys = stack.service, stack.svc_bus, stack.keys
    assert service is not None and svc_bus is not None
    step_ms: list[float] = []
    step = service.step

    def timed_step(*args: Any, **kw: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return step(*args, **kw)
        finally:
            step_ms.append(1000.0 * (time.perf_counter() - t0))

    service.step = timed_step  # type: ignore[method-assign]
    cpu0 = time.process_time()
    try:
        if probe_obs:
            probe.listen_odometry(svc_bus)
        proc = ctx.Process(target=_world_process, args=(cfg, steps, child), daemon=True)
        proc.start()
        try:
            if not parent.poll(30.0):
                failure = "the world process did not start"
            else:
                msg = parent.recv()
                if msg == "started":
                    deadline = time.monotonic() + 10.0
                    while time.monotonic() < deadline and not all(tr.alive for tr in service.agents.values()):
                        time.sleep(0.005)
                    stack.start_service()
                    cpu0 = time.process_time()
                    parent.send("go")
                    if parent.poll(steps * cfg.dt_s + 60.0):
                        msg = parent.recv()
                    if timing is not None:
                        timing["cpu_s"] = time.process_time() - cpu0
                if isinstance(msg, tuple):
                    probe.published, probe.publish_span_s, probe.arrived, failure = msg
                elif failure is None:
                    failure = "the world process did not report"
        finally:
            proc.join(10.0)
            if proc.is_alive():
                proc.kill()
    finally:
        probe.close()
        stack.close("benchmark ended")
    probe.resolve(keys)
    if timing is not None:
        timing["step_ms"] = step_ms
    return probe, service.ticks_done, failure


def _latency_case(case: LatencyCase, duration_s: float, batch: bool = False) -> LatencyResult:
    cfg = multi_team_scenario(case.teams, 2) if case.teams > 1 else paper_scenario()
    if batch or case.batch:
        cfg = cfg.replace(zenoh=dataclasses.replace(cfg.zenoh, batch=True))
    steps = max(LATENCY_WARMUP_TICKS + 10, round(duration_s / case.dt_s))
    cfg = cfg.replace(dt_s=case.dt_s, service=dataclasses.replace(cfg.service, mode="realtime", rate_hz=case.rate_hz),
                      sim=dataclasses.replace(cfg.sim, steps=steps))
    res = LatencyResult(case=case, ticks=steps)
    timing: dict[str, Any] = {}
    probe, svc_steps, failure = (_latency_run_split(cfg, steps, case.probe_obs, timing) if case.split
                                 else _latency_run(cfg, steps))
    res.failure = failure
    res.service_steps = svc_steps
    res.step_ms = list(timing.get("step_ms", []))[LATENCY_WARMUP_TICKS:]
    res.service_cpu_s = timing.get("cpu_s")
    agents = [a.id for a in cfg.agents]
    ticks = [k for k in probe.published if k >= LATENCY_WARMUP_TICKS and k < steps]  # tick `steps` is never answered
    res.expected = len(ticks) * len(agents)
    for k in ticks:
        t0 = probe.published[k]
        res.publish_span_ms.append(1000 * probe.publish_span_s[k])
        got = probe.odom_in.get(k, [])
        if len(got) == len(agents):
            res.obs_in_ms.append(1000 * (max(got) - t0))
        for a in agents:
            t1 = probe.arrived.get((a, k))
            if t1 is not None:
                res.latencies_ms.append(1000 * (t1 - t0))
    if not res.latencies_ms and not res.failure:
        res.failure = "no command carried the tick of a published observation"
    return res


def _run_latency_cases(name: str, cases: Sequence[LatencyCase], duration_s: float, err: Console,
                       batch: bool) -> list[LatencyResult]:
    """Each case through :func:`_latency_case`, with a progress line per case."""
    results = []
    with _Progress(err, name, len(cases)) as prog:
        for case in cases:
            r = _latency_case(case, duration_s, batch)
            results.append(r)
            prog.advance(f"{case.agents} agents at {case.rate_hz:g} Hz: p99 {_fmt(r.q(99), 2)} ms")
    return results


def bench_latency(cases: Sequence[LatencyCase], duration_s: float, console: Console,
                  err: Console, batch: bool = False) -> list[LatencyResult]:
    results = _run_latency_cases("latency", cases, duration_s, err, batch)
    _print_latency(results, duration_s, console)
    return results


def _print_latency(results: list[LatencyResult], duration_s: float, console: Console) -> None:
    t = Table(title=escape(f"latency: real time, speed 1, ~{duration_s:g} s per case; tick-k odometry published -> "
                           "tick-k command received [ms]"))
    for col in ("agents", "rate", "world", "samples", "answered", "p50", "p90", "p99", "max", "publish p50",
                "obs in p50", "goal"):
        t.add_column(escape(col), justify="left" if col in ("world", "goal") else "right")
    for r in results:
        c = r.case
        goal = f"p99 < {c.goal_p99_ms:g} ms: {_yes(r.q(99) < c.goal_p99_ms)}" if r.latencies_ms else "n/a"
        if r.failure:
            goal = "[red]failed (see below)[/]" + ("" if not r.latencies_ms else f"; {goal}")
        answered = f"{100 * len(r.latencies_ms) / r.expected:.1f} %" if r.expected else "-"
        t.add_row(str(c.agents), f"{c.rate_hz:g} Hz", "own process" if c.split else "same process",
                  str(len(r.latencies_ms)), answered,
                  _fmt(r.q(50), 2), _fmt(r.q(90), 2), _fmt(r.q(99), 2),
                  _fmt(max(r.latencies_ms) if r.latencies_ms else None, 2), _fmt(_q(r.publish_span_ms, 50), 2),
                  _fmt(_q(r.obs_in_ms, 50), 2), goal)
    console.print(t)
    console.print(f"samples: one per agent per tick (the first command stamped with that tick), ticks < "
                  f"{LATENCY_WARMUP_TICKS} left out as warm-up; answered: share of (agent, tick) pairs that got one; "
                  "publish p50: time the world takes to publish one tick's telemetry, truth and clock; obs in p50: "
                  "until the tick's last odometry reached the service's session (the service steps then).")
    for r in results:
        if r.failure:
            console.print(f"[red]failed[/]: {r.case.agents} agents at {r.case.rate_hz:g} Hz: {escape(r.failure)}")


def bench_scale(cases: Sequence[LatencyCase], duration_s: float, console: Console, err: Console
                ) -> list[LatencyResult]:
    """Real time at ``rate_hz``, the SITL world in its own process, ``zenoh.batch`` on: answered share, latency
    and the service's cost per tick for each size (issue 10's goal table)."""
    results = _run_latency_cases("scale", cases, duration_s, err, False)  # the cases batch themselves
    _print_scale(results, duration_s, console)
    return results


def _print_scale(results: list[LatencyResult], duration_s: float, console: Console) -> None:
    t = Table(title=escape(f"scale: real time, ~{duration_s:g} s per case, the world in its own process, "
                           "zenoh.batch; tick-k odometry published -> tick-k command received [ms]"))
    for col in ("agents", "rate", "samples", "answered", "p50", "p99", "max", "step p50", "step p99",
                "service CPU ms/tick", "CPU us/agent/tick", "goal"):
        t.add_column(escape(col), justify="left" if col == "goal" else "right")
    for r in results:
        c = r.case
        answered = len(r.latencies_ms) / r.expected if r.expected else 0.0
        ok = bool(r.latencies_ms) and answered >= 0.999 and r.q(99) < c.goal_p99_ms
        goal = f"all answered, p99 < {c.goal_p99_ms:g} ms: {_yes(ok)}"
        if r.failure:
            goal = "[red]failed (see below)[/]; " + goal
        cpu_tick = (1000.0 * r.service_cpu_s / r.service_steps if r.service_cpu_s is not None and r.service_steps
                    else None)
        t.add_row(str(c.agents), f"{c.rate_hz:g} Hz", str(len(r.latencies_ms)),
                  f"{100 * answered:.1f} %" if r.expected else "-", _fmt(r.q(50), 2), _fmt(r.q(99), 2),
                  _fmt(max(r.latencies_ms) if r.latencies_ms else None, 2), _fmt(_q(r.step_ms, 50), 2),
                  _fmt(_q(r.step_ms, 99), 2), _fmt(cpu_tick, 2),
                  _fmt(1000.0 * cpu_tick / c.agents if cpu_tick is not None else None, 1), goal)
    console.print(t)
    console.print(f"samples: one per agent per tick, ticks < {LATENCY_WARMUP_TICKS} left out as warm-up; step: the "
                  "service's step (estimators, controller, messages built and published); service CPU: the service "
                  "process's CPU time (Zenoh's threads, decoding, steps) over the run per service step. The "
                  "machine's other load shows in every figure: read it with the load average below.")
    for r in results:
        if r.failure:
            console.print(f"[red]failed[/]: {r.case.agents} agents at {r.case.rate_hz:g} Hz: {escape(r.failure)}")


# --------------------------------------------------------------------------- main


def print_machine(console: Console) -> dict[str, str]:
    info = machine_info()
    t = Table(title="machine", show_header=False)
    t.add_column("what")
    t.add_column("value")
    for k, v in info.items():
        t.add_row(k, v)
    console.print(t)
    return info


def run(which: Sequence[str], seeds: int = 50, quick: bool = False, speed_teams: Sequence[int] | None = None,
        console: Console | None = None, profile: bool = False, batch: bool = False,
        scale_agents: Sequence[int] | None = None, scale_rate_hz: float = SCALE_RATE_HZ) -> dict[str, Any]:
    """Run the named benchmarks and print their tables; returns the results (``ok``: all were measured)."""
    console = console or Console()
    if not console.is_terminal:
        console.width = max(console.width, 150)
    err = Console(stderr=True)
    chosen = {"accuracy", "speed", "latency"} if "all" in which else set(which)
    out: dict[str, Any] = {"machine": print_machine(console), "ok": True}
    n_seeds = max(1, min(seeds, 5) if quick else seeds)
    speed_steps, reps, lat_s = (60, 1, 2.0) if quick else (SPEED_STEPS, SPEED_REPS, LATENCY_S)
    flags = (f" --seeds {seeds}" if seeds != 50 else "") + (" --quick" if quick else "")
    flags += (" --profile" if profile else "") + (" --batch" if batch else "")
    if "scale" in chosen:
        flags += (f" --agents {','.join(str(a) for a in scale_agents)}" if scale_agents else "")
        flags += (f" --rate {scale_rate_hz:g}" if scale_rate_hz != SCALE_RATE_HZ else "")
    console.print(escape(f"command: groundstation bench {' '.join(which)}{flags}"))
    console.print("settings: " + "; ".join(
        ([f"accuracy {n_seeds} seeds x {ACCURACY_STEPS} ticks"] if "accuracy" in chosen else [])
        + ([f"speed {speed_steps} ticks x {reps} run(s)"] if "speed" in chosen else [])
        + ([f"latency ~{lat_s:g} s per case"] if "latency" in chosen else [])
        + ([f"scale ~{lat_s:g} s per case"] if "scale" in chosen else [])))
    t0 = time.monotonic()
    if "wire" in chosen:
        out["wire"] = bench_wire(console, quick)
    if "accuracy" in chosen:
        for est in ("paper", "window"):  # the paper's TPE (its own figures) and the default estimator
            acc = bench_accuracy(n_seeds, console, err, estimator=est)
            out[f"accuracy_{est}"] = acc
            out["ok"] &= len(acc.failed) == 0
    if "speed" in chosen:
        sp = bench_speed(tuple(speed_teams or SPEED_TEAMS), speed_steps, reps, console, err, batch)
        out["speed"] = sp
        out["ok"] &= speed_ok(sp)
        if profile:
            prof = profile_speed(tuple(speed_teams or SPEED_TEAMS), speed_steps, err, batch)
            print_profile(prof, console)
            out["profile"] = prof
            out["ok"] &= all(r.failure is None for r in prof)
    if "latency" in chosen:
        lat = bench_latency(LATENCY_CASES, lat_s, console, err, batch)
        out["latency"] = lat
        out["ok"] &= all(r.failure is None for r in lat)
    if "scale" in chosen:
        sc = bench_scale(scale_cases(scale_agents, scale_rate_hz), lat_s, console, err)
        out["scale"] = sc
        out["ok"] &= all(r.failure is None for r in sc)
    try:
        load = "{:.2f} / {:.2f} / {:.2f}".format(*os.getloadavg())
    except OSError:
        load = "n/a"
    console.print(f"benchmarks took {time.monotonic() - t0:.0f} s; load average (1/5/15 min) at the end: {load}")
    return out


def main(args: argparse.Namespace) -> int:
    """``groundstation bench [all|accuracy|speed|latency] [--seeds N] [--quick]``; 0 when every figure was measured.

    ``args.speed_teams`` (optional, not on the command line): team counts for the speed benchmark.
    """
    which = getattr(args, "which", None) or ["all"]
    which = [which] if isinstance(which, str) else list(which)  # argparse gives a str for a str default
    seeds = int(getattr(args, "seeds", 50) or 50)
    if seeds < 1:
        print("groundstation bench: --seeds must be >= 1", file=sys.stderr)
        return 2
    try:
        result = run(which, seeds=seeds, quick=bool(getattr(args, "quick", False)),
                     speed_teams=getattr(args, "speed_teams", None), profile=bool(getattr(args, "profile", False)),
                     batch=bool(getattr(args, "batch", False)), scale_agents=getattr(args, "scale_agents", None),
                     scale_rate_hz=float(getattr(args, "scale_rate", None) or SCALE_RATE_HZ))
    except KeyboardInterrupt:
        print("groundstation bench: interrupted", file=sys.stderr)
        return 130
    return 0 if result["ok"] else 1



def _cli(argv: Sequence[str] | None = None) -> int:
    """``python -m groundstation.app.bench [wire|speed|accuracy|latency|all ...] [--quick] [--seeds N]``."""
    p = argparse.ArgumentParser(prog="python -m groundstation.app.bench",
                                description="The benchmarks of `groundstation bench`, and `wire` (per-message "
                                            "encode/decode cost of the bus contract).")
    p.add_argument("which", nargs="*", default=["all"],
                   choices=["all", "accuracy", "speed", "latency", "wire", "scale"], metavar="WHICH",
                   help="any of: all (accuracy, speed, latency), accuracy, speed, latency, wire, scale")
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--quick", action="store_true", help="fewer seeds and shorter runs (smoke test)")
    p.add_argument("--profile", action="store_true",
                   help="speed: one more run per size with the stage counters on, and the table of where a tick's "
                        "time goes (publish, decode, ingest, estimate, control, command, apply, rest)")
    p.add_argument("--batch", action="store_true",
                   help="speed, latency: with zenoh.batch = true (a telemetry and a command batch per host per tick)")
    p.add_argument("--teams", type=lambda v: tuple(int(x) for x in v.split(",")), default=None, dest="speed_teams",
                   help="speed: team counts, comma-separated (default 1,4,32: 2, 8 and 64 agents)")
    add_scale_flags(p)
    return main(p.parse_args(argv))


def add_scale_flags(p: argparse.ArgumentParser) -> None:
    """``--agents`` and ``--rate`` of ``groundstation bench scale``."""
    p.add_argument("--agents", type=lambda v: tuple(int(x) for x in v.split(",")), default=None, dest="scale_agents",
                   metavar="N,N,...", help="scale: agent counts, comma-separated, in two-agent teams (default "
                                           "2,64,256,1000)")
    p.add_argument("--rate", type=float, default=None, dest="scale_rate", metavar="HZ",
                   help=f"scale: the tick and service rate [Hz] (default {SCALE_RATE_HZ:g})")


if __name__ == "__main__":
    sys.exit(_cli())
