"""Batches (issue 10, part 2; docs/protocol.md, Batches): a driver host may publish its vehicles' telemetry as
one batch per tick and the service answers it with one command batch per host per tick, beside single v1
messages. Lockstep runs over loopback Zenoh (service, SITL world, driver host and recorder as in a dry run):
all single, all batched, and mixed (some agents batched, the others single, in one run) give the same commands,
bit for bit, and the service answers each agent in the form it was sent."""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from typing import Any

import pytest

from groundstation.app.launcher import Stack
from groundstation.app.run import with_loopback_port
from groundstation.bus import Bus, loopback_pair
from groundstation.config import multi_team_scenario
from groundstation.wire.protocol import Keys

STEPS = 40


def lockstep_run(batch: bool, batch_agents: set[str] | None = None) -> dict[str, Any]:
    """A 4-agent (2 teams) lockstep run; what the host received (agent, tick, mode, velocity, yaw), the
    service's view of who sent batches, and the batch counters."""
    cfg = multi_team_scenario(2, 2)
    cfg = with_loopback_port(cfg.replace(service=dataclasses.replace(cfg.service, mode="lockstep"),
                                         zenoh=dataclasses.replace(cfg.zenoh, batch=batch)))
    stack = Stack(cfg, speed=math.inf, sitl_only=True)
    got: list[tuple[Any, ...]] = []
    seen_batches: dict[str, int] = {"telemetry": 0, "cmd": 0}
    lock = threading.Lock()
    try:
        stack.open(takeoff=True)
        host, runner, service = stack.host, stack.runner, stack.service
        assert runner is not None and service is not None and stack.drv_bus is not None
        host.batch_agents = batch_agents
        inner = host.on_command

        def on_command(aid: str, cmd: Any) -> None:
            with lock:
                got.append((aid, cmd.tick, cmd.mode, cmd.vx_mps, cmd.vy_mps, cmd.vz_mps, cmd.yaw_rad))
            if inner is not None:
                inner(aid, cmd)

        host.on_command = on_command

        def count(kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
            with lock:
                seen_batches["telemetry" if kind in ("odom", "range", "status") else "cmd"] += 1

        stack.drv_bus.subscribe(stack.keys.all_batch_cmd(), count)
        estimates: list[tuple[Any, ...]] = []

        def on_estimate(kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
            with lock:  # (an observer's session: over the wire, single or in the service's estimate batch)
                estimates.append((ids["target"], msg["tick"], msg["seq"], msg["x"], msg["y"], str(msg["cov"]),
                                  msg["health"], ids.get("host")))

        stack.drv_bus.subscribe(stack.keys.all_estimates(), on_estimate)
        stack.drv_bus.subscribe(stack.keys.all_batch_estimates(), on_estimate)
        stack.svc_bus.subscribe(stack.keys.all_batch_telemetry(), count)  # type: ignore[union-attr]
        svc = stack.start_service()
        done = threading.Event()
        stack.start_world(STEPS, math.inf, on_done=done.set)
        assert done.wait(120), "the lockstep run did not finish"
        assert svc.is_alive()
        time.sleep(0.2)
        return {"commands": sorted(c for c in got if c[1] is not None), "timeouts": runner.timeouts,
                "estimates": sorted(e[:-1] for e in estimates), "estimate_hosts": {e[-1] for e in estimates},
                "cmd_host": dict(service._cmd_host), "host_id": host.host_id,
                "batches_published": host.batches_published, "seen": dict(seen_batches),
                "rejected": stack.svc_bus.stats.rejected + stack.drv_bus.stats.rejected}  # type: ignore[union-attr]
    finally:
        stack.close("test ended")


@pytest.fixture(scope="module")
def single() -> dict[str, Any]:
    return lockstep_run(batch=False)


def test_single_messages_only(single: dict[str, Any]) -> None:
    assert single["timeouts"] == 0 and single["rejected"] == 0
    assert single["batches_published"] == 0 and single["cmd_host"] == {}
    assert single["seen"] == {"telemetry": 0, "cmd": 0}
    ticks = {c[1] for c in single["commands"]}
    assert len(ticks) >= STEPS - 1 and {c[0] for c in single["commands"]} == {"t0a0", "t0a1", "t1a0", "t1a1"}


def test_batched_gives_the_same_commands(single: dict[str, Any]) -> None:
    res = lockstep_run(batch=True)
    assert res["timeouts"] == 0 and res["rejected"] == 0
    assert res["batches_published"] >= STEPS  # one telemetry batch per tick (and the statuses)
    assert res["cmd_host"] == {a: res["host_id"] for a in ("t0a0", "t0a1", "t1a0", "t1a1")}
    assert res["seen"]["cmd"] >= 4 * (STEPS - 1)  # the commands came in batches
    assert res["commands"] == single["commands"]
    # the estimates came in the service's estimate batch, one per step, and are the single run's
    assert single["estimate_hosts"] == {None} and res["estimate_hosts"] == {"service"}
    assert len(res["estimates"]) >= 2 * (STEPS - 1)
    assert res["estimates"] == single["estimates"]


def test_a_tick_sent_in_slices_gives_the_same_commands(single: dict[str, Any], monkeypatch: pytest.MonkeyPatch
                                                       ) -> None:
    """A SITL link of more than ``TICK_CHUNK_AGENTS`` vehicles sends a tick's telemetry in several batches (each
    as soon as it is built): here 4 agents in slices of 3, so two telemetry batches a tick; the same commands
    and estimates as single messages."""
    from groundstation.drivers import sitl

    monkeypatch.setattr(sitl, "TICK_CHUNK_AGENTS", 3)
    res = lockstep_run(batch=True)
    assert res["timeouts"] == 0 and res["rejected"] == 0
    assert res["batches_published"] >= 2 * STEPS
    assert res["seen"]["telemetry"] >= 4 * STEPS  # (every item still arrives: counted per item)
    assert res["commands"] == single["commands"]
    assert res["estimates"] == single["estimates"]


def test_batched_and_single_mixed_in_one_run_give_the_same_commands(single: dict[str, Any]) -> None:
    res = lockstep_run(batch=True, batch_agents={"t0a0", "t1a1"})
    assert res["timeouts"] == 0 and res["rejected"] == 0
    assert res["cmd_host"] == {"t0a0": res["host_id"], "t1a1": res["host_id"]}  # t0a1 and t1a0 spoke single
    assert res["seen"]["cmd"] >= 2 * (STEPS - 1)
    assert res["commands"] == single["commands"]


@pytest.mark.parametrize("at_once", [False, True], ids=["item_by_item", "batch_handler"])
def test_a_bad_item_is_rejected_alone(at_once: bool) -> None:
    """A batch with one item that breaks the contract: that item is rejected under its own key (counted, logged),
    the others reach the handler as if they had come alone; with a ``batch_handler``, in one call, in order."""
    a, b = loopback_pair()
    keys = Keys()
    got: list[tuple[str, dict[str, str], dict[str, Any]]] = []
    calls: list[int] = []

    def at_once_handler(items: list[tuple[str, dict[str, str], dict[str, Any]]]) -> None:
        calls.append(len(items))
        got.extend(items)

    def never(kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        raise AssertionError(f"a batch item went to the per-item handler: {kind} {ids}")

    with Bus(a, keys, name="svc") as svc, Bus(b, keys, name="drv") as drv:
        if at_once:
            svc.subscribe(keys.all_batch_telemetry(), never, kinds=frozenset({"odom", "range"}),
                          batch_handler=at_once_handler)
        else:
            svc.subscribe(keys.all_batch_telemetry(), lambda kind, ids, msg: got.append((kind, ids, msg)),
                          kinds=frozenset({"odom", "range"}))
        time.sleep(0.3)
        odom = {"v": 1, "t": 1.0, "seq": 0, "x": 1.0, "y": 2.0, "z": 1.0, "yaw": 0.0, "vx": 0.0, "vy": 0.0,
                "vz": 0.0}
        items = [{"key": "agent/a1/odom", "msg": odom},
                 {"key": "agent/a1/range/target", "msg": {"v": 1, "t": 1.0, "seq": 0, "range_m": -1.0,
                                                          "sigma_m": 0.0}},
                 {"key": "agent/a2/status", "msg": {"v": 1, "t": 1.0, "seq": 0, "armed": True, "flying": True,
                                                    "mode": "in_air", "link_ok": True}},
                 {"key": "agent/a2/cmd", "msg": {"v": 1}},
                 {"key": "agent/a3/odom", "msg": {**odom, "x": 5.0}}]
        payload = json.dumps({"v": 1, "t": 1.0, "seq": 0, "items": items}).encode()
        drv.put_raw(keys.batch_telemetry("h1"), payload)
        deadline = time.monotonic() + 5
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)
        assert [(k, ids) for k, ids, _m in got] == [("odom", {"agent": "a1", "host": "h1"}),
                                                   ("odom", {"agent": "a3", "host": "h1"})]
        assert got[1][2]["x"] == 5.0
        assert svc.stats.rejected_by_reason == {"out_of_range": 1, "bad_key": 1}
        assert svc.stats.received == 5
        assert svc.last_rejection is not None
        assert svc.stats.handler_errors == 0
        if at_once:
            assert calls == [2]


def test_a_forged_command_batch_is_not_flown() -> None:
    """With the run's bus key, a driver host takes a command batch only signed by its service: an unsigned one
    on its batch key is rejected (``unsigned``) and none of its commands is flown."""
    cfg = multi_team_scenario(1, 2)
    cfg = with_loopback_port(cfg.replace(service=dataclasses.replace(cfg.service, mode="lockstep"),
                                         zenoh=dataclasses.replace(cfg.zenoh, batch=True)))
    stack = Stack(cfg, speed=math.inf, sitl_only=True)
    try:
        stack.open(takeoff=True)
        host, drv_bus = stack.host, stack.drv_bus
        assert drv_bus is not None and drv_bus.verifier is not None  # one process: a fresh key per run
        before = host.commands_received
        cmd = {"v": 1, "t": 1.0, "seq": 10**9, "mode": "velocity", "vx": 5.0, "vy": 0.0, "vz": 0.0, "yaw": None,
               "ttl_s": 1.0}
        payload = json.dumps({"v": 1, "t": 1.0, "seq": 0, "items": [
            {"key": f"agent/{aid}/cmd", "msg": cmd} for aid in host.agent_ids]}).encode()
        # put unsigned on the service's session: the one the driver host is connected to (peers do not forward)
        assert stack.svc_bus is not None
        stack.svc_bus.put_raw(stack.keys.batch_cmd(host.host_id), payload)
        deadline = time.monotonic() + 5
        while drv_bus.stats.rejected_by_reason.get("unsigned", 0) < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert drv_bus.stats.rejected_by_reason.get("unsigned", 0) >= 1
        assert host.commands_received == before
    finally:
        stack.close("test ended")
