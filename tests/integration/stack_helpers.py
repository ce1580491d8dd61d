"""Helpers of the integration tests: a hand-built service + SITL world over loopback Zenoh.

``run_sitl`` hides its sessions; tests that must act on the service or the world while they
run (crash the service, watch the driver host, add an agent) build the same stack here:
a listening service session, a connecting world session, the service and the world each
in its own thread. Everything is torn down (and every Bus closed) at the end of the test.
"""

from __future__ import annotations

import csv
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from groundstation.drivers.sitl_runner import SimRunner

from groundstation.app.run import peer_settings, service_settings
from groundstation.bus import Bus
from groundstation.config import Config
from groundstation.service.service import Service
from groundstation.wire.protocol import Keys


def wait_until(pred: Callable[[], bool], timeout_s: float = 10.0, period_s: float = 0.005) -> bool:
    """Poll ``pred`` until it holds (True) or ``timeout_s`` of wall time passes (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period_s)
    return bool(pred())


@dataclass
class Stack:
    """A running service and SITL world. Start their loops with :meth:`start_service` / :meth:`start_world`."""

    cfg: Config
    svc_bus: Bus
    sim_bus: Bus
    service: Service
    runner: SimRunner
    threads: dict[str, threading.Thread] = field(default_factory=dict)
    errors: list[BaseException] = field(default_factory=list)
    speed: float = 1.0

    def _spawn(self, name: str, fn: Callable[[], None]) -> None:
        def main() -> None:
            try:
                fn()
            except BaseException as exc:  # noqa: BLE001 - surfaced by the fixture's teardown
                self.errors.append(exc)

        th = threading.Thread(target=main, name=name, daemon=True)
        self.threads[name] = th
        th.start()

    def start_service(self) -> None:
        self._spawn("service", lambda: self.service.run(speed=self.speed))

    def start_world(self, steps: int = 100_000, speed: float | None = None) -> None:
        lockstep = self.cfg.service.mode == "lockstep"
        sp = (math.inf if lockstep else self.speed) if speed is None else speed
        if lockstep:
            self._spawn("world", lambda: self.runner.run_lockstep(steps, sp))
        else:
            self._spawn("world", lambda: self.runner.run_realtime(steps, sp))

    def stop_world(self) -> None:
        self.runner.stop_event.set()
        th = self.threads.get("world")
        if th is not None:
            th.join(timeout=10.0)
            assert not th.is_alive(), "the SITL world did not stop"

    def stop_service(self) -> None:
        self.service.stop_event.set()
        th = self.threads.get("service")
        if th is not None:
            th.join(timeout=10.0)
            assert not th.is_alive(), "the service did not stop"

    def close(self) -> None:
        self.runner.stop_event.set()
        self.service.stop_event.set()
        for th in self.threads.values():
            th.join(timeout=10.0)
        try:
            self.runner.close()
        finally:
            self.sim_bus.close()
            self.svc_bus.close()


def build_stack(cfg: Config, speed: float = 1.0, opened: list[Bus] | None = None) -> Stack:
    """Service and world sessions open, the service started, the world taken off; loops not started.

    Every Bus opened is appended to ``opened`` first, so the caller can close it even if this fails.
    """
    opened = [] if opened is None else opened
    keys = Keys(cfg.zenoh.prefix)
    svc_bus = Bus(service_settings(cfg.zenoh), keys, name="service")
    opened.append(svc_bus)
    svc_bus.open()
    t0 = time.monotonic()
    clock: Callable[[], float] = time.monotonic if speed == 1.0 else (lambda: (time.monotonic() - t0) * speed)
    service = Service(cfg, svc_bus, clock=clock)
    service.start()
    sim_bus = Bus(peer_settings(cfg.zenoh), keys, name="sim")
    opened.append(sim_bus)
    sim_bus.open()
    assert sim_bus.wait_for_presence(keys.alive_service(), 10.0), "the world cannot reach the service"
    runner = SimRunner(cfg, sim_bus)
    runner.start()
    assert wait_until(lambda: all(service.agents[a].alive for a in runner.world.vehicles)), \
        "the service did not see the SITL agents"
    return Stack(cfg, svc_bus, sim_bus, service, runner, speed=speed)


# Columns of the run folder's CSV files that come from the service's answer to a tick. The world
# publishes a final tick (tick == steps) after its loop; whether the service answers it before the
# dry run stops it is a race (see the report of the integration tests), so for that one tick these
# cells may be missing (ticks.csv) or hold the shutdown's hold/land (agents.csv) in one of two
# otherwise identical runs.
SERVICE_COLUMNS = {
    "ticks.csv": ("est_x_m", "est_y_m", "est_err_m", "health", "min_info_eig"),
    "agents.csv": ("cmd_vx_mps", "cmd_vy_mps", "cmd_mode"),
}


def _answered(row: dict[str, str]) -> bool:
    return row["cmd_mode"] == "velocity" if "cmd_mode" in row else row["est_x_m"] != ""


def assert_same_run_file(a: Path, b: Path, steps: int) -> None:
    """``a`` and ``b`` (ticks.csv or agents.csv of two runs) are identical, except the service's cells
    of the final tick ``steps`` when the service answered that tick in only one of the runs."""
    with a.open(newline="") as fa, b.open(newline="") as fb:
        ra, rb = list(csv.DictReader(fa)), list(csv.DictReader(fb))
    assert len(ra) == len(rb), (a.name, len(ra), len(rb))
    racy = SERVICE_COLUMNS[a.name]
    for x, y in zip(ra, rb, strict=True):
        if int(x["tick"]) == steps and not (_answered(x) and _answered(y)):
            x = {k: v for k, v in x.items() if k not in racy}
            y = {k: v for k, v in y.items() if k not in racy}
        assert x == y, (a.name, x, y)
