"""``service.on_agent_lost``: when an agent leaves its team, the rest re-space (``respace``, the default)
or hold until an operator resumes or the agent returns (``hold``). The service's bus callbacks are
called directly, in lockstep ticks, with a recording stand-in for the bus (over real Zenoh:
tests/integration/test_agent_lost_hold.py)."""

from __future__ import annotations

import dataclasses
import time

import pytest
from test_service_inputs import FakeBus, make, odom, rng

from groundstation.config import ConfigError, check, paper_scenario
from groundstation.service.service import Service


def tick(svc: Service, bus: FakeBus, k: int, agents: tuple[str, ...] = ("a1", "a2")) -> dict[str, str]:
    """One lockstep tick k (t = 0.1 k) with odometry and ranges of ``agents``; the mode commanded to each."""
    t = 0.1 * k
    svc._on_clock("clock", {}, {"t": t, "tick": k})
    for i, aid in enumerate(agents):
        odom(svc, aid, t, 0.0, 1.2 * (i + 1), tick=k)
        rng(svc, aid, t, 1.2 * (i + 1), tick=k)
    n = len(bus.published)
    svc.step(k, t, tick=k)
    return {key.split("/")[-2]: m["mode"] for kind, key, m in bus.published[n:] if kind == "cmd"}


def codes(svc: Service, bus: FakeBus) -> list[str]:
    svc.flush_events()
    return [m["code"] for kind, _, m in bus.published if kind == "event"]


def acks(bus: FakeBus) -> list[dict]:
    deadline = time.monotonic() + 2.0  # answered from a thread of its own
    while time.monotonic() < deadline and not any(k == "control_ack" for k, _, _ in bus.published):
        time.sleep(0.005)
    return [m for kind, _, m in bus.published if kind == "control_ack"]


def control(svc: Service, action: str, seq: int, agents: list[str] | None = None) -> None:
    msg = {"v": 1, "t": 0.0, "seq": seq, "id": f"r{seq}", "action": action}
    if agents is not None:
        msg["agents"] = agents
    svc._on_control("control", {"sid": "operator"}, msg)


def test_respace_is_the_default_the_rest_fly_on() -> None:
    svc, bus, _ = make("lockstep")
    assert svc.cfg.service.on_agent_lost == "respace"
    assert tick(svc, bus, 1) == {"a1": "velocity", "a2": "velocity"}
    svc._on_presence("gs/alive/agent/a2", False)
    assert tick(svc, bus, 2, ("a1",)) == {"a1": "velocity"}
    assert "failsafe_agent_lost" not in codes(svc, bus)


def test_hold_until_an_operator_resumes_then_the_rest_fly_re_spaced() -> None:
    svc, bus, _ = make("lockstep", on_agent_lost="hold")
    assert tick(svc, bus, 1) == {"a1": "velocity", "a2": "velocity"}
    svc._on_presence("gs/alive/agent/a2", False)
    assert codes(svc, bus).count("failsafe_agent_lost") == 1
    for k in range(2, 6):
        assert tick(svc, bus, k, ("a1",)) == {"a1": "hold"}, k
    control(svc, "hold", 1)  # not the service's to answer
    control(svc, "resume", 2)
    (ack,) = acks(bus)
    assert (ack["source"], ack["ok"], ack["agents"], ack["id"]) == ("service", True, ["a1"], "r2")
    assert codes(svc, bus).count("failsafe_agent_lost_resume") == 1
    assert tick(svc, bus, 6, ("a1",)) == {"a1": "velocity"}
    control(svc, "resume", 2)  # a replay: ignored, not answered
    control(svc, "start", 3)  # nothing held any more: answered, not done
    time.sleep(0.2)
    assert [(a["id"], a["ok"]) for a in acks(bus)] == [("r2", True), ("r3", False)]


def test_hold_until_the_lost_agent_returns() -> None:
    svc, bus, _ = make("lockstep", on_agent_lost="hold")
    assert tick(svc, bus, 1) == {"a1": "velocity", "a2": "velocity"}
    svc._on_presence("gs/alive/agent/a1", False)
    assert tick(svc, bus, 2, ("a2",)) == {"a2": "hold"}
    control(svc, "start", 1, agents=["x9"])  # for another team's agents: nothing released
    assert acks(bus)[0]["ok"] is False
    svc._on_presence("gs/alive/agent/a1", True)
    assert tick(svc, bus, 3) == {"a1": "velocity", "a2": "velocity"}
    assert codes(svc, bus).count("failsafe_agent_lost_resume") == 1


def test_on_agent_lost_is_validated() -> None:
    cfg = paper_scenario()
    bad = cfg.replace(service=dataclasses.replace(cfg.service, on_agent_lost="land"))
    with pytest.raises(ConfigError, match=r"service\.on_agent_lost: must be 'respace' or 'hold'"):
        check(bad)
