"""``groundstation fly``: the service and the config's vehicle links, through every phase of a flight.

connect -> pre-flight -> take off -> encircle -> land, with a line per vehicle and phase.
Every vehicle lands on Ctrl-C, SIGTERM, a failed phase (``flight.on_failure = "abort"``;
with ``"continue"`` the run goes on without that vehicle) or the end of the duration, and
the run folder is written as for the dry run; ``summary.json`` adds ``final_state``
(agent -> ``landed``, ``holding`` or ``flying``, as each vehicle reports it) and ``phases``.

With only ``sitl://`` links (the built-in default) the SITL world runs in real time and
the vehicles fly through exactly the code a hardware flight uses: the links' own threads
push telemetry, the host applies commands on arrival and runs its free-running loop.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from groundstation.app.launcher import EMERGENCY, Stack
from groundstation.app.run import RunOptions, SummaryWriter, _drive_view, _finish, emergency_extra
from groundstation.config import Config
from groundstation.drivers.base import DriverError
from groundstation.drivers.host import PhaseResult

log = logging.getLogger("groundstation.fly")


@dataclass(frozen=True)
class FlyOptions:
    """duration_s: how long to encircle [s] (0: until Ctrl-C). The rest as :class:`RunOptions`."""

    duration_s: float
    out_dir: Path | None = None
    summary_json: Path | None = None
    headless: bool = False
    plots: bool = True


class PhaseError(RuntimeError):
    """A phase failed for some vehicle and ``flight.on_failure`` is ``abort``."""


def _say(console: Any, text: str) -> None:
    if console is not None:
        console.print(text, highlight=False)
    else:
        print(text, file=sys.stderr, flush=True)


def run_fly(cfg: Config, opts: FlyOptions, console: Any = None) -> tuple[dict[str, Any], int]:
    """Fly the config's vehicles; returns (summary, exit code: 0 ok, 1 a phase failed)."""
    cfg = cfg.replace(service=dataclasses.replace(cfg.service, mode="realtime"))
    fl = cfg.flight
    stack = Stack(cfg, speed=1.0)
    phases: list[dict[str, Any]] = []
    flying: set[str] = set()
    code = 0
    t_wall0 = time.monotonic()
    encircle_s = 0.0
    summary: dict[str, Any] = {}
    final_state: dict[str, str] = {}
    lock = threading.Lock()
    window: tuple[int, int] | None = None
    writer = SummaryWriter()
    reason = "not started"

    def summary_now(more: dict[str, Any]) -> dict[str, Any]:
        assert stack.recorder is not None and stack.svc_bus is not None
        ticks = stack.runner.world.tick if stack.runner is not None else (
            stack.service.ticks_done if stack.service else 0)
        ropts = RunOptions(steps=ticks, out_dir=opts.out_dir, summary_json=opts.summary_json,
                           headless=True, plots=opts.plots)
        with lock:
            done_phases = list(phases)
        return _finish(cfg, ropts, stack.recorder, ticks, time.monotonic() - t_wall0, stack.svc_bus,
                       stack.drv_bus, stack.runner, console,
                       {"final_state": final_state, "phases": done_phases, "end_reason": reason,
                        "encircle_s": encircle_s, "mode": "fly", "scored_ticks": list(window or ()), **more},
                       window, writer=writer)

    def emergency_summary() -> None:  # a second Ctrl-C: the motors are cut; write what there is
        extra = emergency_extra(stack)
        if not writer.amend(extra, 0.3) and stack.recorder is not None and stack.svc_bus is not None:
            summary_now(extra)

    stack.on_emergency.append(emergency_summary)

    def on_phase(r: PhaseResult) -> None:
        with lock:
            phases.append(dataclasses.asdict(r))
        mark = "[green]ok[/]" if r.ok else f"[red]FAILED[/] {r.detail}"
        _say(console, f"  {r.agent_id:<12} {r.phase:<10} {mark}  ({r.duration_s:.1f} s)")

    def phase(name: str, results: dict[str, PhaseResult], alive: list[str]) -> list[str]:
        bad = [a for a in alive if not results[a].ok]
        if bad and fl.on_failure == "abort":
            raise PhaseError(f"{name} failed for {', '.join(bad)} (flight.on_failure = 'abort': landing everything)")
        if bad:
            _say(console, f"[yellow]{name} failed for {', '.join(bad)}: going on without them[/]")
        return [a for a in alive if a not in bad]

    try:
        stack.open(takeoff=False)
        host = stack.host
        host.on_phase = on_phase
        ids = host.agent_ids
        links = ", ".join(f"{lid} ({ln.uri})" for lid, ln in stack.fleet.links.items()) if stack.fleet else ""
        _say(console, f"[bold]groundstation fly[/]: {len(ids)} vehicles on {links}; service realtime at "
                      f"{cfg.rate_hz:g} Hz on {', '.join(cfg.zenoh.listen)}")
        if stack.runner is not None:  # the SITL world runs in real time from the start, as the world would
            stack.runner.land_on_exit = False
            stack.start_world(10**9, 1.0)
        stack.start_service()
        stack.start_host()

        _say(console, "[bold]connect[/]")
        assert stack.fleet is not None
        try:
            stack.fleet.open(fl.connect_timeout_s)
        except DriverError as exc:
            raise PhaseError(f"connect: {exc}") from None
        alive = phase("connect", host.connect_all(fl.connect_timeout_s), ids)
        _say(console, "[bold]pre-flight[/]")
        alive = phase("pre-flight", host.preflight_all(fl.preflight_timeout_s, alive), alive)
        _say(console, f"[bold]take off[/] to {cfg.limits.altitude_m:g} m")
        took = host.takeoff_all(cfg.limits.altitude_m, fl.takeoff_timeout_s, alive)
        flying.update(a for a in alive if took[a].ok)
        failed_takeoff = [a for a in alive if not took[a].ok]
        if failed_takeoff:
            host.land_all("take-off failed", fl.land_timeout_s, failed_takeoff)
        alive = phase("take-off", took, alive)
        if not alive:
            raise PhaseError("no vehicle is flying")

        dur = opts.duration_s
        _say(console, f"[bold]encircle[/] for {dur:g} s" if dur > 0 else "[bold]encircle[/] until Ctrl-C")
        done = threading.Event()
        t_enc0 = time.monotonic()
        k_enc0 = stack.runner.world.tick if stack.runner is not None else 0
        if dur > 0:
            timer = threading.Timer(dur, done.set)
            timer.daemon = True
            timer.start()
        steps = max(1, round(dur / cfg.dt_s)) if dur > 0 else None
        view_opts = RunOptions(steps=steps or 0, headless=opts.headless)
        if stack.recorder is not None and stack.service is not None and stack.svc_bus is not None:
            _drive_view(cfg, view_opts, stack.recorder, stack.service, stack.svc_bus, stack.drv_bus or stack.svc_bus,
                        done, t_enc0, console, host=stack.fleet.host if stack.fleet is not None else None)
        else:
            done.wait()
        encircle_s = time.monotonic() - t_enc0
        window = (k_enc0, stack.runner.world.tick) if stack.runner is not None else None
        reason = "end of the flight"
    except KeyboardInterrupt:
        reason = "interrupted (Ctrl-C / SIGTERM)"
        _say(console, f"[yellow]{reason}: landing every vehicle[/]")
        encircle_s = encircle_s or 0.0
    except PhaseError as exc:
        reason = str(exc)
        code = 1
        _say(console, f"[red]{reason}[/]")
    except RuntimeError as exc:
        reason = f"could not start: {exc}"
        code = 1
        _say(console, f"[red]{reason}[/]")
    except Exception as exc:
        log.exception("the flight failed")
        reason = f"error: {type(exc).__name__}: {exc}"
        code = 1
        _say(console, f"[red]{reason}: landing every vehicle[/]")
    try:
        if stack.fleet is not None:
            _say(console, "[bold]land[/]")
            host = stack.fleet.host
            try:  # the landing, unless an emergency exit (a second Ctrl-C) cuts it short
                landed, states = stack.wait_unless_emergency(
                    lambda: host.shutdown(reason, fl.land_timeout_s, wait=True), fl.land_timeout_s + 5.0)
            except KeyboardInterrupt:
                landed, states = False, None
            final_state = states if landed else host.final_states()
            _say(console, "final state: " + ", ".join(f"{a} {s}" for a, s in final_state.items()))
    finally:
        try:
            stack.stop_world()
            stack.stop_service()
            if stack.service is not None:
                stack.service.shutdown(reason)
            if stack.recorder is not None and stack.svc_bus is not None:
                summary = summary_now(emergency_extra(stack) if EMERGENCY.is_set() else {})
        finally:
            stack.close(reason)
    if any(s != "landed" for s in final_state.values()) and code == 0:
        code = 1
    return summary, code


def duration_or_default(cfg: Config, duration_s: float | None) -> float:
    d = cfg.flight.duration_s if duration_s is None else duration_s
    if not (math.isfinite(d) and d >= 0):
        raise ValueError(f"--duration must be a number of seconds >= 0, got {d}")
    return d
