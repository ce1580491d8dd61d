"""A world too large for one ``truth`` or ``clock`` message (16 KiB; 1000 agents) publishes them in parts
(docs/protocol.md, ``truth`` and ``clock``): every part is a valid message; the recorder merges a tick's truth
parts and the lockstep service a tick's clock parts into what one message would have said."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from test_service_inputs import FakeBus

from groundstation.app.recorder import Recorder
from groundstation.config import multi_team_scenario
from groundstation.drivers.sitl_runner import CLOCK_PART_AGENTS, TRUTH_PART_ENTRIES, clock_parts, truth_parts
from groundstation.service.service import Service
from groundstation.sitl.build import build_world
from groundstation.wire.protocol import encode, validate

N_TEAMS = 500


def test_truth_and_clock_parts_are_valid_and_whole() -> None:
    world = build_world(multi_team_scenario(N_TEAMS, 2))
    truth = world.truth()
    truth["jumped"] = ["target3"]
    parts = truth_parts(truth)
    assert len(parts) == math.ceil(3 * N_TEAMS / TRUTH_PART_ENTRIES) > 1
    for i, p in enumerate(parts):
        encode("truth", {"v": 1, "t": 1.0, "seq": i, **p})  # under the size limit, valid
        assert p["parts"] == len(parts) and p["tick"] == truth["tick"]
    assert {k: v for p in parts for k, v in p["targets"].items()} == truth["targets"]
    assert {k: v for p in parts for k, v in p["agents"].items()} == truth["agents"]
    assert [p["jumped"] for p in parts] == [["target3"]] + [[]] * (len(parts) - 1)
    small = build_world(multi_team_scenario(2, 2)).truth()
    assert truth_parts(small) == [small]  # what fits goes as before, without parts
    agents = list(world.vehicles)
    ranges = {a: [f"target{i // 2}"] for i, a in enumerate(agents)}
    cparts = clock_parts(agents, ranges)
    assert len(cparts) == math.ceil(2 * N_TEAMS / CLOCK_PART_AGENTS)
    for i, p in enumerate(cparts):
        encode("clock", {"v": 1, "t": 1.0, "seq": i, "tick": 0, "dt_s": 0.1, **p})
    assert [a for p in cparts for a in p["agents"]] == agents
    assert {a: t for p in cparts for a, t in p["ranges"].items()} == ranges
    assert clock_parts(agents[:4], ranges) == [{"agents": agents[:4], "ranges": ranges}]

    rec = Recorder(FakeBus())  # type: ignore[arg-type]
    for i, p in enumerate(parts):
        rec._on_msg("truth", {}, validate("truth", {"v": 1, "t": 1.0, "seq": i, **p}))
    got = rec._ticks[truth["tick"]].truth
    assert got is not None and got["targets"] == truth["targets"] and got["agents"] == truth["agents"]
    assert got["jumped"] == ["target3"] and rec.jumps["target3"] == [truth["tick"]]


def test_the_lockstep_service_merges_a_ticks_clock_parts() -> None:
    cfg = multi_team_scenario(N_TEAMS, 2)
    svc = Service(cfg, FakeBus())  # type: ignore[arg-type]
    agents = [a.id for a in cfg.agents]
    ranges = {a: [f"target{i // 2}"] for i, a in enumerate(agents)}
    msgs: list[dict[str, Any]] = [{"v": 1, "t": 0.5, "seq": i, "tick": 5, "dt_s": 0.1, **p}
                                  for i, p in enumerate(clock_parts(agents, ranges))]
    nxt = {"v": 1, "t": 0.6, "seq": 9, "tick": 6, "dt_s": 0.1, "agents": agents[:2]}
    for m in msgs[1:]:
        svc._clock_q.put(m)
    svc._clock_q.put(nxt)
    whole = svc._whole_clock(msgs[0])
    assert whole["agents"] == agents and whole["ranges"] == ranges and whole["tick"] == 5
    assert svc._clock_q.get_nowait() is nxt  # the next tick's clock stays for the next round
    # a part of another tick in place of the missing one: the tick steps with what came, the other waits
    svc._clock_q.put(nxt)
    part = svc._whole_clock(msgs[0])
    assert part["agents"] == msgs[0]["agents"] and svc._clock_q.get_nowait() is nxt
    # no part comes: the wait ends after lockstep_timeout_s
    svc.cfg = svc.cfg.replace(service=dataclasses.replace(svc.cfg.service, lockstep_timeout_s=0.05))
    assert svc._whole_clock(msgs[0])["agents"] == msgs[0]["agents"]


def test_tick_done_of_more_agents_than_a_list_holds_comes_in_parts_and_the_world_waits_for_all() -> None:
    import threading
    from types import SimpleNamespace

    from groundstation.drivers.sitl_runner import SimRunner
    from groundstation.service.service import TICK_DONE_PART_AGENTS, tick_done_parts

    agents = [f"a{i}" for i in range(2 * TICK_DONE_PART_AGENTS + 5)]  # > 1024: one list cannot name them
    for teams in (None, ("target0", "target2")):
        parts = tick_done_parts(7, agents, teams)
        assert len(parts) == 3 and [a for p in parts for a in p["agents"]] == agents
        for i, p in enumerate(parts):
            msg = validate("tick_done", {"v": 1, "t": 0.7, "seq": i, **p})  # each a valid message
            assert msg["parts"] == 3 and msg["tick"] == 7 and msg.get("teams") == (None if teams is None
                                                                                    else list(teams))
    assert tick_done_parts(7, agents[:4], None) == [{"tick": 7, "agents": agents[:4]}]  # as before: no parts
    assert tick_done_parts(7, [], None) == [{"tick": 7, "agents": []}]
    long_ids = [f"agent-{i:03d}-" + "x" * 50 for i in range(400)]  # 400 ids of 61 characters: over 16 KiB in one
    parts = tick_done_parts(7, long_ids, None)
    assert len(parts) == 3 and [a for p in parts for a in p["agents"]] == long_ids  # (25 KiB of ids)
    for i, p in enumerate(parts):
        encode("tick_done", {"v": 1, "t": 0.7, "seq": i, **p})  # each under the size limit

    # the world (SimRunner's own handlers, on a stand-in world) counts a tick answered only with every part
    runner = SimRunner.__new__(SimRunner)
    runner.world = SimpleNamespace(tick=7, vehicles=set(agents))  # type: ignore[assignment]
    runner._done, runner._parts_left, runner._cond = {}, {}, threading.Condition()
    runner._teams_here = frozenset({"target0"})
    for p in tick_done_parts(7, agents, None)[:2]:
        runner._on_tick_done("tick_done", {}, p)
    assert not runner._covered(7)  # the third part (its agents' commands) is still to come
    runner._on_tick_done("tick_done", {}, tick_done_parts(7, agents, None)[2])
    assert runner._covered(7) and runner._done[7][1] == agents
    # sharded: each shard's parts are counted on their own
    runner._teams_here = frozenset({"target0", "target1"})
    a_parts, b_parts = tick_done_parts(8, agents, ("target0",)), tick_done_parts(8, agents[:3], ("target1",))
    for p in a_parts[:2] + b_parts:
        runner._on_tick_done("tick_done", {}, p)
    assert not runner._covered(8)
    runner._on_tick_done("tick_done", {}, a_parts[2])
    assert runner._covered(8)
