"""Sharded service (issue 10 part 4, docs/scaling.md): a Zenoh router, 4 service shards and the SITL world, each
its own process (``groundstation router``, ``groundstation service --shard I/4``, ``groundstation sim``), on
loopback with scouting off, signed with a bus key file, fly a 4-team scenario in lockstep to exactly the
trajectories one service gives (bit for bit: each team's arithmetic is the same, whichever process does it).

The reference is the same config in one process (service and world over loopback Zenoh, as the dry run); the
sharded run's trajectories are the world's ``<p>/sim/truth``, read by an observer session on the router.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

import integration.test_bus_security as sec
from groundstation.app.config_toml import dump
from groundstation.app.launcher import Stack
from groundstation.app.run import with_loopback_port
from groundstation.bus import Bus, free_loopback_port, shard_token
from groundstation.config import Config, ZenohSettings, multi_team_scenario, owned_teams
from groundstation.wire.auth import write_key_file
from integration.stack_helpers import wait_until
from integration.test_bus_security import passwords, router, sessions  # noqa: F401 (fixtures)
from integration.test_command_auth import Scene

STEPS = 60
SHARDS = 4


def scenario() -> Config:
    """4 teams of 2, with range noise and dropouts (the estimators have something to do), lockstep."""
    cfg = multi_team_scenario(4, 2)
    return cfg.replace(sim=dataclasses.replace(cfg.sim, seed=5, steps=STEPS, range_noise_m=0.05,
                                               dropout_probability=0.1),
                       service=dataclasses.replace(cfg.service, mode="lockstep", lockstep_timeout_s=5.0))


def one_service(cfg: Config) -> dict[int, dict[str, Any]]:
    """Per tick, the world's truth (agents and targets) of a one-process lockstep run of ``cfg``."""
    stack = Stack(with_loopback_port(cfg), speed=math.inf, record=False, sitl_only=True)
    truths: dict[int, dict[str, Any]] = {}
    try:
        stack.open(takeoff=True)
        runner = stack.runner
        assert runner is not None
        runner.on_published = lambda tick, _t: truths.setdefault(tick, runner.world.truth())
        stack.start_service()
        done = threading.Event()
        stack.start_world(STEPS, math.inf, on_done=done.set)
        assert done.wait(120), "the one-service run did not finish"
        assert runner.timeouts == 0
    finally:
        stack.close("test ended")
    return truths


class Proc:
    """A ``groundstation`` subcommand in its own process, its stderr collected line by line."""

    def __init__(self, name: str, *args: str) -> None:
        self.name = name
        self.lines: list[str] = []
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.p = subprocess.Popen([sys.executable, "-m", "groundstation", *args], stdin=subprocess.DEVNULL,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.p.stderr is not None
        for line in self.p.stderr:
            self.lines.append(line.rstrip("\n"))

    def saw(self, text: str) -> bool:
        return any(text in line for line in self.lines)

    def wait_for(self, text: str, timeout_s: float = 30.0) -> None:
        ok = wait_until(lambda: self.saw(text) or self.p.poll() is not None, timeout_s, 0.02) and self.saw(text)
        assert ok, f"{self.name}: no {text!r} within {timeout_s} s; stderr:\n" + "\n".join(self.lines[-30:])

    def stop(self, timeout_s: float = 15.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._reader.join(5)
        return self.p.returncode


def test_four_shards_fly_the_trajectories_of_one_service(tmp_path: Path) -> None:
    cfg = scenario()
    assert [owned_teams(cfg.replace(service=dataclasses.replace(cfg.service, shards=SHARDS, shard=i)))
            for i in range(SHARDS)] == [("target0",), ("target1",), ("target2",), ("target3",)]
    reference = one_service(cfg)

    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    key_file = tmp_path / "bus.key"
    write_key_file(key_file)
    router_toml = tmp_path / "router.toml"
    router_toml.write_text(dump(cfg.replace(zenoh=ZenohSettings(listen=(ep,)))), encoding="utf-8")
    swarm = cfg.replace(zenoh=ZenohSettings(mode="client", listen=(), connect=(ep,), bus_key_file=str(key_file)),
                        service=dataclasses.replace(cfg.service, shards=SHARDS))
    swarm_toml = tmp_path / "swarm.toml"
    swarm_toml.write_text(dump(swarm), encoding="utf-8")

    procs: list[Proc] = []
    observer: Bus | None = None
    truths: dict[int, dict[str, Any]] = {}
    try:
        router = Proc("router", "router", "--config", str(router_toml))
        procs.append(router)
        router.wait_for("router: listening on")
        observer = Bus(ZenohSettings(mode="client", listen=(), connect=(ep,)), name="observer").open()
        observer.subscribe(observer.keys.truth(),
                           lambda kind, ids, msg: truths.setdefault(int(msg["tick"]), msg))
        shards = [Proc(f"shard{i}", "service", "--config", str(swarm_toml), "--shard", f"{i}/{SHARDS}")
                  for i in range(SHARDS - 1)]
        procs.extend(shards)
        sim = Proc("sim", "sim", "--config", str(swarm_toml), "--steps", str(STEPS), "--speed", "max")
        for i, sh in enumerate(shards):  # each shard says what it owns: one of the four teams, two agents
            sh.wait_for("service: lockstep")
            assert sh.saw(f"(shard {i}/{SHARDS}: 1 of {SHARDS} teams), 2 configured agent(s)"), sh.lines[:3]
        sim.wait_for("sim: waiting for the service")
        time.sleep(1.0)  # the world is up and waits for the last shard (without that, its team's ticks time out)
        assert sim.p.poll() is None and not sim.saw("sim: 8 agent(s)")
        shards.append(Proc(f"shard{SHARDS - 1}", "service", "--config", str(swarm_toml), "--shard",
                           f"{SHARDS - 1}/{SHARDS}"))
        procs.extend([shards[-1], sim])  # (stopped in reverse order: the world, the shards, the router)
        assert sim.p.wait(60) == 0, "\n".join(sim.lines[-30:])
        sim._reader.join(5)
        assert sim.saw(f"sim: done: {STEPS} ticks") and sim.saw("lockstep timeouts 0"), "\n".join(sim.lines[-10:])
        assert wait_until(lambda: STEPS in truths, 5.0)
    finally:
        codes = {p.name: p.stop() for p in reversed(procs)}
        if observer is not None:
            observer.close()
    assert all(c == 0 for c in codes.values()), codes
    for i, sh in enumerate(shards):  # each shard flew its own team and refused nobody
        assert sh.saw(f"steps; agents heard from: t{i}a0, t{i}a1") and not any(
            "refused" in line or "rejected" in line for line in sh.lines), "\n".join(sh.lines[-20:])
    ticks = sorted(t for t in reference if t < STEPS)
    assert ticks == list(range(STEPS))
    for t in ticks:
        got, want = truths[t], reference[t]
        assert got["agents"] == want["agents"], f"tick {t}: agents differ"
        assert got["targets"] == want["targets"], f"tick {t}: targets differ"
    # the formation moved (the comparison is not of agents at rest)
    p0, p1 = truths[0]["agents"]["t3a0"], truths[STEPS - 1]["agents"]["t3a0"]
    assert math.dist((p0["x"], p0["y"]), (p1["x"], p1["y"])) > 1.0


def test_a_host_flies_each_agent_from_its_own_shard_and_refuses_the_rest() -> None:
    """One driver host with agents of two shards (``max_services`` 2): each agent flies the signed commands of
    the shard session that first commanded it; a third session, another shard's session for a bound agent and
    an unsigned stranger are refused."""
    scene = Scene(ids=("v1", "v2", "v3"))
    try:
        host = scene.host
        host.max_services = 2
        shard_a, shard_b, third = (scene.bus(n, scene.key) for n in ("shard-a", "shard-b", "third"))
        stranger = scene.bus("stranger", None, mode="client")

        def send(bus: Bus, agent: str, vx_mps: float) -> None:
            def delivered() -> bool:
                before = scene.hbus.stats.received
                scene.cmd(bus, vx_mps, agent=agent)
                return wait_until(lambda: scene.hbus.stats.received > before, 0.5)

            assert wait_until(delivered, 10.0, period_s=0.0)

        send(shard_a, "v1", 1.0)
        send(shard_b, "v2", 2.0)
        scene.step(0.1)
        assert (scene.vx_of("v1"), scene.vx_of("v2")) == (pytest.approx(1.0), pytest.approx(2.0))
        assert host.bound_sids() == {"v1": shard_a.sid, "v2": shard_b.sid} and host.bound_sid is None
        send(third, "v3", 3.0)  # a third service session: more than max_services
        send(shard_b, "v1", -1.0)  # a shard commanding another shard's agent
        send(stranger, "v3", 4.0)
        send(shard_a, "v3", 0.5)  # a bound session may take an agent no one has commanded yet
        scene.step(0.1)
        assert host.refused["other_service"] == 2 and scene.hbus.stats.rejected_by_reason["unsigned"] >= 1
        assert host.bound_sids() == {"v1": shard_a.sid, "v2": shard_b.sid, "v3": shard_a.sid}
        assert (scene.vx_of("v1"), scene.vx_of("v3")) == (pytest.approx(1.0), pytest.approx(0.5))
    finally:
        scene.close()


def test_a_lost_shard_holds_its_own_agents_only_and_its_restart_flies_after_an_operator() -> None:
    """Shard 0 commands v1, shard 1 commands v2, each holding its token ``<p>/alive/shard/<i>``. Shard 0's
    session dies: v1 holds at once, v2 flies on. Shard 0 restarted (a new session) is refused for v1 until an
    operator resumes v1; then it is flown."""
    scene = Scene(ids=("v1", "v2"))
    try:
        host = scene.host
        host.max_services = 2
        host.shard_of = {"v1": 0, "v2": 1}
        host.watch_shards()
        shard_a, shard_b = (scene.bus(n, scene.key) for n in ("shard-a", "shard-b"))
        for i, b in enumerate((shard_a, shard_b)):
            b.declare_token(b.keys.alive_service())
            b.declare_token(shard_token(b.keys, i))
        scene.cmd(shard_a, 1.0, agent="v1")
        scene.cmd(shard_b, 2.0, agent="v2")
        assert wait_until(lambda: host.commands_received >= 2, 5.0)
        scene.step(0.1)
        assert (scene.vx_of("v1"), scene.vx_of("v2")) == (pytest.approx(1.0), pytest.approx(2.0))

        shard_a.close()
        assert wait_until(lambda: host.gate("v1").lost is not None, 5.0)
        scene.cmd(shard_b, 2.5, agent="v2")
        assert wait_until(lambda: host.commands_received >= 3, 5.0)
        scene.step(0.1)
        assert scene.vx_of("v1") == 0.0 and scene.vx_of("v2") == pytest.approx(2.5)
        assert host.gate("v2").lost is None

        restarted = scene.bus("shard-a-restarted", scene.key)
        restarted.declare_token(shard_token(restarted.keys, 0))
        scene.cmd(restarted, 3.0, agent="v1")
        assert wait_until(lambda: host.refused["other_service"] >= 1, 5.0)
        assert host.resume("test operator", ["v1"]) == ["v1"]
        scene.cmd(restarted, 3.0, agent="v1")
        assert wait_until(lambda: host.commands_received >= 4, 5.0)
        scene.step(0.1)
        assert scene.vx_of("v1") == pytest.approx(3.0)
        assert host.bound_sids() == {"v1": restarted.sid, "v2": shard_b.sid}
    finally:
        scene.close()


@pytest.mark.parametrize("outside", [False, True], ids=["own-keys", "wildcard"])
def test_a_shard_ignores_the_other_shards_agents_and_targets_without_rejecting_them(outside: bool) -> None:
    """Shard 0 of 2 on a real bus: another shard's agents' odometry, ranges, status and tokens, and an outside
    agent's range to another shard's target, are neither tracked, rejected, counted nor reported; its own agent's
    are taken. Both with its own agents' subscriptions and (admitting outside agents) with the wildcard one."""
    from groundstation.bus import loopback_pair
    from groundstation.service.service import Service

    cfg = multi_team_scenario(2, 2)
    cfg = cfg.replace(service=dataclasses.replace(cfg.service, shards=2, shard=0, mode="realtime",
                                                  accept_new_agents=outside))
    listen, connect = loopback_pair()
    with Bus(listen, name="shard0") as sbus, Bus(connect, name="agents") as abus:
        svc = Service(cfg, sbus)
        svc.start()
        assert svc.owned_teams == ("target0",) and set(svc.teams) == {"target0"}
        keys = abus.keys
        for aid in ("t1a0", "t0a0"):
            abus.declare_token(keys.alive_agent(aid))
        events: list[dict[str, Any]] = []
        svc.on_event = events.append

        def odom(aid: str, seq: int, x: float) -> None:
            abus.publish("odom", keys.odom(aid), {"v": 1, "t": 0.1 * seq, "seq": seq, "x": x, "y": 0.0, "z": 1.0,
                                                  "yaw": 0.0, "vx": 0.0, "vy": 0.0, "vz": 0.0, "frame": "world"})

        def has_odom(seq: int) -> bool:
            got = svc.agents["t0a0"].odom
            return got is not None and got["seq"] >= seq

        # the link first: t0a0's odometry until the service has one (samples put before the service's
        # subscription has reached this session are not delivered: a loaded machine lost all 20 once)
        seq0, deadline = 0, time.monotonic() + 10.0
        while not has_odom(0) and time.monotonic() < deadline:
            odom("t0a0", seq0, 0.0)
            seq0 += 1
            time.sleep(0.02)
        assert has_odom(0)
        for seq in range(seq0, seq0 + 20):
            odom("t1a0", seq, 30.0)
            abus.publish("range", keys.range("t1a0", "target1"), {"v": 1, "t": 0.1 * seq, "seq": seq,
                                                                  "range_m": 2.0, "sigma_m": 0.1})
            abus.publish("range", keys.range("ext1", "target1"), {"v": 1, "t": 0.1 * seq, "seq": seq,
                                                                  "range_m": 2.0, "sigma_m": 0.1})
            odom("t0a0", seq, 0.0)
        assert wait_until(lambda: has_odom(seq0 + 19) and svc.agents["t0a0"].alive, 10.0)
        time.sleep(0.3)  # (the last samples of the other agents, sent before t0a0's, are in by now)
        assert "t1a0" not in svc.agents and "ext1" not in svc.agents
        assert sbus.stats.rejected == 0 and not svc.rejected_by_reason
        assert not [e for e in events if e.get("agent") in ("t1a0", "ext1")]
        svc.shutdown("test over")


def test_the_access_control_lets_service_identities_declare_shard_tokens_and_no_one_else(
        passwords: Path, router: Any, sessions: Any) -> None:  # noqa: F811 (the fixtures)
    """With ``zenoh.access_control`` (passwords): two service identities (two shards) declare their shard
    tokens, which reach a watcher; an agent's identity declaring a shard token is denied at the router."""
    ep = router(users_file=str(passwords / "users.txt"),
                access_control={"enabled": True, "service": ["service", "a2"], "agents": {"a1": "a1"},
                                "observers": ["obs"]})

    def who(name: str) -> ZenohSettings:
        return sec.client(ep, user=name, password_file=str(passwords / f"{name}.pw"))

    watcher = sessions.open(who("obs"), "observer")
    tokens: list[tuple[str, bool]] = []
    watcher.watch_presence(f"{sec.KEYS.prefix}/alive/shard/*", lambda key, alive: tokens.append((key, alive)))
    sessions.open(who("a1"), "a1-host").declare_token(shard_token(sec.KEYS, 0))  # an agent's host as shard 0: denied
    for i, name in enumerate(("service", "a2")):
        sessions.open(who(name), f"shard{i + 1}").declare_token(shard_token(sec.KEYS, i + 1))
    assert wait_until(lambda: len(tokens) >= 2, sec.CROSS_S), tokens
    time.sleep(sec.NOT_CROSS_S)
    assert sorted(k for k, alive in tokens if alive) == [shard_token(sec.KEYS, 1), shard_token(sec.KEYS, 2)]
