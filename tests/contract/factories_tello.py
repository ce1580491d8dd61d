"""The ``tello`` contract factory: the Tello driver (``drivers/tello.py``, djitellopy inside) against the
Tello emulator (``sitl/tello_emulator.py``) on loopback, in real time.

Vehicles ``v0 .. v{n-1}`` answer from 127.0.0.2, 127.0.0.3, ... on a free command port, start on the
ground 3 m apart heading north (world yaw pi/2); each agent's frame is its take-off pose (origin where it
stands, yaw its heading), as a real Tello's config would say. djitellopy's local ports are process-wide:
the first rig of a process picks two free ones and every later rig reuses them (:func:`process_ports`).

A Tello has no range sensor: the emulator stands one in (``range_targets``: ``rng_<id>:<cm>`` state fields,
not a Tello's) to the two fixed targets of ``factories.TARGETS``, so that the suite's range checks run through
the driver. Dead reckoning
from a velocity quantised to 0.1 m/s and a yaw to 1 deg sets ``pos_tol_m`` and ``yaw_tol_rad``.

Each step ends once every vehicle's odometry of a fresh state packet is in (:meth:`TelloHarness._end_step`, a
:class:`PushClock` in front of the suite's sink): the suite measures a velocity from the latest odometry at two
step ends, and at 10 Hz a packet's phase would otherwise move that by up to 16 % (the speed checks at 2 % and
5 % failed by it under load).

Not in ``factories.SHIPPED`` (issue 7): all 58 checks pass, in 234 s of wall time in one process on this 2-core
machine, over the suite's time budget; ``GS_CONTRACT_FACTORIES=tello`` selects it (``conftest.OPT_IN``), and
``test_tello_contract.py`` runs it in the default run in 10 subprocesses at once (about 32 s).
Where the time goes in one process: the suite's own real-time windows
(most checks take off first, about 1 s here; the two watchdog checks wait ``land_after_s`` 3 s plus the landing,
about 9.5 s each; the four headings 8.2 s each; the yaw set-points 5.6 s each). Before this factory's changes:
56 of 58 in 280 s (the 100 ms reply polls of djitellopy on every acknowledged command, a 0.8 s emulated take-off to
1.3 m and a rc climb to 1.5 m; the speed checks failed on the state's whole-dm/s velocity, fixed by the driver's
velocity estimate, and on the packets' phase, fixed by the step alignment).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from contract.factories import LIMITS, TARGETS, Rig, Vec3
from groundstation.core.frames import FrameParams, VehicleFrame
from groundstation.drivers.base import Link, LinkContext, TelemetrySink, Vehicle
from groundstation.drivers.tello import TelloLink, TelloLinkOptions, TelloVehicleOptions, bound_ports
from groundstation.sitl.tello_emulator import TelloEmulator, TelloEmulatorOptions, free_udp_port
from groundstation.sitl.world import SimVehicle

T = TypeVar("T")

_PORTS: list[int] = []


def process_ports() -> tuple[int, int]:
    """(local command port, state port) for djitellopy in this process: the bound ones, or two free ones."""
    b = bound_ports()
    if b is not None:
        return b
    if not _PORTS:
        _PORTS.extend((free_udp_port(), free_udp_port()))
    return _PORTS[0], _PORTS[1]


EMULATOR_TAKEOFF_S = 0.4
"""The emulated ``takeoff`` climb [s] (a real Tello's is about 4 s; the emulator's ``takeoff_s`` option): the
suite's waits stay short (almost every check takes off first), and a take-off ends well within the suite's
``land_after_s`` (3 s), which its take-off watchdog test needs."""
EMULATOR_TAKEOFF_HEIGHT_M = 1.4
"""Where the emulated ``takeoff`` climbs to [m] (a real Tello: about 0.8 m); the driver climbs the rest with rc
(0.1 m to the suite's 1.5 m, 1.1 m to its 2.5 m): a short climb, still through the driver's rc climb."""


STATE_ARRIVAL_S = 0.15
"""A step waits at most this long after the emulator sent a state string for every vehicle's odometry of it [s]
(loopback delivery, djitellopy's receive thread, the link's 5 ms poll: a few ms unloaded; 0.08 s was once too
short at load 12 with the suite in 10 processes, and the step saw no new odometry). Only a late state waits it."""


class PushClock:
    """A telemetry sink in front of the suite's: forwards everything and notes when each agent's odometry was
    last pushed [s, time.monotonic()], so that the harness can end a step once a state's odometry is in."""

    def __init__(self, inner: TelemetrySink) -> None:
        self.inner = inner
        self.last_push: dict[str, float] = {}

    def odometry(self, agent_id: str, odom: Any) -> None:
        self.inner.odometry(agent_id, odom)
        self.last_push[agent_id] = time.monotonic()

    def ranges(self, agent_id: str, readings: Any) -> None:
        self.inner.ranges(agent_id, readings)

    def status(self, agent_id: str, status: Any) -> None:
        self.inner.status(agent_id, status)


@dataclass
class TelloHarness:
    """``n`` emulated Tellos on the wall clock."""

    n: int
    name: str = "tello"
    realtime: bool = True
    target_ids: tuple[str, ...] = tuple(TARGETS)
    emulator_options: dict[str, Any] = field(default_factory=dict)
    pushes: PushClock = field(default_factory=lambda: PushClock(_NoSink()))

    def __post_init__(self) -> None:
        self.local_port, self.state_port = process_ports()
        self.command_port = free_udp_port("127.0.0.2")
        self.start_m = {f"v{i}": (3.0 * i, 2.0, 0.0) for i in range(self.n)}
        drones = {aid: (f"127.0.0.{i + 2}", SimVehicle(aid, np.array(p), yaw_rad=math.pi / 2))
                  for i, (aid, p) in enumerate(self.start_m.items())}
        self.ips = {aid: ip for aid, (ip, _) in drones.items()}
        self.targets = {tid: (float(p.initial_m[0]), float(p.initial_m[1])) for tid, p in TARGETS.items()}
        opts = {"command_port": self.command_port, "state_port": self.state_port, "takeoff_s": EMULATOR_TAKEOFF_S,
                "takeoff_height_m": EMULATOR_TAKEOFF_HEIGHT_M,
                "range_targets": tuple((tid, x, y) for tid, (x, y) in self.targets.items()), **self.emulator_options}
        self.emulator = TelloEmulator(drones, TelloEmulatorOptions(**opts))
        self.emulator.start()
        self.frames = {aid: VehicleFrame(FrameParams(origin_m=p, yaw_rad=math.pi / 2))
                       for aid, p in self.start_m.items()}
        self.step_s = 0.2  # two state packets (10 Hz) per step: every step sees the odometry move
        self.settle_s = 4.5
        self.response_s = 0.6
        self.turn_s = 3.0
        self.command_latency_s = 0.15
        self.pos_tol_m = 0.2
        self.yaw_tol_rad = 0.06
        # a state's odometry is stamped on arrival and pushed after the link's 5 ms poll: a few ms, but 48 ms was
        # seen once at load 8 with the suite in 10 processes; under a state period (0.1 s), so a push stamped
        # with the previous packet's time still fails
        self.stamp_tol_s = 0.08
        self.call_s = 0.2
        self.lifecycle_timeout_s = 5.0

    def link_options(self) -> TelloLinkOptions:
        return TelloLinkOptions(command_port=self.command_port, local_command_port=self.local_port,
                                state_port=self.state_port)

    def clock(self) -> float:
        return time.monotonic()

    def _end_step(self, t_nominal: float) -> None:
        """End a step just after a state packet: sleep to ``t_nominal`` less half a state period, then until the
        emulator has sent its next state string, then ``STATE_ARRIVAL_S`` more (its delivery and the link's 5 ms
        poll). Every step then ends the same time after a state, so a velocity measured from the latest odometry
        at two step ends is not off by the packets' phase (up to a 10 Hz period: 16 % over 0.6 s). Before any
        state is sent (not connected), a plain sleep to ``t_nominal``."""
        state_period = 1.0 / self.emulator.options.state_hz
        time.sleep(max(0.0, t_nominal - 0.5 * state_period - time.monotonic()))
        sent = next(iter(self.emulator.drones.values())).state_sent_t  # one thread sends every drone's state
        t_from = time.monotonic()
        deadline = t_from + 1.5 * state_period
        while time.monotonic() < deadline:
            if sent and sent[-1] >= t_from:
                t_sent = sent[-1]
                # then every vehicle sent this state has pushed its odometry (bounded: a silent one), its first one
                # after connect included (waiting only on those that had pushed before missed it at load 15)
                until = t_sent + STATE_ARRIVAL_S
                expect = [aid for aid, d in self.emulator.drones.items()
                          if d.state_sent_t and d.state_sent_t[-1] >= t_from]
                while time.monotonic() < until and any(self.pushes.last_push.get(aid, -math.inf) < t_sent
                                                       for aid in expect):
                    time.sleep(0.001)
                return
            time.sleep(0.002)
        time.sleep(max(0.0, t_nominal - time.monotonic()))

    def step(self) -> None:
        self._end_step(time.monotonic() + self.step_s)

    def advance(self, seconds: float, each: Callable[[], None] | None = None) -> None:
        """Whole steps, as the SITL harness: ``ceil(seconds / step_s)`` of them, ``each()`` before every one; each
        step ends just after a state packet (:meth:`_end_step`)."""
        t = time.monotonic()
        for _ in range(max(1, math.ceil(seconds / self.step_s - 1e-9))):
            if each is not None:
                each()
            t += self.step_s
            self._end_step(t)

    def run_blocking(self, fn: Callable[[], T], timeout_s: float, each: Callable[[], None] | None = None) -> T:
        out: list[Any] = []
        err: list[BaseException] = []

        def main() -> None:
            try:
                out.append(fn())
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
                err.append(exc)

        th = threading.Thread(target=main, name="contract-blocking", daemon=True)
        th.start()
        deadline = time.monotonic() + timeout_s + 2.0
        while th.is_alive() and time.monotonic() < deadline:
            if each is not None:
                each()
            th.join(self.step_s)
        if th.is_alive():
            raise TimeoutError(f"{self.name}: a lifecycle call did not return within {timeout_s + 2.0:.1f} s")
        if err:
            raise err[0]
        return out[0]

    def truth_position(self, agent_id: str) -> Vec3 | None:
        x, y, z, _ = self.emulator.truth(agent_id)
        return x, y, z

    def truth_yaw(self, agent_id: str) -> float | None:
        return self.emulator.truth(agent_id)[3]

    def truth_range(self, agent_id: str, target_id: str) -> float | None:
        x, y, _, _ = self.emulator.truth(agent_id)
        tx, ty = self.targets[target_id]
        return math.hypot(x - tx, y - ty)

    def unreachable(self, sink: TelemetrySink, land_after_s: float) -> tuple[Link, Vehicle]:
        ctx = LinkContext(clock=self.clock, sink=sink, land_after_s=land_after_s)
        link = TelloLink("tello://127.0.0.99", self.link_options(), ctx)  # nobody answers there
        return link, link.add_vehicle("ghost", TelloVehicleOptions(), LIMITS)

    def close(self) -> None:
        self.emulator.close()


class _NoSink:
    def odometry(self, agent_id: str, odom: Any) -> None:
        pass

    def ranges(self, agent_id: str, readings: Any) -> None:
        pass

    def status(self, agent_id: str, status: Any) -> None:
        pass


def tello_factory(n: int, sink: TelemetrySink, land_after_s: float) -> Rig:
    """``n`` emulated Tellos on one ``tello://`` link (each vehicle's ``ip`` its own 127.0.0.x)."""
    h = TelloHarness(n)
    h.pushes = PushClock(sink)
    ctx = LinkContext(clock=h.clock, sink=h.pushes, land_after_s=land_after_s)
    link = TelloLink("tello://127.0.0.2", h.link_options(), ctx)
    vehicles = [link.add_vehicle(aid, TelloVehicleOptions(ip=ip), LIMITS) for aid, ip in h.ips.items()]
    return Rig(link, vehicles, h, LIMITS)
