"""Failsafes end to end: a service that dies mid-run, a graceful end, real-time mode.

The crash is simulated by closing the service's Zenoh session without its shutdown: its
liveliness token disappears and it can send nothing more (no hold, no land). The SITL
world keeps advancing (its lockstep wait times out every tick), and the driver host must
hold the vehicles once their last command expires and land them ``failsafe.land_after_s``
later, all in simulated time.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.app.run import RunOptions, peer_settings, run_sitl, with_loopback_port
from groundstation.bus import Bus
from groundstation.config import Config, paper_scenario
from groundstation.core.failsafe import Action, Command
from groundstation.wire.protocol import Keys
from integration.stack_helpers import Stack, wait_until

CRASH_TICK = 40
LAND_AFTER_S = 1.0
LOCKSTEP_TIMEOUT_S = 0.05


def quick_failsafe_config(seed: int = 0) -> Config:
    cfg = with_loopback_port(paper_scenario())
    return cfg.replace(
        service=dataclasses.replace(cfg.service, lockstep_timeout_s=LOCKSTEP_TIMEOUT_S),
        failsafe=dataclasses.replace(cfg.failsafe, land_after_s=LAND_AFTER_S),
        sim=dataclasses.replace(cfg.sim, seed=seed),
    )


@dataclass(frozen=True)
class Sample:
    """One agent after tick ``k``: the host's decision at t_k and the vehicle over [t_k, t_k+1]."""

    k: int
    t_s: float
    action: Action | None
    velocity: tuple[float, float, float]
    z: float
    flying: bool
    landing: bool


def recorder(st: Stack, log: dict[str, list[Sample]], received: dict[str, list[Command]]) -> Callable[[int], None]:
    """An on_tick that samples every vehicle; every command the host accepts goes to ``received``."""
    w, host = st.runner.world, st.runner.host
    wake = host.on_command  # the world's own hook (it wakes the lockstep wait): keep it

    def on_command(agent_id: str, cmd: Command) -> None:
        received.setdefault(agent_id, []).append(cmd)
        if wake is not None:
            wake(agent_id, cmd)

    host.on_command = on_command

    def on_tick(k: int) -> None:
        for aid, v in w.vehicles.items():
            log.setdefault(aid, []).append(Sample(
                k, k * w.dt_s, host.last_action(aid), tuple(float(c) for c in v.velocity_mps), float(v.position_m[2]),
                v.flying, v.landing))

    return on_tick


# --------------------------------------------------------------------------- the service dies


def test_service_crash_hold_then_land(make_stack: Callable[..., Stack]) -> None:
    cfg = quick_failsafe_config()
    st = make_stack(cfg)
    log: dict[str, list[Sample]] = {}
    received: dict[str, list[Command]] = {}
    record = recorder(st, log, received)
    crashed = threading.Event()
    all_down = threading.Event()

    def on_tick(k: int) -> None:
        record(k)
        if k == CRASH_TICK:
            st.svc_bus.close()  # the crash: no shutdown, no hold, no land; the token is gone
            crashed.set()
        if crashed.is_set() and not any(v.flying for v in st.runner.world.vehicles.values()):
            all_down.set()
            st.runner.stop_event.set()

    st.runner.on_tick = on_tick
    st.start_service()
    st.start_world(steps=CRASH_TICK + 200)
    assert wait_until(all_down.is_set, 60.0), "the vehicles did not land after the service died"
    st.stop_world()

    ttl = cfg.service.cmd_ttl_s
    dt = cfg.dt_s
    for aid, samples in log.items():
        before = [s for s in samples if s.k <= CRASH_TICK]
        after = [s for s in samples if s.k > CRASH_TICK]
        assert [s.k for s in before] == list(range(CRASH_TICK + 1))
        # the service was in control until the crash (so the test can fail)
        assert all(s.action is Action.VELOCITY for s in before[1:]), aid
        assert math.hypot(*before[-1].velocity[:2]) > 0.0
        # the last command the host got: a velocity command of (about) the crash tick; nothing after it
        last = received[aid][-1]
        assert last.mode == "velocity", "the dead service cannot have sent hold or land"
        assert last.tick is not None and CRASH_TICK - 2 <= last.tick <= CRASH_TICK
        last_rx = last.received_s
        assert last_rx <= (CRASH_TICK + 1) * dt + 1e-9, "a command arrived after the crash"
        expired = last_rx + ttl
        for s in after:
            if s.t_s < expired - 1e-9:
                assert s.action in (Action.VELOCITY, Action.HOLD), (aid, s)
            elif s.t_s < last_rx + LAND_AFTER_S - 1e-9:
                # expired, not yet time to land: hold, at zero velocity
                assert s.action is Action.HOLD, (aid, s)
                assert np.allclose(s.velocity, 0.0, atol=1e-9), (aid, s)
                assert s.flying and not s.landing, (aid, s)
            elif s.t_s >= expired + LAND_AFTER_S - 1e-9:
                assert s.action is Action.LAND, (aid, s)
                assert s.landing or not s.flying, (aid, s)
        held = [s for s in after if expired - 1e-9 <= s.t_s < last_rx + LAND_AFTER_S - 1e-9]
        assert held, "no tick between the expiry of the last command and the landing"
        landed = [s for s in after if not s.flying]
        assert landed and landed[-1].z == 0.0 and all(not s.flying for s in after[after.index(landed[0]):])
        # it landed where it held: the horizontal position did not change after the hold
        assert all(np.allclose(s.velocity[:2], 0.0) for s in after if s.t_s >= expired - 1e-9)

    assert st.runner.timeouts > 0, "the world should have waited for the dead service"
    assert st.threads["service"].is_alive(), "the crashed service was expected to be unaware"


# --------------------------------------------------------------------------- graceful ends


class CommandWatcher:
    """An observer session that records every command, opened at the world's first tick (the service listens by
    then). ``background``: in a thread of its own, for real-time runs: there, opened in the world's tick callback
    itself, a slow Zenoh open (seen: over 2 s, 1 run in 25-50) stalled the world's odometry until the service
    dropped the agents and they landed. In lockstep the world waits for the service anyway, and opening in the
    callback records every command from the first tick on."""

    def __init__(self, cfg: Config, background: bool = False) -> None:
        self.cfg = cfg
        self.background = background
        self.bus: Bus | None = None
        self.cmds: dict[str, list[dict[str, Any]]] = {}
        self._lock = threading.Lock()
        self.error: BaseException | None = None
        self._opener: threading.Thread | None = None

    def on_tick(self, k: int) -> None:
        if self._opener is not None or self.bus is not None or self.error is not None:
            return
        if not self.background:
            self._open()
            return
        self._opener = threading.Thread(target=self._open, name="watcher-open", daemon=True)
        self._opener.start()

    def _open(self) -> None:
        try:
            bus = Bus(peer_settings(self.cfg.zenoh), Keys(self.cfg.zenoh.prefix), name="watcher").open()
            bus.subscribe(f"{self.cfg.zenoh.prefix}/agent/*/cmd", self._on_cmd)
            self.bus = bus
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    def _on_cmd(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        with self._lock:
            self.cmds.setdefault(ids["agent"], []).append(msg)

    def modes(self, agent: str) -> list[str]:
        with self._lock:
            return [m["mode"] for m in self.cmds.get(agent, [])]

    def close(self) -> None:
        if self._opener is not None:
            self._opener.join(10.0)
        if self.bus is not None:
            self.bus.close()


def test_dry_run_end_tells_every_vehicle_to_land() -> None:
    cfg = quick_failsafe_config(seed=1)
    watcher = CommandWatcher(cfg)
    try:
        summary = run_sitl(cfg, RunOptions(steps=60, speed=math.inf, headless=True, plots=False,
                                           on_tick=watcher.on_tick))
        if watcher.error is not None:
            raise watcher.error
        agents = summary["agents"]
        assert agents == ["a1", "a2"]
        # the service's shutdown: hold, then land, to every agent, after the run's commands
        assert wait_until(lambda: all(watcher.modes(a)[-1:] == ["land"] for a in agents), 5.0), \
            {a: watcher.modes(a)[-3:] for a in agents}
        for a in agents:
            modes = watcher.modes(a)
            assert "velocity" in modes
            after_last_velocity = modes[len(modes) - modes[::-1].index("velocity"):]
            assert after_last_velocity == ["hold", "land"], modes[-5:]
    finally:
        watcher.close()


def test_service_shutdown_lands_every_vehicle_while_the_world_runs(make_stack: Callable[..., Stack]) -> None:
    cfg = quick_failsafe_config(seed=2)
    st = make_stack(cfg)
    ticks = threading.Semaphore(0)
    st.runner.on_tick = lambda k: ticks.release()
    st.start_service()
    st.start_world(steps=10_000)
    for _ in range(20):
        assert ticks.acquire(timeout=10.0)
    host, world = st.runner.host, st.runner.world
    assert all(host.last_action(a) is Action.VELOCITY for a in world.vehicles)
    assert not any(host.gate(a).landed for a in world.vehicles)

    st.stop_service()  # its run loop ends in shutdown: hold and land to every known agent
    assert wait_until(lambda: all(host.gate(a).landed for a in world.vehicles), 10.0)
    assert all(host.gate(a).command is not None and host.gate(a).command.mode == "land" for a in world.vehicles)
    # the world is still running: the vehicles come down and stay down
    assert wait_until(lambda: not any(v.flying for v in world.vehicles.values()), 30.0)
    assert st.threads["world"].is_alive()
    for v in world.vehicles.values():
        assert v.position_m[2] == 0.0 and not v.armed
    assert all(host.last_action(a) is Action.LAND for a in world.vehicles)
    st.stop_world()


# --------------------------------------------------------------------------- real time


def test_realtime_run_completes_with_finite_errors_and_ttl_on_every_command(tmp_path: Path) -> None:
    cfg = with_loopback_port(paper_scenario())
    cfg = cfg.replace(service=dataclasses.replace(cfg.service, mode="realtime"))
    watcher = CommandWatcher(cfg, background=True)
    steps = 80
    try:
        summary = run_sitl(cfg, RunOptions(steps=steps, speed=4.0, headless=True, plots=False,
                                           out_dir=tmp_path / "rt", on_tick=watcher.on_tick))
        if watcher.error is not None:
            raise watcher.error
    finally:
        watcher.close()
    assert summary["mode"] == "realtime"
    assert summary["steps"] == steps
    for block in ("estimation_error_m", "as_error_m"):
        for stat in ("settled_max", "settled_p95", "rms", "peak"):
            v = summary[block][stat]
            assert isinstance(v, float) and math.isfinite(v), (block, stat, v)
    assert summary["estimation_error_m"]["settled_max"] < 1.0, summary["estimation_error_m"]
    assert summary["bus"]["rejected"] == 0
    cmds = [m for a in ("a1", "a2") for m in watcher.cmds.get(a, [])]
    assert len(cmds) > 20
    assert all(m["ttl_s"] == cfg.service.cmd_ttl_s for m in cmds)
    assert {m["mode"] for m in cmds} >= {"velocity"}
    assert (tmp_path / "rt" / "ticks.csv").is_file()


def test_a_team_without_ranges_circles_the_aging_estimate_then_holds_position() -> None:
    """Every range lost from tick 0: for ``ranges_lost_hold_s`` the team circles its (aging)
    estimate, then it holds position, and the event is in the log, on the bus and in summary.json."""
    cfg = quick_failsafe_config(seed=3)
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, dropout_probability=1.0),
                      service=dataclasses.replace(cfg.service, ranges_lost_hold_s=2.0))
    watcher = CommandWatcher(cfg)
    try:
        summary = run_sitl(cfg, RunOptions(steps=50, speed=math.inf, headless=True, plots=False,
                                           on_tick=watcher.on_tick))
        if watcher.error is not None:
            raise watcher.error
        for a in ("a1", "a2"):
            modes = watcher.modes(a)
            first_hold = modes.index("hold")
            assert "velocity" in modes[:first_hold]  # circling at first
            assert 18 <= first_hold <= 23, first_hold  # 2 s of 0.1 s ticks (the first answer is tick 0 or 1)
            assert "velocity" not in modes[first_hold:], modes[first_hold:]
        lost = [e for e in summary["failsafe_events"] if e["trigger"] == "ranges_lost"]
        assert lost and lost[0]["action"] == "hold"
    finally:
        watcher.close()
