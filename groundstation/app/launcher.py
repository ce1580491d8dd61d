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
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from groundstation.app.recorder import Recorder
from groundstation.bus import Bus
from groundstation.config import Config, ZenohSettings
from groundstation.drivers.fleet import Fleet
from groundstation.drivers.sitl_runner import SimRunner
from groundstation.service.service import Service
from groundstation.sitl.build import build_world
from groundstation.wire.protocol import Keys

log = logging.getLogger("groundstation.launcher")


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
    """

    cfg: Config
    speed: float = 1.0
    record: bool = True
    role: str = "all"
    sitl_only: bool = False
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
        if self.role != "drivers":
            self.svc_bus = Bus(service_settings(cfg.zenoh), self.keys, name="service").open()
            if self.record:
                self.recorder = Recorder(self.svc_bus, {t.id: list(t.agents) for t in cfg.targets})
                self.recorder.start()
            self.service = Service(cfg, self.svc_bus, clock=self.service_clock())
            self.service.start()
        if self.role == "service":
            return self
        self.drv_bus = Bus(peer_settings(cfg.zenoh), self.keys, name="drivers").open()
        if not self.drv_bus.wait_for_presence(self.keys.alive_service(), wait_service_s):
            ep = ", ".join(peer_settings(cfg.zenoh).connect)
            raise RuntimeError(f"the drivers could not reach the service on {ep} within {wait_service_s:.0f} s")
        if cfg.agents_on("sitl"):
            world = build_world(cfg)
            fleet = Fleet.from_config(cfg, self.drv_bus, clock=lambda: world.t_s, resources={"sitl_world": world},
                                      schemes={"sitl"} if self.sitl_only else None)
            self.runner = SimRunner(cfg, self.drv_bus, world=world, fleet=fleet)
            self.runner.start(takeoff=takeoff)
            self.fleet = fleet
        else:
            self.fleet = Fleet.from_config(cfg, self.drv_bus, clock=time.monotonic,
                                           schemes={"sitl"} if self.sitl_only else None)
            self.fleet.host.start()
        if takeoff and wait_agents_s > 0 and self.service is not None:
            self.wait_agents_seen(wait_agents_s)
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
            if self.fleet is not None:
                self.fleet.close()
            if self.drv_bus is not None:
                self.drv_bus.close()
            if self.svc_bus is not None:
                self.svc_bus.close()
