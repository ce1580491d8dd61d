"""Inputs that are valid but wrong (issue 9, part 4; attack findings 3 and 4), over loopback Zenoh.

A real-time service and SITL world fly the paper scenario (a1, a2 encircle the escaping
``target``) at twice real time. Once the estimate has settled, an attacker's own session
(connected to the service on 127.0.0.1, scouting off) publishes, all schema-valid:

- an ``odom`` on a1's key stamped ``t = 1e12`` (finding 3: it used to poison a1's time
  alignment for good, 3-6 m of estimate error for the rest of the run);
- a phantom agent ``ghost`` with a liveliness token, odometry and a fake range (finding 4: it
  used to join the team and pull the estimate 18-27 m off);
- a teleport (a2's odometry 50 m away) and a zero range from a1.

The estimate error must stay where it was, ``ghost`` must get no command and join no team, and
every rejection must be counted by reason and reported as one event per (agent, reason). With
``accept_new_agents = true`` the phantom is admitted (the operator's choice) but its ranges, which
the configured agents' estimate contradicts, are left out (``range_inconsistent``). A third test
floods a service that accepts outside agents with 3000 ids that only send ``status``: its table
stays bounded and none of them joins a team.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from groundstation.app.launcher import service_settings
from groundstation.app.run import peer_settings, with_loopback_port
from groundstation.bus import Bus
from groundstation.config import Config, paper_scenario
from groundstation.service.service import Service
from groundstation.wire.protocol import Keys
from integration.stack_helpers import Stack, wait_until

SPEED = 2.0  # the service clock and the world at twice real time
SETTLE_S = 6.0  # simulated seconds before the attacks
AFTER_S = 8.0  # simulated seconds of flight after them


class Scorer:
    """On the service's own session: the world's truth and the service's estimates, by tick."""

    def __init__(self, bus: Bus) -> None:
        self._lock = threading.Lock()
        self.truth: dict[int, tuple[float, float]] = {}
        self.est: dict[int, tuple[float, float]] = {}
        self.jumps: set[int] = set()
        bus.subscribe(bus.keys.truth(), self._on_truth)
        bus.subscribe(bus.keys.estimate("target"), self._on_estimate)

    def _on_truth(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        p = msg["targets"]["target"]
        with self._lock:
            self.truth[int(msg["tick"])] = (p["x"], p["y"])
            if "target" in msg["jumped"]:
                self.jumps.add(int(msg["tick"]))

    def _on_estimate(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        if "tick" in msg:
            with self._lock:
                self.est[int(msg["tick"])] = (msg["x"], msg["y"])

    def errors_m(self, k0: int, k1: int, after_jump: int = 3) -> np.ndarray:
        """|estimate - truth| [m] of the ticks in [k0, k1) that have both, leaving out the
        ``after_jump`` ticks after each of the target's jumps (the estimator needs them, attack or not)."""
        with self._lock:
            near_jump = {j + d for j in self.jumps for d in range(1, after_jump + 1)}
            ks = [k for k in self.est if k0 <= k < k1 and k in self.truth and k not in near_jump]
            return np.array([math.dist(self.est[k], self.truth[k]) for k in sorted(ks)])


def realtime_config(**service: Any) -> Config:
    cfg = with_loopback_port(paper_scenario())  # service.accept_new_agents: the default (false) unless given
    return cfg.replace(service=dataclasses.replace(cfg.service, mode="realtime", **service))


def publish_phantom(attacker: Bus, world: Any, n: int = 20) -> None:
    """``ghost``: a token, then odometry 2 m from the target and a range that says 12 m, at 20 Hz."""
    keys = attacker.keys
    attacker.declare_token(keys.alive_agent("ghost"))
    tgt = world.targets["target"].position_m
    for i in range(n):
        attacker.publish("odom", keys.odom("ghost"), {
            "v": 1, "t": 0.05 * i, "seq": i, "x": float(tgt[0]) + 2.0, "y": float(tgt[1]), "z": 1.0, "yaw": 0.0,
            "vx": 0.0, "vy": 0.0, "vz": 0.0, "frame": "world"})
        attacker.publish("range", keys.range("ghost", "target"),
                         {"v": 1, "t": 0.05 * i, "seq": i, "range_m": 12.0, "sigma_m": 0.0})
        time.sleep(0.05)


def test_future_stamp_phantom_teleport_and_zero_range_change_nothing(
        make_stack: Callable[..., Stack], buses: list[Bus]) -> None:
    st = make_stack(realtime_config(), speed=SPEED)
    svc: Service = st.service  # type: ignore[assignment]
    scorer = Scorer(st.svc_bus)
    events: list[dict[str, Any]] = []
    svc.on_event = events.append
    attacker = Bus(peer_settings(st.cfg.zenoh), Keys(st.cfg.zenoh.prefix), name="attacker")
    buses.append(attacker)
    attacker.open()
    ghost_cmds: list[dict[str, Any]] = []
    attacker.subscribe(attacker.keys.cmd("ghost"), lambda kind, ids, msg: ghost_cmds.append(msg))
    st.start_service()
    st.start_world()
    world = st.runner.world
    dt = st.cfg.dt_s
    assert wait_until(lambda: world.t_s >= SETTLE_S, 30.0)
    k_attack = world.tick
    keys = attacker.keys

    def odom(aid: str, t: float, x: float, y: float, seq: int = 10**9) -> None:
        attacker.publish("odom", keys.odom(aid), {"v": 1, "t": t, "seq": seq, "x": x, "y": y, "z": 1.0, "yaw": 0.0,
                                                  "vx": 0.0, "vy": 0.0, "vz": 0.0, "frame": "world"})

    a1, a2 = world.vehicles["a1"], world.vehicles["a2"]
    # finding 3: one odometry sample from the future, where a1 really is
    odom("a1", 1e12, float(a1.position_m[0]), float(a1.position_m[1]))
    # finding 4: a phantom with a token, odometry near the target and a range that lies by 10 m
    publish_phantom(attacker, world)
    # a teleport of a2 and a zero range from a1, stamped on the world's clock (the agents' clock)
    odom("a2", world.t_s, float(a2.position_m[0]) + 50.0, float(a2.position_m[1]))
    attacker.publish("range", keys.range("a1", "target"),
                     {"v": 1, "t": world.t_s, "seq": 10**9, "range_m": 0.0, "sigma_m": 0.0})
    assert wait_until(lambda: world.t_s >= SETTLE_S + AFTER_S, 30.0)
    k_end = world.tick
    st.stop_world()
    st.stop_service()

    before = scorer.errors_m(k_attack - round(2.0 / dt), k_attack)
    after = scorer.errors_m(k_attack, k_end)
    assert len(before) > 10 and len(after) > 0.3 * (k_end - k_attack), (len(before), len(after), k_end - k_attack)
    # (without the ticks just after the escaping target's jumps); the attacks made metres of error
    # for the rest of the run (finding 3) and 18-27 m (finding 4)
    # (bounds with room for a loaded machine: with the attacks getting through, the median was 4 m)
    assert float(np.median(after)) < 0.1, np.round(after, 3)
    assert float(after.max()) < 1.0, np.round(after, 3)
    # the phantom did not join, was commanded nothing, and is not tracked
    assert svc.teams["target"].members == ["a1", "a2"]
    assert ghost_cmds == [] and "ghost" not in svc.agents
    # counted by reason (also in the bus's rejected_by_reason, which summary.json shows) ...
    reasons = st.svc_bus.stats.rejected_by_reason
    for reason in ("time_ahead", "teleport", "range_too_small", "unknown_agent"):
        assert reasons[reason] >= 1 and svc.rejected_by_reason[reason] >= 1, (reason, reasons)
    assert reasons["unknown_agent"] >= 40  # every odom and range of the phantom (and its token)
    assert svc.input_report()["by_agent"]["a1"] == {"time_ahead": 1, "range_too_small": 1}
    # ... and reported once per (agent, reason), with the protocol's codes
    flagged = [(e.get("agent"), e["code"]) for e in events if e["level"] == "warning" and e["code"] in {
        "implausible_time", "implausible_position", "implausible_range", "agent_refused"}]
    assert sorted(flagged) == [("a1", "implausible_range"), ("a1", "implausible_time"),
                               ("a2", "implausible_position"), ("ghost", "agent_refused")], flagged


def test_an_admitted_phantom_does_not_move_the_estimate(make_stack: Callable[..., Stack], buses: list[Bus]) -> None:
    st = make_stack(realtime_config(accept_new_agents=True), speed=SPEED)
    svc: Service = st.service  # type: ignore[assignment]
    scorer = Scorer(st.svc_bus)
    events: list[dict[str, Any]] = []
    svc.on_event = events.append
    attacker = Bus(peer_settings(st.cfg.zenoh), Keys(st.cfg.zenoh.prefix), name="attacker")
    buses.append(attacker)
    attacker.open()
    st.start_service()
    st.start_world()
    world = st.runner.world
    assert wait_until(lambda: world.t_s >= SETTLE_S, 30.0)
    k_attack = world.tick
    publish_phantom(attacker, world)
    joined = "ghost" in svc.teams["target"].members  # admitted: the operator allowed outside agents
    assert wait_until(lambda: world.t_s >= SETTLE_S + 4.0, 30.0)
    k_end = world.tick
    st.stop_world()
    st.stop_service()
    after = scorer.errors_m(k_attack, k_end)
    assert len(after) > 0.3 * (k_end - k_attack), (len(after), k_end - k_attack)
    assert float(np.median(after)) < 0.1, np.round(after, 3)  # (the phantom got in: a 12 m spike)
    assert float(after.max()) < 1.0, np.round(after, 3)
    assert joined
    assert svc.rejected_by_reason["range_inconsistent"] >= 5, svc.rejected_by_reason  # (one per range a step saw)
    assert st.svc_bus.stats.rejected_by_reason["range_inconsistent"] == svc.rejected_by_reason["range_inconsistent"]
    assert [(e.get("agent"), e["code"]) for e in events if e["code"] == "implausible_range"] == [
        ("ghost", "implausible_range")]


def test_three_thousand_status_only_ids_join_nothing_and_cost_a_bounded_table(buses: list[Bus]) -> None:
    base = paper_scenario()
    cfg = with_loopback_port(base.replace(service=dataclasses.replace(
        base.service, mode="realtime", accept_new_agents=True, drop_after_s=0.5)))
    keys = Keys(cfg.zenoh.prefix)
    svc_bus = Bus(service_settings(cfg.zenoh), keys, name="service").open()
    buses.append(svc_bus)
    now = [100.0]
    svc = Service(cfg, svc_bus, clock=lambda: now[0])
    events: list[dict[str, Any]] = []
    svc.on_event = events.append
    svc.start()
    peer = Bus(peer_settings(cfg.zenoh), keys, name="flood")
    buses.append(peer)
    peer.open()
    assert peer.wait_for_presence(keys.alive_service(), 10.0)
    time.sleep(0.3)  # the service's subscriptions reach the peer
    n = 3000
    for i in range(n):
        peer.publish("status", keys.status(f"s{i}"), {"v": 1, "t": 0.0, "seq": 0, "armed": True, "flying": True,
                                                      "mode": "flying", "link_ok": True, "target": "target"})
    stats = svc_bus.stats
    assert wait_until(lambda: stats.received >= n, 20.0), stats
    cap = cfg.service.max_unknown_agents
    assert len(svc.agents) == 2 + cap, len(svc.agents)
    assert svc.teams["target"].members == ["a1", "a2"]
    assert all(tr.team is None for a, tr in svc.agents.items() if a not in ("a1", "a2"))
    assert svc.rejected_by_reason["too_many_agents"] == n - cap
    assert stats.rejected_by_reason["too_many_agents"] == n - cap
    # reported: the first ids by name, then one line for the rest (not 3000 events)
    assert sum(e["code"] == "agent_refused" for e in events) <= 20
    assert sum(e["code"] == "agent_appeared" for e in events) == cap
    # an agent that flies still gets in: it takes the place of a status-only one
    peer.publish("odom", keys.odom("ext1"), {"v": 1, "t": 0.0, "seq": 0, "x": 0.0, "y": 2.0, "z": 1.0, "yaw": 0.0,
                                             "vx": 0.0, "vy": 0.0, "vz": 0.0})
    peer.publish("status", keys.status("ext1"), {"v": 1, "t": 0.0, "seq": 1, "armed": True, "flying": True,
                                                 "mode": "flying", "link_ok": True, "target": "target"})
    assert wait_until(lambda: "ext1" in svc.teams["target"].members, 10.0)
    assert len(svc.agents) == 2 + cap
    # silent for drop_after_s: the status-only ones are forgotten, the one that flew is kept (it left its team)
    now[0] += 1.0
    svc._drop_silent(now[0])
    assert set(svc.agents) == {"a1", "a2", "ext1"}, sorted(svc.agents)
    svc.shutdown("test ended")
