"""The one launcher: builds a stack of service, recorder, SITL world and vehicle links for the CLI
(the dry run and ``groundstation fly``), the benchmarks and the tests alike.

A :class:`Stack` is, in one process but in separate Zenoh sessions that talk only over
the configured endpoints (loopback by default):

- the **service** session (it listens on ``zenoh.listen``): the :class:`Service` and, when
  recording, the :class:`Recorder`;
- the **drivers** session (it connects to the service): the :class:`Fleet` (links, vehicles
  and their :class:`DriverHost`) and, when the config has ``sitl://`` links, the SITL world
  (:class:`SimRunner`) whose clock is then the host clock.

:meth:`Stack.open` builds and connects everything but starts no loop; the ``start_*``
methods run the service loop, the world loop and the host's free-running loop in threads;
:meth:`Stack.close` stops them in the safe order (world and host first, so vehicles hold
and land; then the service, which commands hold and land) and closes the sessions. It is
idempotent and safe to call from ``finally``.

With a recorder, the stack wires it in-process (:class:`TapBus`): what the service, the world and
the host publish is handed to :meth:`Recorder.on_local` as it is published, so a stranger on the
bus cannot forge the run record.

Emergency exit (a second Ctrl-C or SIGTERM, see ``groundstation.app.cli``):
:func:`emergency_exit` cuts the motors of every vehicle of every open stack
(:meth:`DriverHost.emergency_stop_all`), runs each stack's :attr:`Stack.on_emergency` hooks (the
dry run and a flight write ``summary.json`` there) and ends the process, all within a bounded
time; :data:`EMERGENCY` tells the code still running on the main thread to skip what is slow.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from groundstation.app.recorder import Recorder
from groundstation.bus import Bus
from groundstation.config import Config, ConfigError, ZenohSettings
from groundstation.core.estimators import TAKES_RANGE_TIMES
from groundstation.drivers.fleet import Fleet
from groundstation.drivers.sitl_runner import SimRunner
from groundstation.service.service import Service
from groundstation.sitl.build import build_world
from groundstation.wire.auth import KeyFileError, new_key, read_key_file
from groundstation.wire.protocol import Keys

if TYPE_CHECKING:
    from groundstation.app.emulated import Emulation

log = logging.getLogger("groundstation.launcher")

EMERGENCY = threading.Event()
"""Set once an emergency exit has begun (a second Ctrl-C or SIGTERM): skip what is slow (plots, waits)."""
_OPEN_STACKS: list[Stack] = []
_OPEN_LOCK = threading.Lock()
_FROZEN_BY: set[int] = set()
"""The stacks (by ``id``) that hold the process's heap frozen (:func:`_freeze_heap`)."""


def _freeze_heap(stack: Stack) -> None:
    """Once a stack is built: collect, then freeze every object alive (the imported libraries, numba's among
    them, the config, the world), so that the collector's full passes during the run scan only what the run
    allocates. A full pass over the ~100 000 objects a service holds takes ~20 ms, a whole 50 Hz period: one
    every few seconds was a latency spike of that size. Undone when the last such stack closes."""
    with _OPEN_LOCK:
        if id(stack) in _FROZEN_BY:
            return
        _FROZEN_BY.add(id(stack))
    gc.collect()
    gc.freeze()


def _thaw_heap(stack: Stack) -> None:
    """The stack's part of :func:`_freeze_heap` undone; the heap thaws when no stack holds it frozen (what was
    frozen and is garbage since is then collected as usual)."""
    with _OPEN_LOCK:
        if id(stack) not in _FROZEN_BY:
            return
        _FROZEN_BY.discard(id(stack))
        if not _FROZEN_BY:
            gc.unfreeze()


def open_stacks() -> list[Stack]:
    """The stacks of this process not closed yet."""
    with _OPEN_LOCK:
        return list(_OPEN_STACKS)


def close_all(reason: str = "exiting") -> None:
    """Close every stack still open (an open Zenoh session keeps the interpreter from exiting)."""
    for st in open_stacks():
        try:
            st.close(reason)
        except Exception:
            log.exception("closing a stack failed")


def _bounded(name: str, fn: Callable[[], Any], timeout_s: float) -> bool:
    """Run ``fn`` in a daemon thread; True if it finished within ``timeout_s``."""
    th = threading.Thread(target=fn, name=name, daemon=True)
    th.start()
    th.join(max(0.0, timeout_s))
    return not th.is_alive()


def emergency_exit(reason: str, code: int, budget_s: float = 2.5,
                   before_exit: Callable[[], None] | None = None) -> None:
    """Cut the motors of every vehicle this process drives, write what can be written, and exit with ``code``,
    within ``budget_s`` of wall time whatever the rest of the process does (``before_exit``: last, e.g. the
    terminal's modes back). Never returns."""
    t_end = time.monotonic() + budget_s
    EMERGENCY.set()
    stacks = open_stacks()
    n = sum(len(st.fleet.host.agent_ids) for st in stacks if st.fleet is not None)
    log.critical("emergency stop (%s): cutting the motors of %d vehicle(s) and exiting", reason, n)
    print(f"groundstation: {reason}: emergency stop of {n} vehicle(s), exiting", file=sys.stderr, flush=True)
    for st in stacks:
        st.emergency_reason = reason
        if st.fleet is not None:
            host = st.fleet.host

            def stop(h: Any = host) -> None:  # every vehicle not reporting itself on the ground
                h.emergency_stop_all(reason, [a for a, state in h.final_states().items() if state != "landed"])

            _bounded("emergency-stop", stop, min(1.0, t_end - time.monotonic()))
    for st in stacks:
        for hook in list(st.on_emergency):
            left = t_end - 0.2 - time.monotonic()
            if left <= 0 or not _bounded("emergency-hook", hook, left):
                log.error("emergency exit: a hook did not finish in time")
    if before_exit is not None:
        _bounded("before-exit", before_exit, 0.2)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001
            pass
    os._exit(code)


class TapBus:
    """A :class:`Bus` as one in-process publisher uses it: every message it publishes also goes, as published, to
    ``tap(kind, key, msg)`` (the recorder's :meth:`Recorder.on_local`); everything else is the bus's own."""

    def __init__(self, bus: Bus, tap: Callable[[str, str, dict[str, Any]], None]) -> None:
        self._bus = bus
        self._tap = tap

    def publish(self, kind: str, key: str, msg: dict[str, Any]) -> None:
        self._bus.publish(kind, key, msg)
        self._tap(kind, key, msg)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


def bus_key_for(cfg: Config, role: str) -> bytes | None:
    """The swarm's bus key (:mod:`groundstation.wire.auth`): ``zenoh.bus_key_file`` if set (a
    :class:`KeyFileError` names the file), else a fresh one when the service and the drivers share
    this process (``role == "all"``), else None (unsigned)."""
    if cfg.zenoh.bus_key_file:
        try:
            return read_key_file(cfg.zenoh.bus_key_file)
        except KeyFileError as exc:
            raise ConfigError(f"zenoh.bus_key_file: {exc}") from None
    return new_key() if role == "all" else None


def service_settings(z: ZenohSettings) -> ZenohSettings:
    """The service's session: it listens on ``zenoh.listen`` and connects to ``zenoh.connect``."""
    return z


def peer_settings(z: ZenohSettings) -> ZenohSettings:
    """Other components (world, drivers, observers) connect to ``zenoh.connect``, else to the service."""
    return dataclasses.replace(z, listen=(), connect=z.connect or z.listen)


@dataclass
class Stack:
    """A service and the vehicles of a config, wired over Zenoh. See the module docstring.

    speed: factor of real time for the service clock and the real-time world (``inf``: lockstep, unpaced).
    record: put a :class:`Recorder` on the service session.
    role: ``all`` (both sides), ``service`` (the service alone: ``groundstation service``) or ``drivers``
        (the world and the links alone, connecting to a service elsewhere: ``groundstation sim``).
    sitl_only: build only the ``sitl://`` links (a dry run never contacts a vehicle).
    emulation: a driver dry run's emulators (:class:`groundstation.app.emulated.Emulation`): the SITL world is
        built even with no ``sitl://`` agent (it holds the targets), the emulators are started for it before the
        links are made, its vehicles' true positions join the world's truth, the host clock is the wall clock
        (``time.monotonic``, as on hardware; the world runs in real time), and :meth:`close` stops them last.
    """

    cfg: Config
    speed: float = 1.0
    record: bool = True
    role: str = "all"
    sitl_only: bool = False
    emulation: Emulation | None = None
    keys: Keys = field(init=False)
    svc_bus: Bus | None = None
    drv_bus: Bus | None = None
    service: Service | None = None
    recorder: Recorder | None = None
    runner: SimRunner | None = None
    fleet: Fleet | None = None
    threads: dict[str, threading.Thread] = field(default_factory=dict)
    errors: list[BaseException] = field(default_factory=list)
    stop_host: threading.Event = field(default_factory=threading.Event)
    on_emergency: list[Callable[[], None]] = field(default_factory=list)
    """Run by :func:`emergency_exit` after the motors are cut (each bounded in time): write what can be written."""
    emergency_reason: str | None = None
    """Set by :func:`emergency_exit`: why the motors were cut."""
    bus_key: bytes | None = None
    """The swarm's bus key, set by :meth:`open` (:func:`bus_key_for`)."""
    _closed: bool = False

    def __post_init__(self) -> None:
        self.keys = Keys(self.cfg.zenoh.prefix)
        self._t0 = time.monotonic()

    # ------------------------------------------------------------------ building
    def service_clock(self) -> Callable[[], float]:
        speed = self.speed if math.isfinite(self.speed) else 1.0
        if speed == 1.0:
            return time.monotonic
        return lambda: (time.monotonic() - self._t0) * speed

    def open(self, takeoff: bool = True, wait_agents_s: float = 10.0, wait_service_s: float = 10.0) -> Stack:
        """Open both sessions, start the service (not its loop) and the recorder, build the world and the
        fleet, and (``takeoff``) connect and take off every vehicle, as the SITL dry run does. Raises
        RuntimeError when the drivers cannot reach the service."""
        cfg = self.cfg
        if self.role not in ("all", "service", "drivers"):
            raise ValueError(f"role must be 'all', 'service' or 'drivers', got {self.role!r}")
        self.bus_key = bus_key_for(cfg, self.role)
        with _OPEN_LOCK:
            if not any(st is self for st in _OPEN_STACKS):
                _OPEN_STACKS.append(self)
        if self.role != "drivers":
            self.svc_bus = Bus(service_settings(cfg.zenoh), self.keys, name="service", bus_key=self.bus_key).open()
            svc_side: Any = self.svc_bus
            if self.record:
                self.recorder = Recorder(self.svc_bus, {t.id: list(t.agents) for t in cfg.targets})
                if cfg.estimator.kind in TAKES_RANGE_TIMES:  # the real-time service gives them each range's time:
                    self.recorder.estimate_pairing = "published"  # an estimate is of the target when it is published
                self.recorder.start(wired=self.role == "all")
                if self.role == "all":  # the service's own publications reach the recorder in-process
                    svc_side = TapBus(self.svc_bus, self.recorder.on_local)
            self.service = Service(cfg, svc_side, clock=self.service_clock())
            self.service.start()
        if self.role == "service":
            _freeze_heap(self)
            return self
        self.drv_bus = Bus(peer_settings(cfg.zenoh), self.keys, name="drivers", bus_key=self.bus_key).open()
        if not self.drv_bus.wait_for_presence(self.keys.alive_service(), wait_service_s):
            ep = ", ".join(peer_settings(cfg.zenoh).connect)
            raise RuntimeError(f"the drivers could not reach the service on {ep} within {wait_service_s:.0f} s")
        drv_side: Any = self.drv_bus  # the world's and the host's publications reach the recorder in-process
        if self.recorder is not None:
            drv_side = TapBus(self.drv_bus, self.recorder.on_local)
        if cfg.agents_on("sitl") or self.emulation is not None:
            world = build_world(cfg)
            # the host clock: the world's simulated time; a driver dry run's is the wall clock, as on hardware
            # (the world then runs in real time), since the world's time moves in whole physics substeps (10 ms)
            # and a real driver integrates on its clock (a Tello's dead reckoning)
            host_clock: Callable[[], float] = time.monotonic if self.emulation is not None else lambda: world.t_s
            if self.emulation is not None:
                self.emulation.start(world, drv_side, host_clock)  # they answer before any link opens
            fleet = Fleet.from_config(cfg, drv_side, clock=host_clock, resources={"sitl_world": world},
                                      schemes={"sitl"} if self.sitl_only else None)
            if self.recorder is not None:
                self.recorder.local_agents.update(fleet.host.agent_ids)
                self.recorder.run_clock = lambda: world.t_s
            self.runner = SimRunner(cfg, drv_side, world=world, fleet=fleet)
            if self.emulation is not None:
                self.runner.extra_truth = self.emulation.truth_agents
            self.runner.start(takeoff=takeoff)
            self.fleet = fleet
        else:
            self.fleet = Fleet.from_config(cfg, drv_side, clock=time.monotonic,
                                           schemes={"sitl"} if self.sitl_only else None)
            if self.recorder is not None:
                self.recorder.local_agents.update(self.fleet.host.agent_ids)
            self.fleet.host.start()
        if self.svc_bus is not None:  # one process: the host flies this service's commands and no one else's
            self.fleet.host.bind_service(self.svc_bus.sid)
        if takeoff and wait_agents_s > 0 and self.service is not None:
            self.wait_agents_seen(wait_agents_s)
        _freeze_heap(self)
        return self

    @property
    def host(self):
        assert self.fleet is not None, "Stack.open() first"
        return self.fleet.host

    def wait_agents_seen(self, timeout_s: float = 10.0) -> bool:
        """Wait until the service sees every vehicle of the fleet (their liveliness tokens)."""
        svc = self.service
        assert svc is not None and self.fleet is not None
        deadline = time.monotonic() + timeout_s
        ids = self.fleet.host.agent_ids
        while time.monotonic() < deadline:
            if all(a in svc.agents and svc.agents[a].alive for a in ids):
                return True
            time.sleep(0.005)
        return False

    # ------------------------------------------------------------------ loops
    def _spawn(self, name: str, fn: Callable[[], None]) -> threading.Thread:
        def main() -> None:
            try:
                fn()
            except BaseException as exc:
                log.exception("%s failed", name)
                self.errors.append(exc)

        th = threading.Thread(target=main, name=name, daemon=True)
        self.threads[name] = th
        th.start()
        return th

    def start_service(self) -> threading.Thread:
        assert self.service is not None
        speed = self.speed if math.isfinite(self.speed) else 1.0
        return self._spawn("service", lambda: self.service.run(speed=speed))  # type: ignore[union-attr]

    def start_world(self, steps: int, speed: float | None = None,
                    on_done: Callable[[], None] | None = None) -> threading.Thread:
        """The SITL world's loop: lockstep (as ``service.mode``) or real time, for ``steps`` ticks."""
        runner = self.runner
        assert runner is not None, "no SITL world in this stack"
        sp = self.speed if speed is None else speed
        lockstep = self.cfg.service.mode == "lockstep"

        def main() -> None:
            try:
                if lockstep:
                    runner.run_lockstep(steps, sp)
                else:
                    runner.run_realtime(steps, sp if math.isfinite(sp) else 1.0)
            finally:
                if on_done is not None:
                    on_done()

        return self._spawn("world", main)

    def start_host(self, rate_hz: float | None = None) -> threading.Thread:
        """The host's free-running loop (:meth:`DriverHost.run`), as on hardware."""
        rate = rate_hz or self.cfg.rate_hz
        if self.runner is not None:
            self.runner.drive_host = False
        return self._spawn("host", lambda: self.host.run(rate, self.stop_host))

    def stop_world(self, timeout_s: float = 10.0) -> None:
        if self.runner is not None:
            self.runner.stop_event.set()
        th = self.threads.get("world")
        if th is not None:
            th.join(timeout_s)

    def wait_unless_emergency(self, fn: Callable[[], Any], timeout_s: float) -> tuple[bool, Any]:
        """Run ``fn`` (a wait: a landing, say) in a thread until it returns, ``timeout_s`` passes or an emergency
        exit begins; (finished, its result). Its exception, if any, is raised here."""
        box: dict[str, Any] = {}
        done = threading.Event()

        def main() -> None:
            try:
                box["result"] = fn()
            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                box["error"] = exc
            finally:
                done.set()

        threading.Thread(target=main, name="wait", daemon=True).start()
        deadline = time.monotonic() + timeout_s
        while not done.wait(0.05):
            if EMERGENCY.is_set() or time.monotonic() > deadline:
                return False, None
        if "error" in box:
            raise box["error"]
        return True, box.get("result")

    def stop_service(self, timeout_s: float = 10.0) -> None:
        if self.service is not None:
            self.service.stop_event.set()
        th = self.threads.get("service")
        if th is not None:
            th.join(timeout_s)

    # ------------------------------------------------------------------ teardown
    def close(self, reason: str = "run ended") -> None:
        """Stop the loops (vehicles hold and land; the service commands hold and land), close the sessions."""
        if self._closed:
            return
        self._closed = True
        try:
            self.stop_world()
            self.stop_host.set()
            th = self.threads.get("host")
            if th is not None:
                th.join(5.0)
            if self.fleet is not None:
                self.fleet.host.shutdown(reason)
            self.stop_service()
            if self.service is not None:
                self.service.shutdown(reason)
        finally:
            if not EMERGENCY.is_set():  # (the emergency exit ends the process: it keeps the links for its stop)
                self._release()

    def _release(self) -> None:
        """Close the links and both sessions; forget the stack."""
        if self.fleet is not None:
            self.fleet.close()
        if self.emulation is not None:
            self.emulation.close()
        if self.drv_bus is not None:
            self.drv_bus.close()
        if self.svc_bus is not None:
            self.svc_bus.close()
        with _OPEN_LOCK:
            _OPEN_STACKS[:] = [st for st in _OPEN_STACKS if st is not self]
        _thaw_heap(self)
