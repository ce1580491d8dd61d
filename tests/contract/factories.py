"""Driver factories of the contract suite (``test_driver_contract.py``; fixtures in ``conftest.py``).

Every driver the project ships must pass the same suite. A **factory** builds, for ``n``
vehicles, a link and its vehicles (declared, *not* opened: no I/O yet) plus a :class:`Harness`,
which is whatever stands in for the vehicles and knows the truth about them: the SITL world
now; later a Tello SDK or MAVLink vehicle emulator on ``127.0.0.1``. The harness also carries
the timing tolerances of *that* driver, so that a real link (an emulator on the wall clock, a
vehicle that takes a second to answer) is judged by its own windows and not by fixed ones.

To add a driver: write ``def my_factory(n, sink, land_after_s) -> Rig`` whose harness starts the
emulator (on 127.0.0.1 only; stopped in ``close``), and add it to :data:`SHIPPED`. A harness on
the wall clock sets ``realtime = True``: its ``step`` / ``advance`` sleep, ``clock`` is
``time.monotonic`` (the host clock its link is given) and ``run_blocking`` just calls.

The SITL factories (:data:`SITL_SHAPES`): ``sitl`` (velocity set-points, like PX4 offboard),
``sitl_lagged`` (a 0.2 s velocity response and a timed climb), ``sitl_body`` (``control =
"body_rate"``: body-frame forward/left/up and a yaw rate, like a Tello's ``rc``; a timed climb) and
``sitl_ned`` (the vehicle's native frame is a rotated NED frame whose origin is off the world's, 0.3 m
up included, and the agent's frame describes it).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import numpy as np

from contract.framed import FramedVehicle, Recorder
from groundstation.core.frames import FrameParams, VehicleFrame
from groundstation.core.target import TargetParams
from groundstation.drivers.base import Link, LinkContext, TelemetrySink, Vehicle, VehicleLimits
from groundstation.drivers.sitl import SitlLink, SitlLinkOptions, SitlVehicleOptions
from groundstation.sitl.world import SimVehicle, SimWorld

Vec3 = tuple[float, float, float]
T = TypeVar("T")

FACTORIES_ENV = "GS_CONTRACT_FACTORIES"
"""The environment variable choosing the factories the suite runs against (see ``conftest.py``)."""


class Harness(Protocol):
    """What stands in for the vehicles of one factory, and how closely they must follow the contract.

    Times are on the host clock (:meth:`clock`, the clock the link's ``LinkContext`` is given) [s];
    positions in the world frame (x east, y north, z up) [m]; yaws counter-clockwise from east [rad].
    """

    name: str
    target_ids: tuple[str, ...]
    """The targets the vehicles' range sensors measure."""
    frames: dict[str, VehicleFrame]
    """Each vehicle's configured frame (``[[agents]] frame``): its native frame -> world, as the host maps it."""
    realtime: bool
    """True when time passes by itself (an emulator on the wall clock); False when only :meth:`step` moves it."""
    step_s: float
    """The time one :meth:`step` advances [s]."""
    settle_s: float
    """The longest a take-off or a landing may take [s]."""
    response_s: float
    """How long the vehicle's velocity takes to reach a new set-point (within 5 %) [s]."""
    turn_s: float
    """The longest a turn to any commanded heading takes [s]."""
    command_latency_s: float
    """The longest from a command call, or a passed deadline, to the vehicle acting on it [s]."""
    pos_tol_m: float
    """How closely world odometry and truth agree [m]."""
    yaw_tol_rad: float
    """How closely world yaw and truth (or a reached set-point) agree [rad]."""
    stamp_tol_s: float
    """How much older than the host clock at the push a pushed measurement's stamp may be [s]."""
    call_s: float
    """The wall time a call that must not block (command, hold, status, land) may take [s]."""
    lifecycle_timeout_s: float
    """The ``timeout_s`` the suite gives connect / preflight / arm / take-off [s]."""

    def clock(self) -> float:
        """The host clock [s] (simulated for SITL, ``time.monotonic`` for an emulator)."""
        ...

    def step(self) -> None:
        """Advance the vehicles by ``step_s`` (simulated time; real time for an emulator)."""
        ...

    def advance(self, seconds: float, each: Callable[[], None] | None = None) -> None:
        """Advance by ``seconds`` in steps, calling ``each()`` before every step (the host loop, a command)."""
        ...

    def run_blocking(self, fn: Callable[[], T], timeout_s: float, each: Callable[[], None] | None = None) -> T:
        """Run a lifecycle call that may wait for the vehicle while time goes on; its result or its exception.
        ``each()`` is called every step meanwhile (to watch the vehicles)."""
        ...

    def truth_position(self, agent_id: str) -> Vec3 | None:
        """Where the vehicle really is [m, world], if the harness knows."""
        ...

    def truth_yaw(self, agent_id: str) -> float | None:
        """Where the vehicle really points [rad, world, counter-clockwise from east], if known."""
        ...

    def truth_range(self, agent_id: str, target_id: str) -> float | None:
        """The true distance the vehicle's sensor should measure to the target [m], if known."""
        ...

    def unreachable(self, sink: TelemetrySink, land_after_s: float) -> tuple[Link, Vehicle]:
        """A link and a vehicle on it that does not exist / never answers (its ``connect`` must raise)."""
        ...

    def close(self) -> None:
        """Stop whatever the harness started."""
        ...


@dataclass
class Rig:
    """What a factory builds: a link (not opened), its vehicles (declared), the harness, the vehicles' limits."""

    link: Link
    vehicles: list[Vehicle]
    harness: Harness
    limits: VehicleLimits

    def close(self) -> None:
        try:
            self.link.close()
        finally:
            self.harness.close()


Factory = Callable[[int, TelemetrySink, float], Rig]
"""``factory(n, sink, land_after_s)``: a :class:`Rig` of ``n`` vehicles whose link pushes telemetry into
``sink`` and whose watchdog lands a vehicle ``land_after_s`` after a command's deadline (or its take-off)."""

LIMITS = VehicleLimits(max_axis_speed_mps=1.0, max_horizontal_speed_mps=1.2, max_vertical_speed_mps=0.5,
                       max_yaw_rate_rad_s=math.radians(90.0))
"""The SITL vehicles' last-line limits: tighter than the simulated airframe's own 5 m/s, so that it is the
driver's clamp the suite sees."""

TARGETS = {"t1": TargetParams(initial_m=(1.0, -1.0), jumps_enabled=False),
           "t2": TargetParams(initial_m=(-6.0, 9.0), jumps_enabled=False)}


# --------------------------------------------------------------------------- SITL


@dataclass
class SitlHarness:
    """The SITL world: vehicles ``v0 .. v{n-1}`` on the ground 3 m apart (heading north), two targets.

    Simulated time: nothing moves between :meth:`step` calls; :meth:`run_blocking` steps the world
    at ``pace`` times real time while a lifecycle call waits for it.
    """

    n: int
    name: str = "sitl"
    response_lag_s: float = 0.0
    native: FrameParams = field(default_factory=FrameParams)
    body_rate: bool = False
    takeoff_s: float = 0.0
    pace: float = 50.0
    realtime: bool = False
    target_ids: tuple[str, ...] = tuple(TARGETS)

    def __post_init__(self) -> None:
        self.world = SimWorld(
            dt_s=0.1,
            vehicles={f"v{i}": SimVehicle(f"v{i}", np.array([3.0 * i, 2.0, 0.0]), response_lag_s=self.response_lag_s)
                      for i in range(self.n)},
            targets=dict(TARGETS), seed=0, substeps=10)
        self.frames = {aid: VehicleFrame(self.native) for aid in self.world.vehicles}
        lagged = self.response_lag_s > 0
        self.step_s = self.world.dt_s
        self.settle_s = 6.0 + self.takeoff_s + (1.0 if lagged else 0.0)
        self.response_s = max(5.0 * self.response_lag_s, self.step_s)
        self.turn_s = 4.0 if self.body_rate else self.step_s
        self.command_latency_s = self.step_s
        self.pos_tol_m = 1e-6
        self.yaw_tol_rad = 0.02 if self.body_rate else 1e-6
        self.stamp_tol_s = 1e-9
        self.call_s = 0.2
        self.lifecycle_timeout_s = 5.0
        self._locks: list[Any] = []

    def attach(self, link: SitlLink) -> None:
        """Step the physics under ``link``'s lock (the vehicles' calls change the simulated autopilot under it)."""
        self._locks.append(link.lock)

    def clock(self) -> float:
        return self.world.t_s

    def step(self) -> None:
        for lk in self._locks:
            lk.acquire()
        try:
            self.world.advance()
        finally:
            for lk in reversed(self._locks):
                lk.release()
        self.world.notify_tick()  # the links push this tick's telemetry

    def advance(self, seconds: float, each: Callable[[], None] | None = None) -> None:
        for _ in range(max(1, math.ceil(seconds / self.step_s - 1e-9))):
            if each is not None:
                each()
            self.step()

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
        th.join(0.02)
        deadline = time.monotonic() + timeout_s + 2.0
        while th.is_alive() and time.monotonic() < deadline:
            if each is not None:
                each()
            self.step()
            th.join(self.step_s / self.pace)
        th.join(max(0.0, deadline - time.monotonic()))
        if th.is_alive():
            raise TimeoutError(f"{self.name}: a lifecycle call did not return within {timeout_s + 2.0:.1f} s")
        if err:
            raise err[0]
        return out[0]

    def truth_position(self, agent_id: str) -> Vec3 | None:
        p = self.world.vehicles[agent_id].position_m
        return float(p[0]), float(p[1]), float(p[2])

    def truth_yaw(self, agent_id: str) -> float | None:
        return float(self.world.vehicles[agent_id].yaw_rad)

    def truth_range(self, agent_id: str, target_id: str) -> float | None:
        p = self.world.vehicles[agent_id].position_m[:2]
        return float(np.linalg.norm(p - self.world.targets[target_id].position_m))

    def unreachable(self, sink: TelemetrySink, land_after_s: float) -> tuple[Link, Vehicle]:
        ctx = LinkContext(clock=self.clock, sink=sink, land_after_s=land_after_s,
                          resources={"sitl_world": self.world})
        link = SitlLink("sitl://", SitlLinkOptions(), ctx)
        return link, link.add_vehicle("ghost", SitlVehicleOptions(name="no-such-vehicle"), LIMITS)

    def close(self) -> None:
        pass


def sitl_rig(n: int, sink: TelemetrySink, land_after_s: float, *, name: str, control: str = "velocity",
             response_lag_s: float = 0.0, takeoff_s: float = 0.0, native: FrameParams | None = None,
             link_cls: type[SitlLink] = SitlLink) -> Rig:
    """``n`` SITL vehicles on one ``sitl://`` link of class ``link_cls`` (the mutants swap it)."""
    native = native or FrameParams()
    h = SitlHarness(n, name=name, response_lag_s=response_lag_s, native=native, body_rate=control == "body_rate",
                    takeoff_s=takeoff_s)
    ctx = LinkContext(clock=h.clock, sink=sink, land_after_s=land_after_s, resources={"sitl_world": h.world})
    link = link_cls("sitl://", SitlLinkOptions(control=control, takeoff_s=takeoff_s), ctx)
    vehicles = [link.add_vehicle(aid, SitlVehicleOptions(native_frame=native), LIMITS) for aid in h.world.vehicles]
    h.attach(link)
    return Rig(link, vehicles, h, LIMITS)


NED_FRAME = FrameParams(origin_m=(12.0, -7.0, 0.3), yaw_rad=0.4, convention="ned")
"""``sitl_ned``: a PX4-like local NED frame whose origin (home) is 12 m east, 7 m south and 0.3 m above the
world origin, turned 0.4 rad."""

SITL_SHAPES: dict[str, dict[str, Any]] = {
    "sitl": {},  # velocity and heading set-points, like PX4 offboard; instant take-off
    "sitl_lagged": {"response_lag_s": 0.2, "takeoff_s": 1.0},  # a 0.2 s velocity lag and a 1 s climb
    "sitl_body": {"control": "body_rate", "takeoff_s": 1.0},  # Tello-like rc: body frame, yaw rate, current heading
    "sitl_ned": {"native": NED_FRAME},  # native NED frame (offset, turned); the agent's frame configured to match
}
"""The keyword arguments of :func:`sitl_rig` for each shipped SITL factory (the mutants reuse them)."""


def sitl_factory(shape: str, link_cls: type[SitlLink] = SitlLink) -> Factory:
    """The factory of SITL rigs shaped as ``SITL_SHAPES[shape]``, on links of class ``link_cls``."""

    def factory(n: int, sink: TelemetrySink, land_after_s: float) -> Rig:
        return sitl_rig(n, sink, land_after_s, name=shape if link_cls is SitlLink else f"{shape}+{link_cls.__name__}",
                        link_cls=link_cls, **SITL_SHAPES[shape])

    return factory


SHIPPED: dict[str, Factory] = {
    **{shape: sitl_factory(shape) for shape in SITL_SHAPES},
    # "tello": tello_emulator_factory,      (later: a Tello SDK emulator on 127.0.0.1, realtime)
    # "mavlink": mavlink_emulator_factory,  (later: a MAVLink vehicle emulator on 127.0.0.1, realtime)
}
"""The drivers the project ships: each must pass every contract test."""


LAND_AFTER_S = 3.0
"""The link watchdog's ``land_after_s`` in the driver-alone part (the host part uses its own)."""


@dataclass
class Env:
    """A rig and the suite's world-frame view of it: the recorder its link pushes into, one FramedVehicle each."""

    rig: Rig
    recorder: Recorder
    framed: list[FramedVehicle]

    @property
    def h(self) -> Harness:
        return self.rig.harness

    @property
    def link(self) -> Link:
        return self.rig.link

    @property
    def vehicles(self) -> list[Vehicle]:
        return self.rig.vehicles


def make_env(factory: Factory, n: int, land_after_s: float) -> Env:
    """``factory``'s rig of ``n`` vehicles pushing into a :class:`Recorder` (stamped on the link's clock)."""
    recorder = Recorder(clock=lambda: float("nan"))
    rig = factory(n, recorder, land_after_s)
    recorder.clock = rig.link.context.clock
    h = rig.harness
    framed = [FramedVehicle(v, h.frames[v.agent_id], recorder, rig.link.context.clock) for v in rig.vehicles]
    return Env(rig, recorder, framed)


def wait_until(pred: Callable[[], bool], timeout_s: float = 10.0, period_s: float = 0.005) -> bool:
    """Poll ``pred`` until it holds (True) or ``timeout_s`` of wall time passes (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        if period_s > 0:
            time.sleep(period_s)
    return bool(pred())
