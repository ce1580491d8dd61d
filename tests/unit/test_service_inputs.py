"""The service's handling of valid-but-wrong inputs, without Zenoh: its bus callbacks are called
directly with a recording stand-in for the bus, on a fake clock [s]. (The same over real Zenoh:
tests/integration/test_hostile_inputs.py.)"""

from __future__ import annotations

import dataclasses
from collections import Counter
from typing import Any

import numpy as np
import pytest

from groundstation.config import Config, paper_scenario
from groundstation.service.service import Service
from groundstation.wire.protocol import Keys


class FakeBus:
    """What the service uses of a Bus: keys, reject (counted), publish (recorded)."""

    def __init__(self) -> None:
        self.keys = Keys("gs")
        self.rejected: Counter[str] = Counter()
        self.published: list[tuple[str, str, dict[str, Any]]] = []

    def reject(self, key: str, reason: str, detail: str) -> None:
        self.rejected[reason] += 1

    def publish(self, kind: str, key: str, msg: dict[str, Any]) -> None:
        self.published.append((kind, key, msg))


def make(mode: str, **service: Any) -> tuple[Service, FakeBus, list[float]]:
    base = paper_scenario()
    cfg: Config = base.replace(service=dataclasses.replace(base.service, mode=mode, **service))
    bus = FakeBus()
    now = [50.0]
    svc = Service(cfg, bus, clock=lambda: now[0])  # type: ignore[arg-type]
    for a in ("a1", "a2"):
        svc._on_presence(f"gs/alive/agent/{a}", True)
    return svc, bus, now


def odom(svc: Service, aid: str, t: float, x: float, y: float, tick: int | None = None) -> None:
    msg = {"v": 1, "t": t, "seq": 0, "x": x, "y": y, "z": 1.0, "yaw": 0.0, "vx": 0.0, "vy": 0.0, "vz": 0.0}
    if tick is not None:
        msg["tick"] = tick
    svc._on_agent_msg("odom", {"agent": aid}, msg)


def rng(svc: Service, aid: str, t: float, r: float, tick: int | None = None) -> None:
    msg = {"v": 1, "t": t, "seq": int(t * 10), "range_m": r, "sigma_m": 0.0}
    if tick is not None:
        msg["tick"] = tick
    svc._on_agent_msg("range", {"agent": aid, "target": "target"}, msg)


def test_lockstep_a_tick_from_far_ahead_is_rejected_and_does_not_block_the_barrier() -> None:
    svc, bus, _ = make("lockstep")
    svc._on_clock("clock", {}, {"t": 0.5, "tick": 5})
    for aid, y in (("a1", 1.2), ("a2", 2.4)):
        odom(svc, aid, 0.5, 0.0, y, tick=5)
        rng(svc, aid, 0.5, y, tick=5)
    odom(svc, "a1", 0.5, 0.0, 1.2, tick=5000)  # forged, after the honest one of tick 5
    assert bus.rejected["tick_ahead"] == 1
    assert svc.agents["a1"].odom["tick"] == 5  # type: ignore[index]
    odom(svc, "a2", 0.6, 40.0, 2.4, tick=6)  # a teleport, stamped like the honest tick-6 sample
    assert bus.rejected["teleport"] == 1
    assert svc._have_tick(6, ["a2"], {}) and not svc._have_tick(6, ["a1"], {})  # received counts, accepted or not
    assert svc._have_tick(5, ["a1"], {"a1": ["target"]})
    commanded = svc.step(5, 0.5, tick=5)
    assert sorted(commanded) == ["a1", "a2"]  # neither the forgery nor the teleport replaced tick 5's odometry
    svc.step(6, 0.6, tick=6)
    holds = [m for k, key, m in bus.published if k == "cmd" and key.endswith("/a2/cmd") and m["mode"] == "hold"]
    assert holds, "a2, whose tick-6 odometry was rejected, is held"
    codes = [m["code"] for k, _, m in bus.published if k == "event"]
    assert codes.count("implausible_time") == 1 and codes.count("implausible_position") == 1


def test_lockstep_odometry_stamped_far_from_the_clock_time_is_rejected() -> None:
    svc, bus, _ = make("lockstep")
    svc._on_clock("clock", {}, {"t": 1.0, "tick": 10})
    odom(svc, "a1", 1.0, 0.0, 1.2, tick=10)
    odom(svc, "a1", 1e12, 0.0, 1.2, tick=10)
    assert bus.rejected["time_ahead"] == 1
    svc._on_clock("clock", {}, {"t": 1.1, "tick": 11})
    odom(svc, "a1", 1.1, 0.0, 1.2, tick=11)
    assert svc.agents["a1"].odom["t"] == 1.1 and svc.agents["a1"].history.at(1.1) == pytest.approx((0.0, 1.2))  # type: ignore[index]


def test_realtime_future_stamp_zero_range_and_their_counts() -> None:
    svc, bus, now = make("realtime")
    for k in range(10):
        now[0] = 50.0 + 0.05 * k
        odom(svc, "a1", 0.05 * k, 0.0, 1.2)
    odom(svc, "a1", 1e12, 0.0, 1.2)
    now[0] += 0.05
    odom(svc, "a1", 0.5, 0.1, 1.2)
    assert svc.agents["a1"].history.at(0.5) == pytest.approx((0.1, 1.2))
    rng(svc, "a1", 0.5, 0.0)
    rng(svc, "a1", 0.5, 1.2)
    assert svc.agents["a1"].ranges["target"][0]["range_m"] == 1.2
    assert svc.rejected_by_reason == {"time_ahead": 1, "range_too_small": 1} == dict(bus.rejected)
    assert svc.input_report()["by_agent"] == {"a1": {"time_ahead": 1, "range_too_small": 1}}
    rng(svc, "a1", 0.5, 0.0)  # a second one: counted, not reported again
    codes = [m["code"] for m in svc._outbox]
    assert codes.count("implausible_range") == 1 and svc.rejected_by_reason["range_too_small"] == 2


def test_outside_agents_default_refused_then_admitted_by_id_and_joining_only_with_odometry() -> None:
    svc, bus, _ = make("realtime")
    odom(svc, "ghost", 0.0, 0.0, 0.0)
    rng(svc, "ghost", 0.0, 12.0)
    assert "ghost" not in svc.agents and bus.rejected["unknown_agent"] == 2
    svc, bus, _ = make("realtime", admit_agents=("ext1",))
    st = {"v": 1, "t": 0.0, "seq": 0, "armed": True, "flying": True, "mode": "flying", "link_ok": True,
          "target": "target"}
    svc._on_agent_msg("status", {"agent": "ext1"}, st)
    assert svc.agents["ext1"].team is None and svc.agents["ext1"].wants == "target"
    odom(svc, "ext1", 0.0, 0.0, 3.0)
    assert svc.agents["ext1"].team == "target" and svc.teams["target"].members == ["a1", "a2", "ext1"]
    svc._on_agent_msg("status", {"agent": "ext2"}, st)
    assert "ext2" not in svc.agents


def test_status_only_agents_are_capped_never_join_and_are_forgotten() -> None:
    svc, bus, now = make("realtime", accept_new_agents=True, max_unknown_agents=4, drop_after_s=2.0)
    st = {"v": 1, "t": 0.0, "seq": 0, "armed": True, "flying": True, "mode": "flying", "link_ok": True,
          "target": "target"}
    for i in range(100):
        svc._on_agent_msg("status", {"agent": f"s{i}"}, st)
    assert sorted(a for a in svc.agents if a.startswith("s")) == ["s0", "s1", "s2", "s3"]
    assert bus.rejected["too_many_agents"] == 96 and svc.teams["target"].members == ["a1", "a2"]
    now[0] += 2.5
    svc._drop_silent(now[0])
    assert set(svc.agents) == {"a1", "a2"}


def test_an_outside_agents_range_the_configured_estimate_contradicts_is_left_out() -> None:
    svc, bus, now = make("realtime", accept_new_agents=True)
    svc._trusted_estimate = lambda team: np.array([0.0, 0.0])  # type: ignore[method-assign]
    for aid, (x, y) in (("a1", (0.0, 1.2)), ("a2", (0.0, -2.4)), ("ext1", (3.0, 0.0))):
        odom(svc, aid, 0.0, x, y)
    rng(svc, "a1", 0.0, 1.2)
    rng(svc, "a2", 0.0, 2.4)
    rng(svc, "ext1", 0.0, 3.4)  # 0.4 m off: inside the 1 m gate
    assert svc.teams["target"].members == ["a1", "a2", "ext1"]
    svc.step(0, now[0], None, step_s=0.1)
    assert svc.rejected_by_reason["range_inconsistent"] == 0
    assert "ext1" in svc.teams["target"].estimate_agents
    now[0] += 0.05
    rng(svc, "ext1", 0.1, 12.0)  # 9 m off
    svc.step(1, now[0], None, step_s=0.1)
    svc.step(2, now[0], None, step_s=0.1)  # the same range again: counted once
    assert svc.rejected_by_reason["range_inconsistent"] == 1 == bus.rejected["range_inconsistent"]
    n = len(bus.published)
    svc.step(3, now[0], None, step_s=0.1)  # (real time: no new range, no estimator update)
    assert not any(k == "estimate" and m["agents"] != ["a1", "a2", "ext1"] for k, _, m in bus.published[n:])
    rng(svc, "a1", 0.1, 1.2)
    rng(svc, "a2", 0.1, 2.4)
    svc.step(4, now[0], None, step_s=0.1)
    assert svc.teams["target"].estimate_agents == ["a1", "a2"]  # the estimator was given no range of ext1
    # a configured agent's range is never checked this way
    rng(svc, "a1", 0.2, 12.0)
    svc.step(5, now[0], None, step_s=0.1)
    assert svc.rejected_by_reason["range_inconsistent"] == 1


def test_a_flood_of_refused_ids_is_counted_but_reported_a_bounded_number_of_times() -> None:
    svc, bus, _ = make("realtime")  # outside agents not admitted (the default)
    st = {"v": 1, "t": 0.0, "seq": 0, "armed": True, "flying": True, "mode": "flying", "link_ok": True}
    for i in range(500):
        svc._on_agent_msg("status", {"agent": f"s{i}"}, st)
    assert bus.rejected["unknown_agent"] == 500 == svc.rejected_by_reason["unknown_agent"]
    refused = [m for m in svc._outbox if m["code"] == "agent_refused"]
    assert len(refused) == 17 and "agent" not in refused[-1]  # 16 by name, then one for the rest
    assert set(svc.agents) == {"a1", "a2"} and len(svc._refused_ids) == 17


def _round_brute_force(svc: Service) -> tuple[bool, bool]:
    """What the real-time round waits for, worked out from scratch (the service keeps it up to date)."""
    waiting = [tr.id for team in svc.teams.values() for a in team.members
               if (tr := svc.agents.get(a)) is not None and tr.alive and tr.odom is not None]
    return bool(waiting), bool(waiting) and all(a in svc._odom_since_step for a in waiting)


def test_realtime_round_state_follows_arrivals_presence_and_outside_agents() -> None:
    """The real-time loop's 'every agent has sent new odometry' is kept incrementally (it is asked on every
    message); after each change of who is waited for it must be what a full recount gives."""
    svc, _bus, now = make("realtime", accept_new_agents=True, drop_after_s=1.0)
    steps: list[tuple[str, Any]] = [
        ("odom", ("a1", 49.95, 0.0, 0.0)), ("odom", ("a2", 49.95, 1.0, 0.0)),  # a round completes
        ("new_round", None),
        ("odom", ("a1", 50.05, 0.0, 0.0)),  # half a round
        ("presence", ("a2", False)),  # a2 leaves: the round is a1 alone, and complete
        ("new_round", None),
        ("odom", ("a2", 50.15, 1.0, 0.0)),  # odometry before its token: not waited for yet
        ("presence", ("a2", True)),  # its token: waited for from now on
        ("new_round", None),
        ("odom", ("a1", 50.15, 0.0, 0.0)),  # a1 alone is not the whole round any more
        ("odom", ("a2", 50.2, 1.0, 0.0)),
        ("new_round", None),
        ("presence", ("x9", True)), ("odom", ("x9", 50.25, 2.0, 0.0)),  # an outside agent, in no team yet
        ("odom", ("a1", 50.25, 0.0, 0.0)), ("odom", ("a2", 50.25, 1.0, 0.0)),
        ("status", ("x9", "target")),  # it joins: 3 to wait for, x9 already in the round
        ("new_round", None),
        ("odom", ("a1", 50.35, 0.0, 0.0)), ("odom", ("x9", 50.35, 2.0, 0.0)),
        ("odom", ("a1", 50.35, 0.0, 0.0)),  # again in the round: counted once
        ("wait", 1.5), ("odom", ("a1", 50.35 + 1.5, 0.0, 0.0)),
        ("drop_silent", None),  # a2 and x9 silent for 1.5 s: dropped, their tokens still there
    ]
    seen: list[tuple[bool, bool]] = []
    sizes: list[int] = []
    for what, arg in steps:
        now[0] += 0.01
        if what == "odom":
            odom(svc, *arg)
        elif what == "presence":
            svc._on_presence(f"gs/alive/agent/{arg[0]}", arg[1])
        elif what == "wait":
            now[0] += arg
        elif what == "drop_silent":
            svc._drop_silent(now[0])
        elif what == "status":
            svc._on_agent_msg("status", {"agent": arg[0]}, {"v": 1, "t": now[0], "seq": 0, "armed": True,
                                                             "flying": True, "mode": "in_air", "link_ok": True,
                                                             "target": arg[1]})
        else:
            with svc._odom_cond:
                svc._new_round()
        got = svc._round_state()
        assert got == _round_brute_force(svc), f"after {what} {arg}"
        seen.append(got)
        sizes.append(len(svc._round_ids or ()))
    assert (True, True) in seen and (True, False) in seen  # both states were reached
    assert sizes[[w for w, _a in steps].index("status")] == 3  # x9 joined the round
    assert sizes[-1] == 1  # a2 and x9 dropped as silent


def test_realtime_telemetry_waits_in_the_inbox_and_counts_as_received_on_arrival() -> None:
    """While the real-time loop runs, telemetry is applied on its thread between steps, each sample as of
    when it arrived (the inbox's stamp), not when the loop got to it."""
    svc, _bus, now = make("realtime")
    svc._inbox_on = True
    svc._receive(lambda: odom(svc, "a1", 49.99, 0.0, 0.0), 120)
    assert svc.agents["a1"].odom is None  # queued, not applied on the receiving thread
    now[0] += 0.2  # the loop is busy stepping for 0.2 s
    svc._apply_inbox()
    tr = svc.agents["a1"]
    assert tr.odom is not None and tr.odom_rx_s == 50.0
    svc._inbox_on = False
    svc._receive(lambda: odom(svc, "a2", 50.19, 1.0, 0.0), 120)  # the loop is not running: applied at once
    assert svc.agents["a2"].odom_rx_s == 50.2


def test_a_step_publishes_its_commands_then_calls_on_commanded_then_the_estimates() -> None:
    """The vehicles (and lockstep's world, through ``tick_done``) wait for the commands, observers for the
    estimates: the step puts the commands out, says so (``on_commanded``, with the agents commanded), and only
    then builds and publishes the estimates."""
    svc, bus, _ = make("lockstep")
    svc._on_clock("clock", {}, {"t": 0.5, "tick": 5})
    for aid, y in (("a1", 1.2), ("a2", 2.4)):
        odom(svc, aid, 0.5, 0.0, y, tick=5)
        rng(svc, aid, 0.5, y, tick=5)
    seen: list[tuple[list[str], list[str]]] = []
    commanded = svc.step(5, 0.5, tick=5,
                         on_commanded=lambda who: seen.append((sorted(who), [k for k, _, _ in bus.published])))
    assert sorted(commanded) == ["a1", "a2"]
    assert seen == [(["a1", "a2"], ["cmd", "cmd"])]  # called once, after both commands, before the estimate
    kinds = [k for k, _, _ in bus.published]
    assert kinds[:2] == ["cmd", "cmd"] and "estimate" in kinds[2:]
    est = next(m for k, _, m in bus.published if k == "estimate")
    assert est["tick"] == 5 and est["team"] == ["a1", "a2"] and est["seq"] == 0
