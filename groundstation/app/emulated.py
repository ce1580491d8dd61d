"""Dry runs through the real drivers: ``groundstation --sitl --driver tello|mavlink|px4|ardupilot``.

:func:`prepare` rewrites a config so that its ``sitl://`` agents (all of them, or the ones named)
are flown by a real driver over loopback UDP instead of the SITL link, and returns an
:class:`Emulation` that starts the emulators answering for them:

- ``tello``: the Tello driver (``drivers/tello.py``, djitellopy inside) against
  :class:`~groundstation.sitl.tello_emulator.TelloEmulator`, each drone on its own loopback address
  (127.0.0.2, 127.0.0.3, ...) on one free UDP command port; djitellopy's process-wide local ports are
  two free ones (or the ones already bound in this process). Each agent's ``frame`` is its take-off
  pose: origin at its initial position, heading north (``yaw_rad = pi/2``), ``enu``.
- ``mavlink``: the pymavlink driver (``drivers/mavlink.py``) on one ``mavlink+udpin://127.0.0.1:<free
  port>`` link against :class:`~groundstation.sitl.mavlink_emulator.MavlinkEmulator` (PX4-like, system
  ids 1, 2, ...); each agent's ``frame`` is its local NED frame with home at its initial position.
- ``px4``: the MAVSDK driver (``drivers/px4_mavsdk.py``) on one ``px4+mavsdk://udpin://127.0.0.1:<free port>``
  link against the same MAVLink emulator; where it cannot load (no ``px4`` extra), :func:`prepare` refuses
  with a clear message.
- ``ardupilot``: the pymavlink driver's ArduPilot path (``drivers/ardupilot.py``, GUIDED) as ``mavlink``,
  against the emulator's ArduCopter personality (``sitl/ardupilot_emulator.py``) with the recommended
  failsafe parameters (``drivers/ardupilot_params.py``); each vehicle insists on ``autopilot = "ardupilot"``.

The world. The SITL world (:class:`~groundstation.sitl.world.SimWorld` of the rewritten config) keeps the
targets (stepped by the SITL runner in real time) and the agents left on ``sitl://`` (a mixed team). The
emulated vehicles are :class:`~groundstation.sitl.world.SimVehicle` objects the emulators step
themselves on the wall clock; they are not in the world's vehicle table (the world would step them a
second time), but :meth:`Emulation.truth_agents` adds their true positions to the world's ``truth``, so
the run is scored on true positions exactly as a plain dry run.

Ranges (what stands for a range sensor to the simulated target):

- MAVLink (both drivers): the emulator's DISTANCE_SENSOR to the agent's team target in the same world (its
  targets are the world's), read by the driver (``range_target``) as a UWB module reporting through the
  autopilot would be: whole centimetres, no noise or dropout (``--range-noise`` and ``--dropout`` do not apply).
- Tello: a Tello has no range sensor and its SDK carries none. An **external range source** on the bus
  (:class:`TelloRangeSource`) stands for a range module beside the drone (a UWB tag with its own radio,
  as a real set-up would have): once per world tick it publishes ``<prefix>/agent/<id>/range/<target>``
  with the horizontal distance from the emulated drone's true position to its team's target, stamped on
  the host clock (the clock the driver stamps odometry on) and with the world's tick, with
  ``sim.range_noise_m`` and ``sim.dropout_probability``, while the drone is flying. It never goes through
  the driver: the driver is exactly what a real Tello flight runs.

Speeds. The paper's scenario circles at about 2.6 m/s (radius 2 m, 0.131 rad per 0.1 s tick). The emulated
Tellos are given rc 100 = 5 m/s (``mps_per_rc_unit = 0.05`` on both the driver and the emulator) and the
SITL vehicles' speed limit (``sim.max_axis_speed_mps``), else they could not fly the scenario at all (the
emulator's default, 1 m/s, is a plain Tello's normal-mode figure); their response lag stays the emulator's
Tello-like 0.15 s.

Camera ranges (``ranging = "vision"``, ``--ranging vision``, Tello only): instead of the external range source,
each emulated Tello is given a video frame source, its :class:`~groundstation.sitl.camera.CameraView` of the SITL
world (the targets' marker bodies of the ``[ranging]`` table, by default the 0.28 m cube of
``groundstation.vision.markers.default_layout`` on the agent's team target, rendered from the emulated drone's
true pose with the Tello's nominal camera), and streams it as H.264 after ``streamon``; a
:class:`~groundstation.app.vision_ranges.VisionRangeSource` per agent asks its drone for the video (``port``,
``setfps``, ``streamon``: the emulators answer as SDK 3.0 Tellos), decodes it with djitellopy, ranges the markers
and publishes the ranges on the bus, stamped with the frames' capture times. No marker in view: no range.

Position: a Tello dead-reckons (its default); with ``mocap`` (``--mocap``) a :class:`MocapBridge` publishes the
emulated drones' true poses as a motion-capture system would, and the driver flies on them.

Clock: the host clock (the links', the range source's, the bridge's) is the wall clock, as on hardware; the
world runs in real time beside it.

Everything is on loopback: the emulators refuse other addresses, and the links' URIs are 127.0.0.x. (djitellopy
binds its two local sockets on all interfaces, ``0.0.0.0``: its own choice, which ``drivers/tello.py`` documents.)
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from groundstation.config import AgentConfig, Config, ConfigError, LinkConfig
from groundstation.core.frames import FrameParams
from groundstation.drivers.ardupilot_params import RECOMMENDED as ARDUPILOT_RECOMMENDED
from groundstation.drivers.base import VehicleLimits

log = logging.getLogger("groundstation.app.emulated")

DRIVERS: tuple[str, ...] = ("sitl", "tello", "mavlink", "px4", "ardupilot")
"""What ``--driver`` takes: ``sitl`` (the SITL link, the default), or a real driver against emulators."""
RANGING: tuple[str, ...] = ("sensor", "vision")
"""What ``--ranging`` takes: ``sensor`` (the external range source, the default) or ``vision`` (camera ranges)."""
PX4_SCHEME = "px4+mavsdk"
TELLO_MPS_PER_RC_UNIT = 0.05
"""rc 100 = 5 m/s for the emulated Tellos (see the module docstring: the scenario needs about 2.6 m/s)."""
VISION_SEARCH_YAW_RATE_RAD_S = 1.2
"""``service.search_yaw_rate_rad_s`` of a ``--ranging vision`` dry run whose config sets none [rad/s]: a full turn
in about 5 s (below the Tello driver's 90 deg/s yaw-rate limit), the +-35 deg field of view passing a marker in
about 1 s (15 frames at 15 fps)."""
VISION_YAW_HEADROOM = 0.85
"""With ``--ranging vision`` the formation turns (``omega`` + the excitation boost) at most this share of a Tello's
yaw-rate limit (``VehicleLimits.max_yaw_rate_rad_s``): the heading needs the rest to catch up with it."""
TELLO_IP_BASE = 2
"""The first emulated Tello answers from 127.0.0.<TELLO_IP_BASE>, the next from the address after it."""
CAPTURE_LOG = 30 * 3600
"""Frames' capture records kept per camera (an hour at 30 fps)."""
START_YAW_RAD = math.pi / 2
"""Every emulated vehicle stands heading north (world yaw, counter-clockwise from east) [rad]."""
TELLO_COMMAND_LATENCY_S = 0.04
"""From a tick's ranges to its command acting on an emulated Tello [s], the sum of its parts on loopback: the
service's step and the bus hop (a few ms), the wait for the driver's next rc (20 Hz: 25 ms on average), UDP and the
emulator's 100 Hz physics step (5 ms on average); not measured end to end (docs/drivers/tello.md)."""
TELLO_RESPONSE_LAG_S = 0.15
"""The emulated Tello's velocity response time constant [s] (``TelloEmulatorOptions.response_lag_s``)."""
HORIZON_MARGIN_S = 0.01
"""The command latency stays this much below one tick (the config refuses ``command_latency_s >= dt_s``)."""


def tello_lag_compensation(controller: Any, dt_s: float) -> Any:
    """The controller of an all-Tello ``--driver tello`` dry run whose config does not choose the predictive DASC
    itself: the predictive DASC (docs/architecture.md: the target aimed at where it will be, its estimated velocity
    fed forward) with ``lag_from_velocity``, each agent predicted over the emulated Tellos' command latency by its
    last command and over their 0.15 s response lag by its measured velocity (the exact Smith predictor of a
    first-order lag). A config with ``controller.predictive = true`` keeps its own. ``controller``: the config's
    ``DascParams``; ``dt_s``: one tick [s]."""
    c = controller
    if c.predictive:
        return c
    latency = min(TELLO_COMMAND_LATENCY_S, max(0.0, dt_s - HORIZON_MARGIN_S))
    return dataclasses.replace(c, predictive=True, command_latency_s=round(latency, 6),
                               response_lag_s=TELLO_RESPONSE_LAG_S, lag_from_velocity=True)


def px4_unavailable() -> str | None:
    """Why the MAVSDK driver (scheme ``px4+mavsdk``) cannot fly here (not registered, or its module or ``mavsdk``
    does not load), or None when it can."""
    from groundstation.drivers.registry import link_class

    try:
        link_class(f"{PX4_SCHEME}://udpin://127.0.0.1:14540")
    except ConfigError as exc:
        return str(exc)
    return None


def px4_available() -> bool:
    """Whether the MAVSDK driver (scheme ``px4+mavsdk``) is registered and loads (the ``px4`` extra installed)."""
    return px4_unavailable() is None


def _free_udp_port(ip: str) -> int:
    from groundstation.sitl.tello_emulator import free_udp_port

    return free_udp_port(ip)


@dataclass
class TelloRangeSource:
    """An external range source on the bus for emulated Tellos (see the module docstring).

    agents: agent id -> its team's target id. position_of: agent id -> (x, y, z, flying) true [m, world].
    clock: the host clock [s] (the readings' ``t``: the clock the driver stamps odometry on).
    Call :meth:`on_tick` once per world tick, from the world's thread.
    """

    bus: Any
    world: Any
    agents: dict[str, str]
    position_of: Callable[[str], tuple[float, float, float, bool]]
    clock: Callable[[], float]
    range_noise_m: float = 0.0
    dropout_probability: float = 0.0
    seed: int = 0
    published: int = 0
    _seq: dict[str, int] = field(default_factory=dict)
    _rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng([self.seed, 7_7_7])  # a stream of its own, not the world's

    def on_tick(self) -> None:
        t_s = float(self.clock())
        for aid, tid in self.agents.items():
            x, y, _z, flying = self.position_of(aid)
            tgt = self.world.targets.get(tid)
            if not flying or tgt is None:
                continue
            d = math.hypot(x - float(tgt.position_m[0]), y - float(tgt.position_m[1]))
            noise = float(self._rng.normal(0.0, self.range_noise_m)) if self.range_noise_m > 0 else 0.0
            if self.dropout_probability > 0 and float(self._rng.random()) < self.dropout_probability:
                continue
            key = self.bus.keys.range(aid, tid)
            seq = self._seq.get(key, 0)
            self._seq[key] = seq + 1
            try:
                self.bus.publish("range", key, {"v": 1, "t": t_s, "seq": seq, "range_m": abs(d + noise),
                                                "sigma_m": self.range_noise_m, "tick": int(self.world.tick)})
                self.published += 1
            except Exception:  # a lost reading, never a stopped world
                log.exception("publishing the range of %s failed", aid)


class MocapBridge:
    """A motion-capture bridge for emulated Tellos (``--mocap``): every ``period_s`` it publishes each drone's
    true world pose and velocity, the ``odom`` payload, on ``<prefix>/mocap/<agent>/odom``, stamped on the host
    clock, which the Tello driver flies on (``position_source = "external"``)."""

    def __init__(self, bus: Any, emulation: Emulation, clock: Callable[[], float], period_s: float = 0.02,
                 sigma_m: float = 0.002) -> None:
        from groundstation.drivers.tello import external_pose_key

        self.bus, self.emulation, self.clock = bus, emulation, clock
        self.period_s, self.sigma_m = period_s, sigma_m
        self.keys = {aid: external_pose_key(bus.keys.prefix, aid) for aid in emulation.starts}
        self.published = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mocap-bridge", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)

    def _run(self) -> None:
        seq = 0
        while not self._stop.wait(self.period_s):
            t_s = float(self.clock())
            for aid, key in self.keys.items():
                with self.emulation.lock:
                    v = self.emulation.vehicles[aid]
                    p, vel, yaw = v.position_m.copy(), v.velocity_mps.copy(), float(v.yaw_rad)
                try:
                    self.bus.publish("odom", key, {"v": 1, "t": t_s, "seq": seq, "x": float(p[0]), "y": float(p[1]),
                                                   "z": float(p[2]), "yaw": yaw, "vx": float(vel[0]),
                                                   "vy": float(vel[1]), "vz": float(vel[2]),
                                                   "pos_sigma_m": self.sigma_m, "pos_source": "mocap"})
                    self.published += 1
                except Exception:  # a lost pose: the driver dead-reckons until the next
                    log.exception("publishing the mocap pose of %s failed", aid)
            seq += 1


@dataclass
class Emulation:
    """The emulators of a driver dry run and what they need; :meth:`start` once the world exists.

    driver: ``tello``, ``mavlink`` or ``px4``. cfg: the rewritten config. starts: each emulated agent's start
    position [m, world], in config order. targets: each one's team target. ports: the loopback UDP ports
    :func:`prepare` chose. ips: each emulated Tello's address. system_ids: each MAVLink vehicle's.
    """

    driver: str
    cfg: Config
    starts: dict[str, tuple[float, float, float]]
    targets: dict[str, str]
    ports: dict[str, int]
    ips: dict[str, str] = field(default_factory=dict)
    system_ids: dict[str, int] = field(default_factory=dict)
    position_source: str = "dead_reckoning"
    """Emulated Tellos: ``dead_reckoning`` (a plain Tello's) or ``mocap`` (a :class:`MocapBridge` publishes the
    true poses and the driver flies on them, ``position_source = "external"``)."""
    emulator_options: dict[str, Any] = field(default_factory=dict)
    """Overrides of the Tello emulator's options (``TelloEmulatorOptions`` fields; experiments and tests)."""
    ranging: str = "sensor"
    """Emulated Tellos' ranges: ``sensor`` (a :class:`TelloRangeSource`) or ``vision`` (camera ranges: a
    :class:`~groundstation.app.vision_ranges.VisionRangeSource` per agent, ``ranging_settings`` their table)."""
    ranging_settings: Any = None
    """The validated ``[ranging]`` table (``groundstation.vision.settings.RangingSettings``) with ``vision``."""
    emulator: Any = None
    range_source: TelloRangeSource | None = None
    vision: dict[str, Any] = field(default_factory=dict)
    """Agent id -> its ``VisionRangeSource`` (``ranging = "vision"``)."""
    captures: dict[str, collections.deque[tuple[float, float]]] = field(default_factory=dict)
    """Agent id -> (capture time [s, host clock], true horizontal distance to its team target [m]) of each frame its
    camera rendered (``ranging = "vision"``): what the published ranges are scored against."""
    mocap: MocapBridge | None = None
    vehicles: dict[str, Any] = field(default_factory=dict)
    lock: threading.RLock = field(default_factory=threading.RLock)
    _closed: bool = False

    def start(self, world: Any, bus: Any, clock: Callable[[], float] = time.monotonic) -> None:
        """Start the emulators for ``world`` (the SITL world of the run: its targets), publishing Tello ranges
        (and mocap poses) on ``bus`` stamped on ``clock`` (the host clock [s]). Raises RuntimeError naming what
        could not start."""
        from groundstation.sitl.world import SimVehicle, SimWorld

        sim = self.cfg.sim
        self.vehicles = {aid: SimVehicle(aid, np.array(p, dtype=float), yaw_rad=START_YAW_RAD,
                                         response_lag_s=sim.response_lag_s, max_axis_speed_mps=sim.max_axis_speed_mps)
                         for aid, p in self.starts.items()}
        try:
            if self.driver == "tello":
                from groundstation.sitl.tello_emulator import TelloEmulator, TelloEmulatorOptions
                from groundstation.wire.tello import RcScale

                vision = self.ranging == "vision"
                extra: dict[str, Any] = {"sdk": "30", "video_fps": self.ranging_settings.video_fps} if vision else {}
                opts = TelloEmulatorOptions(command_port=self.ports["command"], state_port=self.ports["state"],
                                            max_speed_mps=sim.max_axis_speed_mps,
                                            rc_scale=RcScale(mps_per_unit=TELLO_MPS_PER_RC_UNIT),
                                            **{**extra, **self.emulator_options})
                emu = TelloEmulator({aid: (self.ips[aid], v) for aid, v in self.vehicles.items()}, opts,
                                    frame_sources=self._frame_sources(world) if vision else None)
                self.lock = emu.lock
                emu.start()
                self.emulator = emu
                if vision:
                    self._start_vision(bus, clock)
                else:
                    self.range_source = TelloRangeSource(
                        bus, world, dict(self.targets), self._position_flying, clock, sim.range_noise_m,
                        sim.dropout_probability, sim.seed)
                    world.tick_listeners.append(self.range_source.on_tick)
                if self.position_source == "mocap":
                    self.mocap = MocapBridge(bus, self, clock)
                    self.mocap.start()
            else:
                from groundstation.sitl.mavlink_emulator import EmulatedVehicle, MavlinkEmulator

                emu_world = SimWorld(dt_s=world.dt_s, vehicles=self.vehicles, targets={}, seed=sim.seed)
                emu_world.targets = world.targets  # the same targets: DISTANCE_SENSOR ranges the run's target
                # --driver ardupilot: ArduCopters (sitl/ardupilot_emulator.py) with the recommended failsafe values
                personality: dict[str, Any] = {"autopilot": "ardupilot", "params": dict(ARDUPILOT_RECOMMENDED)} \
                    if self.driver == "ardupilot" else {}
                specs = [EmulatedVehicle(aid, self.system_ids[aid], self.ports["link"],
                                         native=FrameParams(origin_m=self.starts[aid], convention="ned"),
                                         range_target=self.targets.get(aid), **personality)
                         for aid in self.vehicles]
                self.emulator = MavlinkEmulator(emu_world, specs).start()
                self.lock = self.emulator.lock
        except OSError as exc:
            self.close()
            raise RuntimeError(f"the {self.driver} emulator could not start on loopback: {exc}") from None

    def _frame_sources(self, world: Any) -> dict[str, Callable[[float], Any]]:
        """Each emulated Tello's camera: what it sees of the world's targets' marker bodies from its true pose."""
        from groundstation.sitl.camera import BodyPose, CameraView, Renderer

        layout = self.ranging_settings.layout
        bodies = {b.target_id: b for b in layout.bodies}

        def scene() -> list[BodyPose]:
            out = []
            for tid, t in list(world.targets.items()):
                b = bodies.get(tid)
                if b is not None:
                    xy = np.asarray(t.position_m, float)
                    out.append(BodyPose(b, (float(xy[0]), float(xy[1]), b.centre_height_m)))
            return out

        def pose_of(aid: str) -> Callable[[], tuple[Any, float]]:
            def pose() -> tuple[Any, float]:
                with self.lock:
                    v = self.vehicles[aid]
                    return np.array(v.position_m, float), float(v.yaw_rad)
            return pose

        def source_of(aid: str) -> Callable[[float], Any]:
            view = CameraView(pose_of(aid), scene, Renderer(dictionary=layout.dictionary))
            tid = self.targets.get(aid)
            log_ = self.captures.setdefault(aid, collections.deque(maxlen=CAPTURE_LOG))

            def frame(now_s: float) -> Any:
                with self.lock:
                    p = self.vehicles[aid].position_m
                    x, y = float(p[0]), float(p[1])
                t = world.targets.get(tid) if tid is not None else None
                if t is not None:
                    log_.append((float(now_s), math.hypot(x - float(t.position_m[0]), y - float(t.position_m[1]))))
                return view.frame(now_s)
            return frame

        return {aid: source_of(aid) for aid in self.vehicles}

    def _start_vision(self, bus: Any, clock: Callable[[], float]) -> None:
        """A camera range source per emulated Tello: the video asked for now (the drones answer at once, before any
        link opens), decoded and ranged from threads of their own."""
        from groundstation.app.vision_ranges import VisionRangeError, VisionRangeSource

        for aid in self.vehicles:
            tid = self.targets.get(aid)
            if tid is None:
                continue  # no team target: nothing to range
            src = VisionRangeSource(bus, aid, tid, (self.ips[aid], self.ports["command"]), self.ports["state"],
                                    _free_udp_port("127.0.0.1"), self.ranging_settings, clock)
            try:
                src.start_stream()
            except (VisionRangeError, OSError) as exc:
                self.close()  # the sources started so far and the emulator
                raise RuntimeError(f"--ranging vision: {exc}") from None
            self.vision[aid] = src
            src.start()

    def _position_flying(self, aid: str) -> tuple[float, float, float, bool]:
        with self.lock:
            v = self.vehicles[aid]
            return float(v.position_m[0]), float(v.position_m[1]), float(v.position_m[2]), bool(v.flying)

    def truth_agents(self) -> dict[str, dict[str, float]]:
        """The emulated vehicles' true positions [m, world], shaped as ``truth.agents``."""
        out = {}
        for aid in self.vehicles:
            x, y, z, _ = self._position_flying(aid)
            out[aid] = {"x": x, "y": y, "z": z}
        return out

    def true_distance_at(self, agent_id: str, t_s: float) -> float | None:
        """The true horizontal distance from ``agent_id`` to its team target at ``t_s`` [s, host clock], linear
        between the two frames captured around it (None outside the captured span or more than 0.2 s from a
        frame)."""
        log_ = list(self.captures.get(agent_id, ()))
        i = bisect.bisect_left(log_, (t_s, -math.inf))
        if i == 0 or i >= len(log_):
            return None
        (t0, d0), (t1, d1) = log_[i - 1], log_[i]
        if t1 - t0 > 0.2:
            return None
        return d0 + (d1 - d0) * (t_s - t0) / (t1 - t0) if t1 > t0 else d0

    def range_errors(self, agent_id: str) -> dict[str, Any]:
        """The camera ranges published for ``agent_id`` against the true distance at their stamps: how many could be
        scored, |error| p50 / p95 / max [m], and the share within 2 % + 2 cm and within 3 sigma."""
        src = self.vision.get(agent_id)
        errs, in_bound, in_sigma = [], 0, 0
        for t_s, r_m, sigma_m in list(src.published_log) if src is not None else []:
            d = self.true_distance_at(agent_id, t_s)
            if d is None:
                continue
            e = abs(r_m - d)
            errs.append(e)
            in_bound += e <= 0.02 * d + 0.02
            in_sigma += e <= 3.0 * sigma_m
        if not errs:
            return {"scored": 0}
        a = np.asarray(errs)
        return {"scored": len(errs), "err_p50_m": float(np.percentile(a, 50)), "err_p95_m": float(np.percentile(a, 95)),
                "err_max_m": float(a.max()), "within_2pct_2cm": in_bound / len(errs),
                "within_3sigma": in_sigma / len(errs)}

    def wait_touchdown(self, timeout_s: float = 2.0) -> bool:
        """Wait (at most ``timeout_s``) until no emulated vehicle flies: a driver may call a vehicle landed a few
        centimetres up (the Tello driver: 5 cm), while the emulator still lets it descend. True when all are down."""
        end = time.monotonic() + timeout_s
        while True:
            with self.lock:
                if not any(v.flying for v in self.vehicles.values()):
                    return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.02)

    def report(self) -> dict[str, Any]:
        """For ``summary.json``: the driver, and each emulated vehicle's height [m] and whether it flies now."""
        per = {}
        for aid in self.vehicles:
            _x, _y, z, flying = self._position_flying(aid)
            per[aid] = {"z_m": z, "flying": flying, "address": self.ips.get(aid) or f"system {self.system_ids[aid]}"}
        out: dict[str, Any] = {"driver": self.driver, "emulated": per,
                               "external_ranges": self.range_source.published if self.range_source is not None else 0}
        if self.driver == "tello":
            out["ranging"] = self.ranging
            out["position_source"] = self.position_source
            c = self.cfg.controller
            out["controller"] = {"predictive": c.predictive, "command_latency_s": c.command_latency_s,
                                 "response_lag_s": c.response_lag_s, "lag_from_velocity": c.lag_from_velocity}
        if self.vision:
            out["vision_ranges"] = {aid: {**v.report(), **self.range_errors(aid)} for aid, v in self.vision.items()}
            out["video_fps"] = self.ranging_settings.video_fps
        if self.mocap is not None:
            out["mocap_poses"] = self.mocap.published
        return out

    def close(self) -> None:
        """Stop the emulators (after the vehicles have landed). Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self.mocap is not None:
            self.mocap.stop()
        for src in self.vision.values():  # while the emulator still answers streamoff
            src.close()
        emu, self.emulator = self.emulator, None
        if emu is None:
            return
        try:
            if self.driver == "tello":
                emu.close()
            else:
                emu.stop()
        except Exception:
            log.exception("stopping the %s emulator failed", self.driver)


def ranging_settings(cfg: Config, agent_ids: list[str] | None = None) -> Any:
    """The validated ``[ranging]`` table of ``cfg`` (``groundstation.vision.settings.RangingSettings``), or, with no
    table, the default cube (``default_layout``) on the team target of the first of ``agent_ids`` that has one.
    ConfigError naming the key (``ranging.video_fps: ...``), or a target the agents range to with no marker body."""
    from groundstation.vision.markers import MarkerConfigError, default_layout
    from groundstation.vision.settings import RangingSettings, ranging_from_dict

    team_of = {aid: t.id for t in cfg.targets if not t.virtual for aid in t.agents}
    wanted = [a for a in (agent_ids if agent_ids is not None else [a.id for a in cfg.agents]) if a in team_of]
    if not cfg.ranging:
        first = team_of[wanted[0]] if wanted else (cfg.targets[0].id if cfg.targets else "target")
        settings = RangingSettings(default_layout(first))
    else:
        try:
            settings = ranging_from_dict(cfg.ranging)
        except MarkerConfigError as exc:
            raise ConfigError(str(exc)) from None
    have = {b.target_id for b in settings.layout.bodies}
    missing = sorted({team_of[a] for a in wanted} - have)
    if missing:
        raise ConfigError(f"ranging.bodies: no marker body for target {', '.join(map(repr, missing))}, which "
                          f"agents range to with --ranging vision (bodies for: {', '.join(sorted(have)) or 'none'})")
    return settings


def prepare(cfg: Config, driver: str, agent_ids: list[str] | None = None,
            mocap: bool = False, ranging: str = "sensor", lag_compensation: bool = True) -> tuple[Config, Emulation]:
    """The config flown through ``driver`` against emulators, and the :class:`Emulation` to start.

    agent_ids: the ``sitl://`` agents to emulate (None: all of them); the others stay on ``sitl://`` (a
    mixed team). mocap: emulated Tellos fly on a motion-capture bridge's poses instead of dead reckoning.
    ranging: ``sensor`` (the external range source) or ``vision`` (camera ranges, Tello only; the ``[ranging]``
    table validated here).
    lag_compensation: an all-Tello dry run on sensor ranges flies :func:`tello_lag_compensation`'s controller
    (False: the config's, eq. 10 by default; a mixed team always flies the config's: its SITL agents have no such
    latency; so does ``--ranging vision``, whose camera figures were measured with eq. 10).
    Raises ConfigError: an unknown driver, an agent that is not a ``sitl://`` one, or a
    driver not available (``px4`` before the MAVSDK driver exists, a missing extra)."""
    if driver not in DRIVERS or driver == "sitl":
        raise ConfigError(f"--driver {driver!r}: expected one of {', '.join(d for d in DRIVERS if d != 'sitl')}")
    why = px4_unavailable() if driver == "px4" else None
    if why is not None:
        raise ConfigError(f"--driver px4: the MAVSDK driver (px4+mavsdk://, drivers/px4_mavsdk.py) is not available "
                          f"here ({why}); use --driver mavlink (the pymavlink driver against the same PX4-like "
                          "emulator)")
    sitl_ids = [a.id for a in cfg.agents_on("sitl")]
    wanted = list(sitl_ids if agent_ids is None else agent_ids)
    bad = [a for a in wanted if a not in sitl_ids]
    if bad:
        raise ConfigError(f"--driver-agents: {', '.join(map(repr, bad))} is not an agent of a sitl:// link "
                          f"(these are: {', '.join(sitl_ids) or 'none'})")
    if not wanted:
        raise ConfigError("--driver-agents: no agent named")
    if driver == "tello" and len(wanted) > 255 - TELLO_IP_BASE:
        raise ConfigError(f"--driver tello: {len(wanted)} agents, but emulated Tellos answer from 127.0.0.2 .. "
                          f"127.0.0.254 ({255 - TELLO_IP_BASE} at most)")
    if driver != "tello" and len(wanted) > 254:
        raise ConfigError(f"--driver {driver}: {len(wanted)} agents, but MAVLink has 254 system ids")
    if ranging not in RANGING:
        raise ConfigError(f"--ranging {ranging!r}: expected one of {', '.join(RANGING)}")
    if ranging == "vision" and driver != "tello":
        raise ConfigError(f"--ranging vision: only for --driver tello (a {driver} vehicle ranges with the "
                          "emulator's DISTANCE_SENSOR)")
    if mocap and driver != "tello":
        raise ConfigError(f"--mocap: only for --driver tello (a {driver} vehicle reports its own position)")
    team_of = {aid: t.id for t in cfg.targets if not t.virtual for aid in t.agents}
    starts = {}
    for aid in wanted:
        a = cfg.agent(aid)
        assert a is not None
        starts[aid] = (float(a.initial_position_m[0]), float(a.initial_position_m[1]), 0.0)
    targets = {aid: team_of[aid] for aid in wanted if aid in team_of}
    link_id = f"{driver}-emulated"
    while cfg.link(link_id) is not None:
        link_id += "-"
    if driver == "tello":
        from groundstation.drivers.tello import bound_ports

        bound = bound_ports()
        local_port, state_port = bound if bound is not None else (_free_udp_port("127.0.0.1"),
                                                                   _free_udp_port("127.0.0.1"))
        ips = {aid: f"127.0.0.{TELLO_IP_BASE + i}" for i, aid in enumerate(wanted)}
        command_port = _free_udp_port(ips[wanted[0]])
        ports = {"command": command_port, "local_command": local_port, "state": state_port}
        link = LinkConfig(link_id, f"tello://{ips[wanted[0]]}",
                          {"command_port": command_port, "local_command_port": local_port, "state_port": state_port,
                           "mps_per_rc_unit": TELLO_MPS_PER_RC_UNIT})

        def agent(a: AgentConfig) -> AgentConfig:
            veh = {"ip": ips[a.id], **({"position_source": "external"} if mocap else {})}
            return dataclasses.replace(a, link=link_id, vehicle=veh,
                                       frame=FrameParams(origin_m=starts[a.id], yaw_rad=START_YAW_RAD))
        emu = Emulation(driver, cfg, starts, targets, ports, ips=ips,
                        position_source="mocap" if mocap else "dead_reckoning", ranging=ranging,
                        ranging_settings=ranging_settings(cfg, wanted) if ranging == "vision" else None)
    else:
        port = _free_udp_port("127.0.0.1")
        sysids = {aid: i + 1 for i, aid in enumerate(wanted)}
        # the pymavlink driver's URI names the port it binds; the MAVSDK driver's carries MAVSDK's connection URL
        uri = f"mavlink+udpin://127.0.0.1:{port}" if driver in ("mavlink", "ardupilot") \
            else f"{PX4_SCHEME}://udpin://127.0.0.1:{port}"
        link = LinkConfig(link_id, uri, {})

        def agent(a: AgentConfig) -> AgentConfig:
            veh: dict[str, Any] = {"system_id": sysids[a.id], "range_target": targets.get(a.id, ""),
                                   "position_source": "simulation",
                                   **({"autopilot": "ardupilot"} if driver == "ardupilot" else {})}
            return dataclasses.replace(a, link=link_id, vehicle=veh,
                                       frame=FrameParams(origin_m=starts[a.id], convention="ned"))
        emu = Emulation(driver, cfg, starts, targets, {"link": port}, system_ids=sysids)
    agents = tuple(agent(a) if a.id in starts else a for a in cfg.agents)
    service = dataclasses.replace(cfg.service, mode="realtime")
    controller = cfg.controller
    if ranging == "vision":
        if service.search_yaw_rate_rad_s == 0.0:
            # a camera team that lost its marker (service.ranges_lost_hold_s) must look for it: held still facing
            # away it would never see it again. It holds position and turns (the config's own rate, if it sets one)
            service = dataclasses.replace(service, search_yaw_rate_rad_s=VISION_SEARCH_YAW_RATE_RAD_S)
        # a camera sees only where the drone faces: the formation must not turn faster than a Tello can yaw (with
        # VISION_YAW_HEADROOM to spare, to catch up), or the heading trails the bearing to the target out of the field
        # of view (the excitation boost doubles the default's 75 deg/s while the estimate is poor, which is when the
        # camera is needed most; the default's headroom leaves it none)
        yaw_per_tick = VISION_YAW_HEADROOM * VehicleLimits().max_yaw_rate_rad_s * cfg.dt_s
        turn_max = yaw_per_tick - abs(controller.omega_rad_per_tick)
        if controller.excitation_boost_rad_per_tick > max(0.0, turn_max):
            controller = dataclasses.replace(controller, excitation_boost_rad_per_tick=max(0.0, turn_max))
    if driver == "tello" and lag_compensation and ranging == "sensor" and set(wanted) == {a.id for a in cfg.agents}:
        controller = tello_lag_compensation(controller, cfg.dt_s)
    new = cfg.replace(links=(*cfg.links, link), agents=agents, service=service, controller=controller)
    emu.cfg = new
    from groundstation.drivers.registry import check_links

    check_links(new)  # the driver's extra is installed, and the options are its own
    return new, emu
