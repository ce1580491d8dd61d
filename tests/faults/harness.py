"""Fault-injection scenarios on loopback (issue 9, part 5), shared by tests/faults/test_faults.py and
tests/faults/run_matrix.py.

Every scenario runs the service as a real subprocess (``groundstation service --mode realtime``, signed
with a bus key file made by ``groundstation keygen``) and the drivers of the vehicles it measures in this
process (a SITL world in real time on the drivers' side of the bus: ``Stack(role="drivers")``), so every
time is read on the world's clock (the host clock). A sampler thread reads each vehicle every 5 ms of wall
time. A :class:`Result` says, per fault: the worst time from the fault to a hold and to the start of the
landing over the vehicles, how many commands were lost, and how many were flown or applied that must not
be (stale, replayed, out of order).

Times: ``ttl_s`` = ``service.cmd_ttl_s`` (0.25 s), ``failsafe.land_after_s`` = :data:`LAND_AFTER_S`,
``failsafe.service_lost_after_s`` = :data:`LOST_AFTER_S` (shorter than the defaults, for short runs).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from groundstation.app.config_toml import dump
from groundstation.app.launcher import Stack
from groundstation.bus import free_loopback_port
from groundstation.config import AgentConfig, Config, TargetConfig, ZenohSettings, paper_scenario
from groundstation.drivers.host import DriverHost

EXE = [sys.executable, "-m", "groundstation"]
LAND_AFTER_S = 2.0
LOST_AFTER_S = 0.5
TTL_S = 0.25
SAMPLE_S = 0.005
SLACK_S = 0.15
"""Allowance on top of the bounds: the world's substep (10 ms), the sampler, a loaded machine."""


# --------------------------------------------------------------------------- processes and configs


class Proc:
    """A ``groundstation`` subprocess whose output is read line by line as it comes."""

    def __init__(self, args: list[str]) -> None:
        self.args = args
        self.p = subprocess.Popen([*EXE, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._read, args=(self.p.stdout,), daemon=True).start()

    def _read(self, stream: IO[str] | None) -> None:
        assert stream is not None
        for line in stream:
            with self._lock:
                self.lines.append(line)

    @property
    def text(self) -> str:
        with self._lock:
            return "".join(self.lines)

    def wait_for(self, marker: str, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while marker not in self.text:
            if self.p.poll() is not None:
                raise RuntimeError(f"{self.args[0]} ended before {marker!r}:\n{self.text}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{self.args[0]}: no {marker!r} within {timeout_s} s:\n{self.text}")
            time.sleep(0.02)

    def signal(self, sig: int) -> None:
        if self.p.poll() is None:
            self.p.send_signal(sig)

    def kill(self) -> None:
        if self.p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.p.send_signal(signal.SIGCONT)
            self.p.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.p.wait(5)


def keygen(tmp: Path) -> Path:
    path = tmp / "bus.key"
    if not path.exists():
        subprocess.run([*EXE, "keygen", str(path)], check=True, capture_output=True, timeout=60)
    return path


def two_team_config() -> Config:
    """Two teams far apart (``a1``, ``a2`` around ``alpha``; ``b1``, ``b2`` around ``bravo``)."""
    base = paper_scenario()
    agents = (AgentConfig("a1", initial_position_m=(0.0, 1.2)), AgentConfig("a2", initial_position_m=(0.0, 2.4)),
              AgentConfig("b1", initial_position_m=(30.0, 1.2)), AgentConfig("b2", initial_position_m=(30.0, 2.4)))
    motion = base.targets[0].motion
    targets = (TargetConfig("alpha", ("a1", "a2"), (0.0, 0.0), motion),
               TargetConfig("bravo", ("b1", "b2"), (30.0, 0.0),
                            dataclasses.replace(motion, initial_m=(30.0, 0.0))))
    return base.replace(agents=agents, targets=targets)


def only_team(cfg: Config, target: str) -> Config:
    t = next(t for t in cfg.targets if t.id == target)
    return cfg.replace(targets=(t,), agents=tuple(a for a in cfg.agents if a.id in t.agents))


def tune(cfg: Config, key_file: Path, zenoh: ZenohSettings, seed: int = 0) -> Config:
    """Real time, the short failsafe times of this module, the bus key, these endpoints."""
    return cfg.replace(
        zenoh=dataclasses.replace(zenoh, bus_key_file=str(key_file)),
        service=dataclasses.replace(cfg.service, mode="realtime", cmd_ttl_s=TTL_S),
        failsafe=dataclasses.replace(cfg.failsafe, land_after_s=LAND_AFTER_S, service_lost_after_s=LOST_AFTER_S),
        sim=dataclasses.replace(cfg.sim, seed=seed),
        targets=tuple(dataclasses.replace(t, motion=dataclasses.replace(t.motion, jumps_enabled=False))
                      for t in cfg.targets) if cfg.targets else cfg.targets,
    )


def write(cfg: Config, path: Path) -> Path:
    path.write_text(dump(cfg))
    return path


def start_service(cfg_path: Path) -> Proc:
    svc = Proc(["service", "--config", str(cfg_path), "--mode", "realtime", "--log-level", "WARNING"])
    svc.wait_for("(Ctrl-C to stop")
    return svc


# --------------------------------------------------------------------------- the drivers in this process


@dataclass
class Sample:
    t_s: float
    v: dict[str, tuple[float, float, float, bool, bool]]
    """Per vehicle: commanded speed [m/s], z [m], (spare), flying, landing."""


@dataclass
class Trace:
    hold_s: float | None = None
    land_s: float | None = None
    flown_after_hold: int = 0
    """Samples later than a command sent before the fault can live, before the landing, with a non-zero
    commanded velocity (stale commands flown)."""


VEHICLE_KINDS: tuple[str, ...] = ("sitl", "mavsdk")
"""What flies the measured vehicles: ``sitl`` (the SITL link: the world steps them, times on the world's clock) or
``mavsdk`` (the MAVSDK driver, ``px4+mavsdk://``, on one loopback UDP link to the PX4-like MAVLink emulator, as
``groundstation --sitl --driver px4`` flies: connect, arm, take off, OFFBOARD; times on the host clock, the wall
clock both the driver and the emulator run on)."""


class Drivers:
    """The measured vehicles on the drivers' side of the bus (this process), sampled every :data:`SAMPLE_S`.

    kind: see :data:`VEHICLE_KINDS`. With ``mavsdk`` the samples are the emulator's vehicles (what the autopilot
    flies from the set-points MAVSDK sends), and :attr:`setpoints` records, per agent, (host time [s], horizontal
    speed [m/s]) of every ``SET_POSITION_TARGET_LOCAL_NED`` the emulator received: MAVSDK's own 20 Hz re-sending
    included."""

    def __init__(self, cfg: Config, wait_service_s: float = 15.0, kind: str = "sitl") -> None:
        if kind not in VEHICLE_KINDS:
            raise ValueError(f"vehicle kind {kind!r}: expected one of {', '.join(VEHICLE_KINDS)}")
        self.kind = kind
        self.emulation: Any = None
        self.setpoints: dict[str, list[tuple[float, float]]] = {}
        if kind == "mavsdk":
            from groundstation.app.emulated import prepare

            cfg, self.emulation = prepare(cfg, "px4")
        self.cfg = cfg
        self.stack = Stack(cfg, speed=1.0, record=False, role="drivers", emulation=self.emulation)
        self.samples: list[Sample] = []
        self._stop = threading.Event()
        self.accepted: dict[str, list[int]] = {}
        """Per agent, the ``seq`` of every command the host accepted (bound service, not a replay), in order."""
        self._sampler = threading.Thread(target=self._sample, name="sampler", daemon=True)
        try:
            self.stack.open(takeoff=kind == "sitl", wait_service_s=wait_service_s)
            assert self.stack.runner is not None
            self.world = self.stack.runner.world
            if kind == "sitl":
                self.vehicles: dict[str, Any] = self.world.vehicles
                self._lock: Any = contextlib.nullcontext()
                self.clock = lambda: self.world.t_s
                self.stack.start_world(10**7, 1.0)
            else:
                self._open_emulated()
        except BaseException:
            self.stack.close("fault scenario could not start")
            raise
        self._sampler.start()

    def _open_emulated(self) -> None:
        emu = self.emulation
        self.vehicles = emu.vehicles
        self._lock = emu.lock
        self.clock = time.monotonic
        for aid, sysid in emu.system_ids.items():
            ap = emu.emulator.vehicle(sysid)
            log: list[tuple[float, float]] = self.setpoints.setdefault(aid, [])
            orig = ap.setpoint

            def setpoint(msg: Any, now_s: float, orig: Any = orig, log: list[tuple[float, float]] = log) -> None:
                log.append((time.monotonic(), math.hypot(float(msg.vx), float(msg.vy))))
                orig(msg, now_s)

            ap.setpoint = setpoint
        self.stack.start_world(10**7, 1.0)  # the targets (DISTANCE_SENSOR ranges them)
        self.stack.start_host()
        assert self.stack.fleet is not None
        self.stack.fleet.open(15.0)
        host = self.stack.host
        for phase, res in (("connect", host.connect_all(30.0)),
                           ("takeoff", host.takeoff_all(self.cfg.limits.altitude_m, 60.0))):
            bad = [f"{r.agent_id}: {r.detail}" for r in res.values() if not r.ok]
            if bad:
                raise RuntimeError(f"MAVSDK vehicles: {phase} failed: {bad}")

    @property
    def host(self) -> DriverHost:
        return self.stack.host

    def _sample(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                snap = {aid: (math.hypot(*(float(c) for c in v.commanded_mps)), float(v.position_m[2]), 0.0,
                              bool(v.flying), bool(v.landing)) for aid, v in self.vehicles.items()}
                t_s = self.clock()
            self.samples.append(Sample(t_s, snap))
            self._stop.wait(SAMPLE_S)

    def now(self) -> float:
        """The clock the samples are stamped on [s]: the world's (``sitl``) or the host's (``mavsdk``)."""
        return self.clock()

    def setpoint_counts(self, t_fault: float, stale_after_s: float = TTL_S + SLACK_S) -> dict[str, int]:
        """``mavsdk``: the set-points the emulator received after ``t_fault``, over the vehicles: ``stale`` (non-zero,
        later than ``stale_after_s`` after the fault: MAVSDK re-sending a dead command), ``zero`` (the hold, re-sent
        by MAVSDK), ``after_landing`` (after the vehicle's landing began: the stream not stopped)."""
        out = {"stale": 0, "zero": 0, "after_landing": 0}
        for aid, log in self.setpoints.items():
            land_t = next((s.t_s for s in self.samples if s.t_s >= t_fault and s.v[aid][4]), None)
            for t, v in list(log):
                if t < t_fault:
                    continue
                if land_t is not None and t >= land_t:
                    out["after_landing"] += 1
                elif v > 0.0 and t > t_fault + stale_after_s:
                    out["stale"] += 1
                elif v == 0.0:
                    out["zero"] += 1
        return out

    def flying_commands(self, seconds: float = 10.0) -> bool:
        """Wait until every vehicle flies a non-zero commanded velocity (the service is in control)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            s = self.samples[-1] if self.samples else None
            if s is not None and all(c > 0.0 and fl and not ld for c, _, _, fl, ld in s.v.values()):
                return True
            time.sleep(0.02)
        return False

    def wait_landing(self, seconds: float) -> bool:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            s = self.samples[-1] if self.samples else None
            if s is not None and all(ld or not fl for _, _, _, fl, ld in s.v.values()):
                return True
            time.sleep(0.02)
        return False

    def trace(self, t_fault: float, agents: list[str] | None = None, stale_after_s: float = TTL_S + SLACK_S,
              until: float | None = None) -> dict[str, Trace]:
        """Per vehicle, from ``t_fault`` (to ``until``): the time to its hold (the first sample after the last one
        with a non-zero commanded velocity before the landing) and to its landing's start; the samples that flew
        later than ``stale_after_s`` after the fault (no command sent before the fault lives that long)."""
        out: dict[str, Trace] = {}
        for aid in agents or list(self.vehicles):
            tr = Trace()
            seq = [s for s in self.samples if s.t_s >= t_fault and (until is None or s.t_s < until)]
            last_moving: float | None = None
            for s in seq:
                c, _, _, fl, ld = s.v[aid]
                if ld or not fl:
                    tr.land_s = s.t_s - t_fault
                    break
                if c > 0.0:
                    last_moving = s.t_s
                    if s.t_s > t_fault + stale_after_s:
                        tr.flown_after_hold += 1
            after = [s for s in seq if last_moving is None or s.t_s > last_moving]
            if after:
                tr.hold_s = after[0].t_s - t_fault
            out[aid] = tr
        return out

    def close(self) -> None:
        self._stop.set()
        self._sampler.join(1.0)
        self.stack.close("fault scenario over")


@contextlib.contextmanager
def recording_accepted(accepted: dict[str, list[int]]) -> Iterator[None]:
    """While open, every command a :class:`DriverHost` of this process accepts (it reached the gate: signed by
    the bound service, not a replay) has its ``seq`` appended to ``accepted[agent]``. Installed on the class
    before the host subscribes (the bus keeps the bound method it was given)."""
    orig = DriverHost._on_cmd

    def on_cmd(self: DriverHost, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        before = self.commands_received
        orig(self, kind, ids, msg)
        if self.commands_received > before:
            accepted.setdefault(ids.get("agent", ""), []).append(int(msg["seq"]))

    DriverHost._on_cmd = on_cmd  # type: ignore[method-assign]
    try:
        yield
    finally:
        DriverHost._on_cmd = orig  # type: ignore[method-assign]


def order_faults(seqs: list[int]) -> tuple[int, int]:
    """(applied out of order or twice, lost): a seq not above the newest applied; gaps between applied ones."""
    bad = 0
    newest = -1
    for s in seqs:
        if s <= newest:
            bad += 1
        newest = max(newest, s)
    lost = (max(seqs) - min(seqs) + 1 - len(set(seqs))) if seqs else 0
    return bad, lost


# --------------------------------------------------------------------------- results


@dataclass
class Result:
    fault: str
    hold_s: float | None = None
    land_s: float | None = None
    lost: int = 0
    bad: int = 0
    """Commands flown or applied that must not be: stale ones after a hold, replays, out of order."""
    ok: bool = True
    notes: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    def check(self, cond: bool, text: str) -> None:
        if not cond:
            self.ok = False
            self.notes.append(text)


def _worst(traces: dict[str, Trace], r: Result, hold_bound: float, land_bound: float) -> None:
    holds = [t.hold_s for t in traces.values()]
    lands = [t.land_s for t in traces.values()]
    r.check(all(h is not None for h in holds), f"a vehicle never held: {traces}")
    r.check(all(x is not None for x in lands), f"a vehicle never landed: {traces}")
    if all(h is not None for h in holds):
        r.hold_s = max(h for h in holds if h is not None)
        r.check(r.hold_s <= hold_bound, f"hold after {r.hold_s:.3f} s (bound {hold_bound:.3f} s)")
    if all(x is not None for x in lands):
        r.land_s = max(x for x in lands if x is not None)
        r.check(r.land_s <= land_bound, f"landing began after {r.land_s:.3f} s (bound {land_bound:.3f} s)")
    r.bad += sum(t.flown_after_hold for t in traces.values())
    r.check(all(t.flown_after_hold == 0 for t in traces.values()), f"flew after the hold: {traces}")


# --------------------------------------------------------------------------- scenarios: the service


def _service_rig(tmp: Path, seed: int) -> tuple[Config, Path]:
    key = keygen(tmp)
    port = free_loopback_port()
    cfg = tune(paper_scenario(), key, ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)), seed)
    return cfg, write(cfg, tmp / f"service-{port}.toml")


def service_signal(tmp: Path, sig: int, seed: int = 0, stop_s: float = 1.2, fly_s: float = 0.5,
                   kind: str = "sitl") -> Result:
    """kill -9 (``SIGKILL``) or ``SIGSTOP`` for ``stop_s`` then ``SIGCONT``, of the service mid-flight; the
    vehicles flown by ``kind`` (:data:`VEHICLE_KINDS`). With ``mavsdk``, ``extra`` also counts the set-points the
    emulator received after the fault (:meth:`Drivers.setpoint_counts`): a stale one (MAVSDK re-sending a dead
    command) or one after the landing began (the stream not stopped) fails the run."""
    name = "service kill -9" if sig == signal.SIGKILL else f"service SIGSTOP {stop_s:g} s, SIGCONT"
    if kind == "mavsdk":
        name += " (MAVSDK driver, MAVLink emulator)"
    r = Result(name)
    cfg, path = _service_rig(tmp, seed)
    svc = start_service(path)
    drv: Drivers | None = None
    try:
        drv = Drivers(cfg, kind=kind)
        r.check(drv.flying_commands(), "the service never flew the vehicles")
        time.sleep(fly_s)
        before = drv.host.commands_received
        t_fault = drv.now()
        svc.signal(sig)
        if sig == signal.SIGSTOP:
            time.sleep(stop_s)
            svc.signal(signal.SIGCONT)
        landed = drv.wait_landing(LAND_AFTER_S + TTL_S + stop_s + 3.0)
        r.check(landed, "not every vehicle landed")
        late = drv.host.commands_received - before
        r.extra["commands_after_fault"] = late
        if sig == signal.SIGSTOP:  # the resumed service's commands came, and none was flown
            r.check(late > 0, "the resumed service sent nothing (the test would prove nothing)")
            r.check(all(drv.host.gate(a).lost for a in drv.host.agent_ids), "no gate counts the service as lost")
        traces = drv.trace(t_fault)
        _worst(traces, r, TTL_S + SLACK_S, LAND_AFTER_S + TTL_S + SLACK_S)
        if kind == "mavsdk":
            time.sleep(0.3)  # set-points still on their way after the landing began
            sp = drv.setpoint_counts(t_fault)
            r.extra["setpoints_after_fault"] = sp
            r.check(sp["zero"] > 0, "no zero set-point reached the vehicle after the fault (MAVSDK's stream?)")
            r.check(sp["stale"] == 0, f"{sp['stale']} non-zero set-points reached the vehicle after the hold")
            r.check(sp["after_landing"] == 0, f"{sp['after_landing']} set-points after the landing began")
            r.bad += sp["stale"]
    finally:
        if drv is not None:
            drv.close()
        svc.kill()
    return r


def service_restart(tmp: Path, seed: int = 0, fly_s: float = 0.5) -> Result:
    """kill -9 of the service, a new service process at once: held and landed, its commands never flown."""
    r = Result("service kill -9, a new service started")
    cfg, path = _service_rig(tmp, seed)
    svc = start_service(path)
    new: Proc | None = None
    drv: Drivers | None = None
    try:
        drv = Drivers(cfg)
        r.check(drv.flying_commands(), "the service never flew the vehicles")
        time.sleep(fly_s)
        t_fault = drv.now()
        svc.signal(signal.SIGKILL)
        svc.p.wait(5)
        new = start_service(path)
        r.check(drv.wait_landing(LAND_AFTER_S + TTL_S + 5.0), "not every vehicle landed")
        deadline = time.monotonic() + 5.0
        while drv.host.refused["other_service"] == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        refused = drv.host.refused["other_service"]
        r.extra["refused_other_service"] = refused
        r.check(refused > 0, "the new service's commands never reached the host (the test would prove nothing)")
        _worst(drv.trace(t_fault), r, TTL_S + SLACK_S, LAND_AFTER_S + TTL_S + SLACK_S)
    finally:
        if drv is not None:
            drv.close()
        svc.kill()
        if new is not None:
            new.kill()
    return r


def driver_kill(tmp: Path, seed: int = 0, fly_s: float = 0.5, after_s: float = 2.0) -> Result:
    """Two driver processes' worth of vehicles: team ``bravo`` in ``groundstation sim`` (killed -9), team
    ``alpha`` here. The service must go on flying alpha: no hold longer than a tick or two."""
    r = Result("one driver process of two killed -9")
    key = keygen(tmp)
    port = free_loopback_port()
    full = tune(two_team_config(), key, ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)), seed)
    path = write(full, tmp / f"service-{port}.toml")
    bravo = write(only_team(full, "bravo"), tmp / f"bravo-{port}.toml")
    svc = start_service(path)
    sim: Proc | None = None
    drv: Drivers | None = None
    try:
        sim = Proc(["sim", "--config", str(bravo), "--mode", "realtime", "--steps", "100000", "--speed", "1"])
        sim.wait_for("sim: 2 agent(s)")
        drv = Drivers(only_team(full, "alpha"))
        r.check(drv.flying_commands(), "the service never flew team alpha")
        time.sleep(fly_s)
        t_fault = drv.now()
        sim.signal(signal.SIGKILL)
        time.sleep(after_s)
        t_end = drv.now()
        worst_gap = 0.0
        for aid in drv.world.vehicles:
            gap_from: float | None = None
            for s in drv.samples:
                if not t_fault <= s.t_s <= t_end:
                    continue
                c, _, _, fl, ld = s.v[aid]
                r.check(fl and not ld, f"{aid} landed after the other driver died")
                if c == 0.0:
                    gap_from = s.t_s if gap_from is None else gap_from
                    worst_gap = max(worst_gap, s.t_s - gap_from)
                else:
                    gap_from = None
        r.extra["alpha_worst_zero_command_s"] = worst_gap
        r.check(worst_gap <= TTL_S, f"team alpha held {worst_gap:.2f} s after the other driver died")
        r.check(not any(drv.host.gate(a).lost for a in drv.host.agent_ids), "alpha counts the service as lost")
        r.hold_s = None
        r.land_s = None
    finally:
        if drv is not None:
            drv.close()
        if sim is not None:
            sim.kill()
        svc.kill()
    return r


# --------------------------------------------------------------------------- scenarios: the bus


class Replayer:
    """Captures the signed commands the drivers' session receives and puts seeded random old copies back into
    it (duplicates, reordered and late ones: what a faulty network or an attacker on it could deliver)."""

    def __init__(self, drv: Drivers, seed: int, rate_hz: float = 20.0) -> None:
        import random

        self.bus = drv.stack.drv_bus
        assert self.bus is not None
        self.rng = random.Random(seed)
        self.rate_hz = rate_hz
        self.captured: list[tuple[str, bytes, bytes]] = []
        self.sent = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sub = self.bus.session.declare_subscriber(f"{self.bus.keys.prefix}/agent/*/cmd", self._on)
        self._th = threading.Thread(target=self._run, name="replayer", daemon=True)

    def _on(self, sample: Any) -> None:
        att = sample.attachment
        if att is not None:
            with self._lock:
                self.captured.append((str(sample.key_expr), sample.payload.to_bytes(), att.to_bytes()))

    def start(self) -> Replayer:
        self._th.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(1.0 / self.rate_hz):
            with self._lock:
                if len(self.captured) < 2:
                    continue
                key, payload, att = self.rng.choice(self.captured[:-1])  # never the newest: always a replay
            self.bus.put_raw(key, payload, attachment=att)
            self.sent += 1

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        if self._th.is_alive():
            self._th.join(2.0)
        self._sub.undeclare()


def bus_lossy(tmp: Path, seed: int = 0, faults: Any = None, fly_s: float = 3.0, outage_s: float = 1.0) -> Result:
    """Zenoh over UDP through the lossy proxy (loss, delay, duplication, reordering) plus replayed copies of
    captured signed commands, then a stall of the link for ``outage_s`` (> ``service_lost_after_s``) whose
    backlog arrives at once when it returns."""
    from faults.proxy import Faults, UdpProxy

    f = faults or Faults(loss=0.2, delay_s=0.02, jitter_s=0.03, reorder=0.2, duplicate=0.2)
    r = Result(f"bus (Zenoh/UDP): {f.loss:.0%} loss, {f.delay_s * 1000:.0f}+{f.jitter_s * 1000:.0f} ms, "
               f"{f.duplicate:.0%} dup, {f.reorder:.0%} reorder, replays; then a {outage_s:g} s stall")
    key = keygen(tmp)
    port = free_loopback_port()
    cfg = tune(paper_scenario(), key, ZenohSettings(listen=(f"udp/127.0.0.1:{port}",)), seed)
    path = write(cfg, tmp / f"service-{port}.toml")
    svc = start_service(path)
    proxy = UdpProxy(("127.0.0.1", port), f, seed=seed).start()
    drv_cfg = cfg.replace(zenoh=dataclasses.replace(cfg.zenoh, listen=(f"udp/127.0.0.1:{proxy.port}",)))
    drv: Drivers | None = None
    rep: Replayer | None = None
    accepted: dict[str, list[int]] = {}
    try:
        with recording_accepted(accepted):
            drv = Drivers(drv_cfg)
            r.check(drv.flying_commands(), "the service never flew the vehicles")
            events: dict[str, int] = {}

            lost_why: list[str] = []

            def on_event(kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
                events[msg.get("code", "?")] = events.get(msg.get("code", "?"), 0) + 1
                if msg.get("code") == "failsafe_service_lost" and not proxy.counts.held:
                    lost_why.append(str(msg.get("text", "")))

            assert drv.stack.drv_bus is not None
            drv.stack.drv_bus.subscribe(drv.stack.drv_bus.keys.event(), on_event)
            n0 = {a: len(s) for a, s in accepted.items()}
            t_faults = drv.now()
            proxy.active = True
            rep = Replayer(drv, seed).start()
            time.sleep(fly_s)
            proxy.active = False
            rep.close()
            r.extra["events_under_loss"] = dict(events)
            r.extra["latched_under_loss"] = list(lost_why)
            t_outage = drv.now()
            proxy.stall()
            time.sleep(outage_s)
            proxy.restore()
            r.check(drv.wait_landing(LAND_AFTER_S + TTL_S + 3.0), "not every vehicle landed")
            held = 0.0
            for aid in drv.world.vehicles:  # the longest hold while the faults were on
                since: float | None = None
                for s in drv.samples:
                    if t_faults <= s.t_s < t_outage:
                        if s.v[aid][0] == 0.0:
                            since = s.t_s if since is None else since
                            held = max(held, s.t_s - since)
                        else:
                            since = None
            r.extra["longest_hold_under_loss_s"] = round(held, 3)
            for aid, seqs in accepted.items():
                bad, lost = order_faults(seqs[n0.get(aid, 0):])
                r.bad += bad
                r.lost += lost
            r.extra["replays_sent"] = rep.sent
            r.extra["replays_refused"] = drv.host.refused["replayed"]
            r.extra["proxy"] = dataclasses.asdict(proxy.counts)
            r.check(rep.sent > 0 and drv.host.refused["replayed"] > 0, "no replay reached the host")
            r.check(r.bad == 0, f"{r.bad} commands applied out of order or twice")
            # a command already in the proxy when the link froze still arrives, up to its largest delay late
            late = f.delay_s + f.jitter_s + f.reorder_s + f.duplicate_after_s
            _worst(drv.trace(t_outage, stale_after_s=TTL_S + late + SLACK_S), r, TTL_S + late + SLACK_S,
                   LAND_AFTER_S + TTL_S + late + SLACK_S)
    finally:
        if rep is not None:
            rep.close()
        if drv is not None:
            drv.close()
        proxy.close()
        svc.kill()
    return r


def router_restart(tmp: Path, seed: int = 0, fly_s: float = 0.5, down_s: float = 0.5,
                   reconnect_s: float = 10.0) -> Result:
    """The service and the drivers are Zenoh clients of ``groundstation router``; the router is killed -9
    mid-flight and a new one started on its port ``down_s`` later. The vehicles must hold and land, and must not
    fly the service's commands after the sessions reconnect (the token's return resumes nothing)."""
    r = Result(f"Zenoh router kill -9, restarted {down_s:g} s later")
    key = keygen(tmp)
    port = free_loopback_port()
    ep = f"tcp/127.0.0.1:{port}"
    rcfg = write(tune(paper_scenario(), key, ZenohSettings(listen=(ep,))), tmp / f"router-{port}.toml")
    client = ZenohSettings(mode="client", listen=(), connect=(ep,))
    cfg = tune(paper_scenario(), key, client, seed)
    path = write(cfg, tmp / f"service-{port}.toml")
    router = Proc(["router", "--config", str(rcfg)])
    router.wait_for("(Ctrl-C to stop")
    svc: Proc | None = None
    new: Proc | None = None
    drv: Drivers | None = None
    try:
        svc = start_service(path)
        drv = Drivers(cfg)
        r.check(drv.flying_commands(), "the service never flew the vehicles")
        time.sleep(fly_s)
        before = drv.host.commands_received
        t_fault = drv.now()
        router.signal(signal.SIGKILL)
        router.p.wait(5)
        time.sleep(down_s)
        new = Proc(["router", "--config", str(rcfg)])
        new.wait_for("(Ctrl-C to stop")
        r.check(drv.wait_landing(LAND_AFTER_S + TTL_S + down_s + 3.0), "not every vehicle landed")
        deadline = time.monotonic() + reconnect_s
        while drv.host.commands_received == before and time.monotonic() < deadline:
            time.sleep(0.05)
        r.extra["commands_after_reconnect"] = drv.host.commands_received - before
        r.check(drv.host.commands_received > before, f"no command came after the router returned "
                                                     f"(in {reconnect_s:g} s): the sessions did not reconnect")
        time.sleep(0.3)
        _worst(drv.trace(t_fault), r, TTL_S + SLACK_S, LAND_AFTER_S + TTL_S + SLACK_S)
    finally:
        if drv is not None:
            drv.close()
        for p in (svc, router, new):
            if p is not None:
                p.kill()
    return r


def service_restart_resume(tmp: Path, seed: int = 0, fly_s: float = 0.5, land_after_s: float = 6.0) -> Result:
    """kill -9 of the service, a new one at once: the vehicles hold and fly none of its commands until an operator
    sends ``groundstation control resume``; then they fly the new service's commands (a longer ``land_after_s``,
    so that the operator comes before the landing)."""
    r = Result("service kill -9, a new service, then `groundstation control resume`")
    cfg, _ = _service_rig(tmp, seed)
    cfg = cfg.replace(failsafe=dataclasses.replace(cfg.failsafe, land_after_s=land_after_s))
    path = write(cfg, tmp / "service-resume.toml")
    svc = start_service(path)
    new: Proc | None = None
    drv: Drivers | None = None
    try:
        drv = Drivers(cfg)
        r.check(drv.flying_commands(), "the service never flew the vehicles")
        time.sleep(fly_s)
        t_fault = drv.now()
        svc.signal(signal.SIGKILL)
        svc.p.wait(5)
        new = start_service(path)
        deadline = time.monotonic() + 5.0
        while drv.host.refused["other_service"] < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        r.extra["refused_other_service"] = drv.host.refused["other_service"]
        r.check(drv.host.refused["other_service"] > 0, "the new service's commands never reached the host")
        t_resume = drv.now()
        held = drv.trace(t_fault, until=t_resume)
        for aid, tr in held.items():
            r.check(tr.land_s is None, f"{aid} landed before the operator came")
        ctl = subprocess.run([*EXE, "control", "resume", "--config", str(path), "--timeout", "3"],
                             capture_output=True, text=True, timeout=60)
        r.extra["control"] = ctl.returncode
        r.check(ctl.returncode == 0, f"groundstation control resume: {ctl.returncode} {ctl.stdout} {ctl.stderr}")
        r.check(drv.flying_commands(5.0), "the vehicles did not fly the new service's commands after the resume")
        holds = [t.hold_s for t in held.values() if t.hold_s is not None]
        r.hold_s = max(holds) if len(holds) == len(held) else None
        r.check(r.hold_s is not None and r.hold_s <= TTL_S + SLACK_S, f"hold after {r.hold_s} s")
        r.bad = sum(t.flown_after_hold for t in held.values())
        r.check(r.bad == 0, f"{r.bad} samples flew the new service's commands before the resume")
        r.extra["resumed_after_s"] = round(drv.now() - t_fault, 2)
    finally:
        if drv is not None:
            drv.close()
        svc.kill()
        if new is not None:
            new.kill()
    return r
