"""``groundstation fly``: the service and the config's vehicle links, through every phase of a flight.

connect -> pre-flight -> take off -> encircle -> land, with a line per vehicle and phase.
Every vehicle lands on Ctrl-C, SIGTERM, a failed phase (``flight.on_failure = "abort"``;
with ``"continue"`` the run goes on without that vehicle) or the end of the duration, and
the run folder is written as for the dry run; ``summary.json`` adds ``final_state``
(agent -> ``landed``, ``holding`` or ``flying``, as each vehicle reports it) and ``phases``.

With only ``sitl://`` links (the built-in default) the SITL world runs in real time and
the vehicles fly through exactly the code a hardware flight uses: the links' own threads
push telemetry, the host applies commands on arrival and runs its free-running loop.

Operator mode (``fly --operator`` or ``flight.operator = true``): after pre-flight the flight
waits for an operator's take-off (key ``t``, or a ``control`` request ``takeoff`` on
``<prefix>/control/request``), the vehicles then hover on an operator hold until ``start`` (key
``s``, or ``control start``; a ``resume`` of the hold counts as one), then encircle for the
duration; it lands at the duration's end, on Ctrl-C, or once an operator has landed (``l``) or
stopped every vehicle. :class:`FlightControl` answers ``takeoff`` and ``start`` on
``<prefix>/control/ack`` (``source = "fly"``), with the outcome; the driver host answers the
requests that act on vehicles (hold, resume, land, emergency stop) as always.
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

from groundstation.app.keys import KeyAction, KeyReader, operator_actions
from groundstation.app.launcher import EMERGENCY, Stack
from groundstation.app.run import RunOptions, SummaryWriter, _drive_view, _finish, emergency_extra
from groundstation.config import Config
from groundstation.drivers.base import DriverError
from groundstation.drivers.host import DriverHost, PhaseResult
from groundstation.wire.auth import ReplayGuard
from groundstation.wire.protocol import ProtocolError

log = logging.getLogger("groundstation.fly")


@dataclass(frozen=True)
class FlyOptions:
    """duration_s: how long to encircle [s] (0: until Ctrl-C). The rest as :class:`RunOptions`."""

    duration_s: float
    out_dir: Path | None = None
    summary_json: Path | None = None
    headless: bool = False
    plots: bool = True
    operator: bool = False
    """Operator-driven phases (also ``flight.operator``): take off on ``takeoff``, encircle on ``start``."""


WAIT_TAKEOFF = "waiting for take-off"
TAKING_OFF = "taking off"
WAIT_START = "waiting for start"
ENCIRCLE = "encircle"
STATUS_PERIOD_S = 10.0
"""Without a terminal, the line saying what to press is repeated this often [s]."""


class FlightControl:
    """The flight's phase, and the operator's flight-level requests: ``takeoff`` and ``start``, from
    the terminal's keys (:meth:`request`) or from ``<prefix>/control/request`` (:meth:`on_control`).

    A request the current phase can take is recorded (its event is set) and answered on
    ``<prefix>/control/ack`` by the main thread once done, with the outcome (:meth:`finish`);
    any other is answered at once, ``ok = false``, saying why. The other actions (hold, resume,
    land, emergency stop) are the driver host's to answer.
    """

    def __init__(self, host: DriverHost, operator: bool, say: Any) -> None:
        self.host = host
        self.operator = operator
        self.say = say
        self.phase = "connect"
        self.lock = threading.Lock()
        self.takeoff = threading.Event()
        self.start = threading.Event()
        self._pending: dict[str, list[str]] = {"takeoff": [], "start": []}
        self._replay = ReplayGuard()
        self._seq = 0
        self.requested_at_s: dict[str, float] = {}
        """Wall-clock time (monotonic) of the accepted take-off and start requests."""

    def subscribe(self, bus: Any) -> None:
        bus.subscribe(bus.keys.control(), self.on_control, require_signed=bus.verifier is not None)

    def set_phase(self, phase: str) -> None:
        with self.lock:
            self.phase = phase

    def on_control(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        """A request on the bus (Zenoh's thread; signed when the bus has a key): only takeoff and start."""
        if msg["action"] not in ("takeoff", "start"):
            return
        sid = ids.get("sid")
        if sid is not None:
            try:
                with self.lock:
                    self._replay.check(sid, self.host.bus.keys.control(), int(msg["seq"]))
            except ProtocolError as exc:
                log.warning("ignored an operator's request: %s", exc)
                return
        wanted = msg.get("agents")
        if wanted is not None and not any(a in self.host.agent_ids for a in wanted):
            return  # another flight's vehicles
        self.request(msg["action"], msg["id"])

    def request(self, action: str, request_id: str | None = None) -> str:
        """Take a ``takeoff`` or ``start`` request (``request_id``: a bus request's, None: a key's).
        Returns what happens (for the key's line)."""
        with self.lock:
            phase = self.phase
            if action == "takeoff" and phase == WAIT_TAKEOFF and not self.takeoff.is_set():
                self._accept(action, request_id)
                self.takeoff.set()
                return "taking off"
            if action == "start" and phase == WAIT_START and not self.start.is_set():
                self._accept(action, request_id)
                self.start.set()
                return "starting the encirclement"
            why = self._why_not(action, phase)
        if request_id is not None:
            self._ack(request_id, action, False, [], f"{action}: {why}")
        return f"not done: {why}"

    def _accept(self, action: str, request_id: str | None) -> None:
        self.requested_at_s.setdefault(action, time.monotonic())
        if request_id is not None:
            self._pending[action].append(request_id)

    def _why_not(self, action: str, phase: str) -> str:
        if not self.operator:
            return f"the flight is not operator-driven (groundstation fly --operator); phase: {phase}"
        if action == "takeoff":
            if phase in (WAIT_TAKEOFF, TAKING_OFF):
                return "a take-off is already under way"
            if phase in ("connect", "pre-flight"):
                return f"not ready: {phase} is not over"
            return f"the vehicles have already taken off (phase: {phase})"
        if phase == WAIT_START:
            return "the start is already under way"
        if phase in ("connect", "pre-flight", WAIT_TAKEOFF, TAKING_OFF):
            return f"nothing is hovering yet: take off first (phase: {phase})"
        return f"the encirclement has already started (phase: {phase}; resume ends a hold)"

    def finish(self, action: str, ok: bool, agents: list[str], detail: str) -> None:
        """Answer the accepted ``action`` requests with their outcome."""
        with self.lock:
            ids, self._pending[action] = self._pending[action], []
        for rid in ids:
            self._ack(rid, action, ok, agents, detail)

    def close(self, reason: str) -> None:
        """The flight ends: answer what is still pending, and refuse what comes later."""
        self.set_phase("land")
        for action in ("takeoff", "start"):
            self.finish(action, False, [], f"{action}: the flight ended ({reason})")

    def _ack(self, request_id: str, action: str, ok: bool, agents: list[str], detail: str) -> None:
        bus = self.host.bus
        try:
            bus.publish("control_ack", bus.keys.control_ack(),
                        {"v": 1, "t": time.time(), "seq": self._next_seq(), "id": request_id, "action": action,
                         "source": "fly", "ok": ok, "agents": agents, "detail": detail[:512]})
        except Exception as exc:  # noqa: BLE001 - an answer must never stop a flight
            log.warning("could not acknowledge the operator's %s: %s", action, exc)

    def event(self, code: str, text: str) -> None:
        """An ``operator_takeoff`` / ``operator_start`` event on ``<prefix>/event`` (source ``fly``)."""
        log.warning("%s", text)
        bus = self.host.bus
        try:
            bus.publish("event", bus.keys.event(), {"v": 1, "t": self.host.clock(), "seq": self._next_seq(),
                                                    "level": "info", "source": "fly", "code": code,
                                                    "text": text[:512]})
        except Exception as exc:  # noqa: BLE001
            log.debug("could not publish an event: %s", exc)

    def _next_seq(self) -> int:
        with self.lock:
            self._seq += 1
            return self._seq


class PhaseError(RuntimeError):
    """A phase failed for some vehicle and ``flight.on_failure`` is ``abort``."""


def _say(console: Any, text: str) -> None:
    if console is not None:
        console.print(text, highlight=False)
    else:
        print(text, file=sys.stderr, flush=True)


def run_fly(cfg: Config, opts: FlyOptions, console: Any = None,
            emulation: Any = None) -> tuple[dict[str, Any], int]:
    """Fly the config's vehicles; returns (summary, exit code: 0 ok, 1 a phase failed).

    emulation: a driver dry run's emulators (``groundstation --sitl --driver ...``,
    :mod:`groundstation.app.emulated`): started with the SITL world, stopped last; ``summary.json`` adds
    ``driver``, ``emulated`` (each emulated vehicle's height and whether it flies at the end) and
    ``external_ranges`` (ranges an external range source published)."""
    cfg = cfg.replace(service=dataclasses.replace(cfg.service, mode="realtime"))
    fl = cfg.flight
    operator = opts.operator or fl.operator
    stack = Stack(cfg, speed=1.0, emulation=emulation)
    ctl: FlightControl | None = None
    keys: KeyReader | None = None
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
                        "encircle_s": encircle_s, "mode": "fly", "scored_ticks": list(window or ()),
                        **({"operator": operator_report()} if operator else {}),
                        **(emulation.report() if emulation is not None else {}), **more},
                       window, writer=writer)

    def operator_report() -> dict[str, Any]:
        """When the operator's take-off and start came [s since the flight began; None: never]."""
        at = ctl.requested_at_s if ctl is not None else {}
        return {f"{a}_after_s": (at[a] - t_wall0 if a in at else None) for a in ("takeoff", "start")}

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
        control = ctl = FlightControl(host, operator, lambda text: _say(console, text))
        assert stack.drv_bus is not None
        control.subscribe(stack.drv_bus)
        links = ", ".join(f"{lid} ({ln.uri})" for lid, ln in stack.fleet.links.items()) if stack.fleet else ""
        _say(console, f"[bold]groundstation fly[/]: {len(ids)} vehicles on {links}; service realtime at "
                      f"{cfg.rate_hz:g} Hz on {', '.join(cfg.zenoh.listen)}")
        if stack.runner is not None:  # the SITL world runs in real time from the start, as the world would
            stack.runner.land_on_exit = False
            stack.start_world(10**9, 1.0)
        stack.start_service()
        stack.start_host()

        if operator:
            _say(console, "[bold]operator mode[/]: after pre-flight, take off on [bold]t[/] (or `groundstation "
                          "control takeoff`), encircle on [bold]s[/] (or `groundstation control start`)")
        _say(console, "[bold]connect[/]")
        assert stack.fleet is not None
        try:
            stack.fleet.open(fl.connect_timeout_s)
        except DriverError as exc:
            raise PhaseError(f"connect: {exc}") from None
        alive = phase("connect", host.connect_all(fl.connect_timeout_s), ids)
        _say(console, "[bold]pre-flight[/]")
        control.set_phase("pre-flight")
        alive = phase("pre-flight", host.preflight_all(fl.preflight_timeout_s, alive), alive)
        remote = bool(cfg.zenoh.bus_key_file)
        if operator:
            keys = KeyReader([KeyAction("t", "take off", lambda: control.request("takeoff")),
                              KeyAction("s", "start", lambda: control.request("start")),
                              *operator_actions(host)], lambda text: _say(console, text))
            if not keys.start():
                keys = None
            if keys is None and not remote:
                _say(console, "[yellow]operator mode without a terminal for keys and without zenoh.bus_key_file "
                              "(nobody can sign a request): nothing can take off; Ctrl-C ends the flight[/]")
            control.set_phase(WAIT_TAKEOFF)
            hint = _hint(keys is not None, remote, "t", "takeoff", "to take off", "Ctrl-C ends the flight")
            _wait(console, opts.headless, WAIT_TAKEOFF, hint, control.takeoff.is_set)
            control.set_phase(TAKING_OFF)
            control.event("operator_takeoff", "operator: take-off requested: the vehicles take off and hover "
                                              "until start")
        else:
            control.set_phase("take off")
        _say(console, f"[bold]take off[/] to {cfg.limits.altitude_m:g} m")
        took = host.takeoff_all(cfg.limits.altitude_m, fl.takeoff_timeout_s, alive,
                                hold="operator mode: hovering until start" if operator else None)
        flying.update(a for a in alive if took[a].ok)
        failed_takeoff = [a for a in alive if not took[a].ok]
        if operator:
            up = sorted(flying)
            control.finish("takeoff", bool(up), up, f"takeoff: {', '.join(up) or 'none'} flying, hovering until start"
                       + (f"; failed: {', '.join(failed_takeoff)}" if failed_takeoff else ""))
        if failed_takeoff:
            host.land_all("take-off failed", fl.land_timeout_s, failed_takeoff)
        alive = phase("take-off", took, alive)
        if not alive:
            raise PhaseError("no vehicle is flying")

        if operator:
            control.set_phase(WAIT_START)
            hint = _hint(keys is not None, remote, "s", "start", "to encircle",
                         "h hold · r resume · l land · E E emergency stop · Ctrl-C lands")

            def started_or_over() -> bool:
                # a start request; or an operator's resume of a vehicle's hold (it flies the service's
                # commands: a start, for all); or every vehicle landed or stopped by an operator
                return control.start.is_set() or _some_resumed(host, alive) or _all_landed(host, alive)

            _wait(console, opts.headless, WAIT_START, hint, started_or_over)
            if _all_landed(host, alive):
                control.finish("start", False, [], "start: every vehicle has landed")
                raise OperatorLandedError("every vehicle was landed by an operator before the start")
            resumed = host.resume("operator: start", alive)
            moving = sorted(a for a in alive if not host.gate(a).on_operator_hold and not host.gate(a).landed)
            control.finish("start", bool(moving), moving, f"start: {', '.join(moving) or 'none'} encircling")
            control.event("operator_start", f"operator: start: {', '.join(moving) or 'none'} encircle"
                      + (f" (resumed {', '.join(resumed)})" if resumed else ""))
            if not opts.headless and keys is not None:  # the live view reads the keys from here on
                keys.stop()
                keys = None
        control.set_phase(ENCIRCLE)
        dur = opts.duration_s
        _say(console, f"[bold]encircle[/] for {dur:g} s" if dur > 0 else "[bold]encircle[/] until Ctrl-C")
        done = threading.Event()
        t_enc0 = time.monotonic()
        k_enc0 = stack.runner.world.tick if stack.runner is not None else 0
        if dur > 0:
            timer = threading.Timer(dur, done.set)
            timer.daemon = True
            timer.start()
        landed_by_operator = threading.Event()
        if operator:  # an operator's land (l) or emergency stop of every vehicle ends the flight
            def watch(ids: list[str] = alive) -> None:
                while not done.wait(0.1):
                    if _all_landed(host, ids):
                        landed_by_operator.set()
                        done.set()

            threading.Thread(target=watch, name="fly-landed-watch", daemon=True).start()
        steps = max(1, round(dur / cfg.dt_s)) if dur > 0 else None
        view_opts = RunOptions(steps=steps or 0, headless=opts.headless)
        if stack.recorder is not None and stack.service is not None and stack.svc_bus is not None:
            view_host = None if keys is not None else (stack.fleet.host if stack.fleet is not None else None)
            _drive_view(cfg, view_opts, stack.recorder, stack.service, stack.svc_bus, stack.drv_bus or stack.svc_bus,
                        done, t_enc0, console, host=view_host)
        else:
            done.wait()
        encircle_s = time.monotonic() - t_enc0
        window = (k_enc0, stack.runner.world.tick) if stack.runner is not None else None
        reason = "landed by an operator" if landed_by_operator.is_set() else "end of the flight"
    except OperatorLandedError as exc:
        reason = str(exc)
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
    if keys is not None:
        keys.stop()
    if ctl is not None:
        ctl.close(reason)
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
            if emulation is not None and landed and not EMERGENCY.is_set():
                emulation.wait_touchdown(2.0)  # the emulated vehicles' last centimetres, before the summary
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


class OperatorLandedError(Exception):
    """Every vehicle was landed (or stopped) by an operator before the encirclement: go to the landing."""


def _some_resumed(host: DriverHost, ids: list[str]) -> bool:
    """Some vehicle of ``ids`` flies off its operator hold (an operator resumed it)."""
    return any(not host.gate(a).on_operator_hold and not host.gate(a).landed for a in ids)


def _all_landed(host: DriverHost, ids: list[str]) -> bool:
    return all(host.gate(a).landed for a in ids)


def _hint(keys: bool, remote: bool, key: str, action: str, what: str, tail: str) -> str:
    """What to press (or run) while waiting."""
    how = []
    if keys:
        how.append(f"press {key} {what}")
    if remote:
        how.append(f"{'or ' if keys else ''}run `groundstation control {action} --config FILE`"
                   + ("" if keys else f" {what}"))
    return (" ".join(how) or f"no way to {action} here (no terminal, no zenoh.bus_key_file)") + f"; {tail}"


def _wait(console: Any, headless: bool, what: str, hint: str, ready: Any) -> None:
    """Wait until ``ready()``, with a status line saying what to press (Ctrl-C raises as usual)."""
    t0 = time.monotonic()
    if console is not None and not headless and getattr(console, "is_terminal", False):
        with console.status(f"[bold]{what}[/]: {hint}") as status:
            while not ready():
                time.sleep(0.05)
                status.update(f"[bold]{what}[/] ({time.monotonic() - t0:.0f} s): {hint}")
        _say(console, f"{what}: done after {time.monotonic() - t0:.1f} s")
        return
    next_line = t0
    while not ready():
        if time.monotonic() >= next_line:
            _say(console, f"[bold]{what}[/] ({time.monotonic() - t0:.0f} s): {hint}")
            next_line += STATUS_PERIOD_S
        time.sleep(0.05)


def duration_or_default(cfg: Config, duration_s: float | None) -> float:
    d = cfg.flight.duration_s if duration_s is None else duration_s
    if not (math.isfinite(d) and d >= 0):
        raise ValueError(f"--duration must be a number of seconds >= 0, got {d}")
    return d
