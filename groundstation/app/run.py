"""Run orchestration: the dry run (`groundstation --sitl`) and the standalone service and world.

``run_sitl`` starts, in one process but in separate Zenoh sessions that talk
only over loopback TCP, the service (with the recorder on its session) and the
SITL world; drives the live view; and writes the run folder. Every way out
(end of run, Ctrl-C, an exception) stops the world, whose driver host holds and
lands the vehicles while the world steps on until they are down, and then the
service, which commands hold and land. An emergency exit (a second Ctrl-C) writes
``summary.json`` from :attr:`Stack.on_emergency` once the motors are cut.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from groundstation.app.launcher import EMERGENCY, Stack, peer_settings, service_settings  # noqa: F401 - re-exported
from groundstation.app.recorder import Recorder
from groundstation.bus import Bus, BusStats, free_loopback_port
from groundstation.config import Config
from groundstation.core.metrics import target_summary, worst_of
from groundstation.drivers.sitl_runner import SimRunner
from groundstation.service.service import Service

log = logging.getLogger("groundstation.app.run")


@dataclass(frozen=True)
class RunOptions:
    """What the dry run does. ``speed``: factor of real time, ``inf`` for as fast as possible."""

    steps: int
    speed: float = 1.0
    out_dir: Path | None = None
    summary_json: Path | None = None
    headless: bool = False
    plots: bool = True
    on_tick: Callable[[int], None] | None = None


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def resolve_dry_run_endpoint(cfg: Config) -> Config:
    """For the dry run: if the configured loopback port is taken, use a free one (and say so)."""
    z = cfg.zenoh
    if len(z.listen) == 1 and z.listen[0].startswith("tcp/127.0.0.1:"):
        port = int(z.listen[0].rsplit(":", 1)[1])
        if not _port_free("127.0.0.1", port):
            new = f"tcp/127.0.0.1:{free_loopback_port()}"
            log.warning("%s is in use (another run?); the dry run listens on %s instead", z.listen[0], new)
            return cfg.replace(zenoh=dataclasses.replace(z, listen=(new,)))
    return cfg


def _sum_stats(*stats: BusStats) -> dict[str, int]:
    return {k: sum(getattr(s, k) for s in stats) for k in ("published", "received", "rejected")}


def build_summary(cfg: Config, recorder: Recorder, steps: int, wall_s: float, stats: dict[str, int],
                  extra: dict[str, Any] | None = None, window: tuple[int, int] | None = None) -> dict[str, Any]:
    """The ``summary.json`` dict (field names fixed by the spine issue).

    window: score only ticks ``k0 <= k < k1`` (a flight's encircle phase, without take-off and landing), settled
        as a dry run's are but counted from ``k0``: a tick is settled from ``k0 + SETTLE_MIN_TICK`` on (the
        encirclement's own start-up, as a dry run's first ticks are), away from jumps as always.
    """
    tables = recorder.target_table()
    per_target = {}
    for t in cfg.targets:
        tab = tables.get(t.id)
        if tab is None:
            continue
        ticks = tab["tick"].astype(int)
        jumps = recorder.jumps.get(t.id, [])
        if window is not None:
            keep = (ticks >= window[0]) & (ticks < window[1])
            tab = {c: v[keep] for c, v in tab.items()}
            ticks = ticks[keep]
            jumps = [j for j in jumps if window[0] <= j < window[1]]
        if window is not None:  # the encirclement's start is its tick 0 (see the docstring)
            block = target_summary(ticks - window[0], tab["est_err_m"], tab["as_err_m"], [j - window[0] for j in jumps])
            block["jumps"] = [int(j) for j in jumps]
        else:
            block = target_summary(ticks, tab["est_err_m"], tab["as_err_m"], jumps)
        per_target[t.id] = block
    worst = worst_of(per_target) if per_target else {
        "jumps": [], "estimation_error_m": {}, "as_error_m": {}, "recovery_ticks": []}
    sim_s = steps * cfg.dt_s
    summary: dict[str, Any] = {
        "steps": steps,
        "dt_s": cfg.dt_s,
        "seed": cfg.sim.seed,
        "agents": [a.id for a in cfg.agents] + [a for tid in recorder.teams for a in recorder.teams[tid]
                                                if cfg.agent(a) is None],
        "targets": [t.id for t in cfg.targets],
        "jumps": worst["jumps"],
        "estimation_error_m": worst["estimation_error_m"],
        "as_error_m": worst["as_error_m"],
        "recovery_ticks": worst["recovery_ticks"],
        "wall_s": wall_s,
        "realtime_factor": sim_s / wall_s if wall_s > 0 else None,
        "bus": stats,
        "mode": cfg.service.mode,
        "estimator": cfg.estimator.kind,
        "lost_ticks": worst.get("lost_ticks", 0),
        "settled_ticks": worst.get("settled_ticks", 0),
    }
    if len(per_target) > 1:
        summary["per_target"] = per_target
    if extra:
        summary.update(extra)
    return summary


def default_run_dir() -> Path:
    return Path("runs") / time.strftime("sitl-%Y%m%d-%H%M%S")


class SummaryWriter:
    """Writes a run's ``summary.json`` once, whoever gets there first: the main thread's orderly end or an
    emergency exit's hook (which, if the summary is already out, only adds what the emergency changed)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.summary: dict[str, Any] | None = None
        self.opts: RunOptions | None = None

    def write(self, opts: RunOptions, summary: dict[str, Any]) -> None:
        """Write ``summary`` where ``opts`` says (call holding :attr:`lock`)."""
        self.summary, self.opts = summary, opts
        if opts.out_dir is not None:
            _write_json(opts.out_dir / "summary.json", summary)
        if opts.summary_json is not None:
            _write_json(opts.summary_json, summary)

    def amend(self, more: dict[str, Any], timeout_s: float = 1.0) -> bool:
        """Add ``more`` to the summary already written and write it again; False if there is none (yet)."""
        if not self.lock.acquire(timeout=timeout_s):
            return False
        try:
            if self.summary is None or self.opts is None:
                return False
            self.summary.update(more)
            self.write(self.opts, self.summary)
            return True
        finally:
            self.lock.release()


def emergency_extra(stack: Stack) -> dict[str, Any]:
    """What an emergency exit adds to ``summary.json``: each vehicle's state after the motors were cut."""
    out: dict[str, Any] = {"emergency_stop": True, "end_reason": f"emergency stop ({stack.emergency_reason})"}
    if stack.fleet is not None:
        out["final_state"] = stack.fleet.host.final_states()
    if stack.runner is not None:
        out["landing"] = stack.runner.world.landing_report()
    if stack.recorder is not None:
        out["failsafe_events"] = list(stack.recorder.failsafe_events)
    return out


def run_sitl(cfg: Config, opts: RunOptions, console: Any = None) -> dict[str, Any]:
    """The dry run: service + recorder + SITL world over loopback Zenoh. Returns the summary."""
    lockstep = cfg.service.mode == "lockstep"
    if not lockstep and not math.isfinite(opts.speed):
        raise ValueError("--speed max needs lockstep (service.mode = 'lockstep'); real time needs a number")
    stack = Stack(cfg, speed=opts.speed, sitl_only=True)  # a dry run contacts no vehicle
    t_wall0 = time.monotonic()
    wall_s = 0.0
    summary: dict[str, Any] = {}
    final_state: dict[str, str] = {}
    writer = SummaryWriter()

    def emergency_summary() -> None:  # a second Ctrl-C: the motors are cut; write what there is
        extra = emergency_extra(stack)
        if writer.amend(extra, 0.3):
            return
        runner = stack.runner
        if runner is None or stack.recorder is None or stack.svc_bus is None:
            return
        _finish(cfg, opts, stack.recorder, runner.ticks_run, time.monotonic() - t_wall0, stack.svc_bus,
                stack.drv_bus, runner, None, extra, writer=writer)

    stack.on_emergency.append(emergency_summary)
    try:
        stack.open(takeoff=True)
        runner, service, recorder = stack.runner, stack.service, stack.recorder
        assert runner is not None and service is not None and recorder is not None
        runner.on_tick = opts.on_tick
        runner.land_on_exit = False  # landed below, once the world loop is over
        sim_done = threading.Event()
        t_wall0 = time.monotonic()
        svc_thread = stack.start_service()
        stack.start_world(opts.steps, opts.speed, on_done=sim_done.set)

        def watchdog() -> None:  # a dead service must not leave the world waiting tick after tick
            while not sim_done.wait(0.2):
                if not svc_thread.is_alive():
                    log.error("the service stopped unexpectedly: ending the run (vehicles hold and land)")
                    runner.stop_event.set()
                    return

        threading.Thread(target=watchdog, name="watchdog", daemon=True).start()
        _drive_view(cfg, opts, recorder, service, stack.svc_bus, stack.drv_bus, sim_done, t_wall0, console,
                    host=stack.fleet.host if stack.fleet is not None else None)
        wall_s = time.monotonic() - t_wall0
        # let the last estimates (of the final tick the world published) reach the recorder
        last = runner.world.tick
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline and lockstep and any(
                recorder.latest_estimate_tick.get(t.id, -1) < last for t in cfg.targets if t.agents):
            time.sleep(0.005)
    except KeyboardInterrupt:
        log.warning("interrupted: stopping the world (vehicles hold and land) and the service")
        wall_s = time.monotonic() - t_wall0
    finally:
        try:
            runner = stack.runner
            if runner is not None:
                stack.stop_world()
                final_state = runner.land_silently("dry run ended")  # the world steps on until all are down
            stack.stop_service()
            if stack.service is not None:
                stack.service.shutdown("dry run ended")
            if runner is not None and stack.recorder is not None and stack.svc_bus is not None:
                more: dict[str, Any] = {"final_state": final_state}
                if EMERGENCY.is_set():
                    more.update(emergency_extra(stack))
                summary = _finish(cfg, opts, stack.recorder, runner.ticks_run, wall_s, stack.svc_bus,
                                  stack.drv_bus, runner, console, more, writer=writer)
        finally:
            stack.close("dry run ended")
    return summary


def _drive_view(cfg: Config, opts: RunOptions, recorder: Recorder, service: Service, svc_bus: Bus,
                sim_bus: Bus, sim_done: threading.Event, t_wall0: float, console: Any, host: Any = None) -> None:
    """Show the live view (or periodic status lines) until the world is done. With ``host`` (a
    DriverHost) and a terminal on stdin, the operator's keys act on its vehicles."""
    from groundstation.app import liveview
    from groundstation.app.keys import KeyReader, help_line, operator_actions

    def snap() -> Any:
        wall = time.monotonic() - t_wall0
        s = recorder.snapshot(opts.steps, cfg.service.mode, wall, None)
        rtf = s.t_s / wall if wall > 0 else None
        st = _sum_stats(svc_bus.stats, sim_bus.stats)
        events = s.events  # the recorder's: truth jumps and every event on <prefix>/event (the service's too)
        return dataclasses.replace(s, realtime_factor=rtf, published=st["published"], received=st["received"],
                                   rejected=st["rejected"], events=events)

    if opts.headless:
        next_line = time.monotonic() + 5.0
        while not sim_done.wait(0.05):
            if time.monotonic() >= next_line:
                print(liveview.format_status_line(snap()), file=sys.stderr, flush=True)
                next_line += 5.0
        return
    with liveview.LiveView(console) as view:
        keys = None
        if host is not None:
            actions = operator_actions(host)
            keys = KeyReader(actions, view.note)
            if keys.start():
                view.keys_help = help_line(actions) + " · Ctrl-C end (hold, land)"
        try:
            while not sim_done.wait(0.1):
                view.update(snap())
            view.update(snap())
        finally:
            if keys is not None:
                keys.stop()


def _finish(cfg: Config, opts: RunOptions, recorder: Recorder, steps: int, wall_s: float, svc_bus: Bus,
            sim_bus: Bus | None, runner: SimRunner | None, console: Any,
            more: dict[str, Any] | None = None, window: tuple[int, int] | None = None,
            writer: SummaryWriter | None = None) -> dict[str, Any]:
    """Write the run folder (CSV files, ``summary.json``, then the plots unless an emergency exit has begun) and
    return the summary. With ``writer``, only the first caller writes (the others get its summary)."""
    writer = writer or SummaryWriter()
    with writer.lock:
        if writer.summary is not None:
            return writer.summary
        stats = _sum_stats(svc_bus.stats, *([sim_bus.stats] if sim_bus else []))
        reasons = svc_bus.stats.rejected_by_reason + (sim_bus.stats.rejected_by_reason if sim_bus else Counter())
        extra: dict[str, Any] = {"lockstep_timeouts": runner.timeouts if runner is not None else 0,
                                 "rejected_by_reason": dict(reasons), **(more or {})}
        if runner is not None:
            extra.setdefault("landing", runner.world.landing_report())
        extra.setdefault("failsafe_events", list(recorder.failsafe_events))
        summary = build_summary(cfg, recorder, steps, wall_s, stats, extra, window)
        outputs: dict[str, str] = {}
        if opts.out_dir is not None:
            try:
                ticks, agents = recorder.write(opts.out_dir)
                outputs.update(ticks_csv=str(ticks), agents_csv=str(agents))
            except Exception:
                log.exception("writing the run folder %s failed", opts.out_dir)
            summary["outputs"] = outputs
        writer.write(opts, summary)
    if opts.out_dir is not None and opts.plots and not EMERGENCY.is_set():
        try:
            from groundstation.app.plots import write_plots

            pngs = {p.stem + "_png": str(p) for p in write_plots(opts.out_dir)}
        except Exception:
            log.exception("writing the plots into %s failed", opts.out_dir)
            pngs = {}
        if pngs and not EMERGENCY.is_set():
            with writer.lock:
                outputs.update(pngs)
                writer.write(opts, summary)
    return summary


def _write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` to ``path`` at once (a temporary file renamed): a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False, default=float) + "\n")
    os.replace(tmp, path)


def with_loopback_port(cfg: Config, port: int | None = None) -> Config:
    """``cfg`` with the service listening on ``tcp/127.0.0.1:<port>`` (a free port if None); tests use it."""
    ep = f"tcp/127.0.0.1:{port or free_loopback_port()}"
    return cfg.replace(zenoh=dataclasses.replace(cfg.zenoh, listen=(ep,), connect=()))
