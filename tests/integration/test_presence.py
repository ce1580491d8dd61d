"""Agents joining and leaving at run time (``service.accept_new_agents``), over loopback Zenoh.

A real-time service and SITL world run (agents a1, a2 encircle ``target``). From its own
session, an extra agent ``x1`` declares its liveliness token and publishes odometry and
ranges near the target, as an external vehicle would: it must get commands and appear in
the team of the estimates; when its token goes it must leave the team. With
``accept_new_agents = false`` it must get nothing and be counted as ``unknown_agent``.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest

from groundstation.app.run import peer_settings, with_loopback_port
from groundstation.bus import Bus
from groundstation.config import Config, paper_scenario
from groundstation.wire.protocol import Keys
from integration.stack_helpers import Stack, wait_until

X1 = "x1"
OFFSET_M = (0.0, -1.5)  # where x1 sits relative to the target


def realtime_config(accept: bool, **service: Any) -> Config:
    cfg = with_loopback_port(paper_scenario())
    return cfg.replace(service=dataclasses.replace(cfg.service, mode="realtime", accept_new_agents=accept,
                                                   **service))


class Observer:
    """A plain session watching the estimates (published by the service, which it connects to)."""

    def __init__(self, cfg: Config, opened: list[Bus]) -> None:
        self.bus = Bus(peer_settings(cfg.zenoh), Keys(cfg.zenoh.prefix), name="observer")
        opened.append(self.bus)
        self.bus.open()
        self._lock = threading.Lock()
        self.estimates: list[dict[str, Any]] = []
        self.bus.subscribe(self.bus.keys.estimate("target"), self._on_estimate)

    def _on_estimate(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        with self._lock:
            self.estimates.append(msg)

    def teams(self, since: int = 0) -> list[list[str]]:
        with self._lock:
            return [list(m.get("team", [])) for m in self.estimates[since:]]

    def count(self) -> int:
        with self._lock:
            return len(self.estimates)


class ExternalAgent:
    """Agent ``x1`` on its own session: token, odom and range at 20 Hz near the target, records its commands.

    Its range sensor is the SITL world's true target position (``sense``): the world's session
    is another peer of the service, and peers do not relay, so ground truth is not on its bus.
    """

    def __init__(self, cfg: Config, sense: Callable[[], tuple[float, float]], opened: list[Bus]) -> None:
        self.bus = Bus(peer_settings(cfg.zenoh), Keys(cfg.zenoh.prefix), name=X1)
        opened.append(self.bus)
        self.bus.open()
        self.sense = sense
        self.cmds: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name=X1, daemon=True)
        self.error: BaseException | None = None
        self.bus.subscribe(self.bus.keys.cmd(X1), self._on_cmd)

    def _on_cmd(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        with self._lock:
            self.cmds.append(msg)

    def n_cmds(self) -> int:
        with self._lock:
            return len(self.cmds)

    def start(self) -> None:
        assert self.bus.wait_for_presence(self.bus.keys.alive_service(), 10.0)
        self.bus.declare_token(self.bus.keys.alive_agent(X1))
        self._thread.start()

    def _main(self) -> None:
        keys = self.bus.keys
        seq = 0
        t0 = time.monotonic()
        try:
            while not self._stop.wait(0.05):
                tx, ty = self.sense()
                x, y = tx + OFFSET_M[0], ty + OFFSET_M[1]
                t = time.monotonic() - t0
                self.bus.publish("odom", keys.odom(X1), {"v": 1, "t": t, "seq": seq, "x": x, "y": y, "z": 1.0,
                                                         "yaw": 0.0, "vx": 0.0, "vy": 0.0, "vz": 0.0,
                                                         "frame": "world"})
                self.bus.publish("range", keys.range(X1, "target"), {
                    "v": 1, "t": t, "seq": seq, "range_m": math.hypot(x - tx, y - ty), "sigma_m": 0.0})
                seq += 1
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    def stop_publishing(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        if self.error is not None:
            raise self.error

    def leave(self) -> None:
        """Stop publishing and close the session (its token goes with it)."""
        self.stop_publishing()
        self.bus.close()


def target_of(st: Stack) -> Callable[[], tuple[float, float]]:
    tgt = st.runner.world.targets["target"]
    return lambda: (float(tgt.position_m[0]), float(tgt.position_m[1]))


def running(make_stack: Callable[..., Stack], cfg: Config) -> Stack:
    st = make_stack(cfg)
    st.start_service()
    st.start_world()
    return st


def test_agent_joins_at_run_time_and_leaves_when_its_token_goes(
        make_stack: Callable[..., Stack], buses: list[Bus]) -> None:
    st = running(make_stack, realtime_config(accept=True))
    obs = Observer(st.cfg, buses)
    assert wait_until(lambda: obs.count() > 5, 10.0)
    assert all(sorted(t) == ["a1", "a2"] for t in obs.teams()), "x1 is not there yet"

    x1 = ExternalAgent(st.cfg, target_of(st), buses)
    joined_from = obs.count()
    x1.start()
    assert wait_until(lambda: x1.n_cmds() >= 5, 10.0), "x1 got no commands"
    assert wait_until(lambda: any(X1 in t for t in obs.teams(joined_from)), 10.0), "x1 never in the team"
    three = [t for t in obs.teams(joined_from) if X1 in t]
    assert all(sorted(t) == ["a1", "a2", X1] for t in three), three
    assert st.service.teams["target"].members == ["a1", "a2", X1]
    with x1._lock:
        cmds = list(x1.cmds)
    assert all(c["ttl_s"] == st.cfg.service.cmd_ttl_s for c in cmds)
    assert any(c["mode"] == "velocity" for c in cmds)
    assert all(math.isfinite(c["vx"]) and math.isfinite(c["vy"]) for c in cmds)

    x1.leave()
    left_from = obs.count()
    assert wait_until(lambda: X1 not in st.service.teams["target"].members, 10.0), "x1 never left"
    assert wait_until(lambda: any(sorted(t) == ["a1", "a2"] for t in obs.teams(left_from)), 10.0)
    first_without = left_from + next(i for i, t in enumerate(obs.teams(left_from)) if X1 not in t)
    assert wait_until(lambda: obs.count() >= first_without + 10, 10.0)
    later = obs.teams(first_without)
    assert all(sorted(t) == ["a1", "a2"] for t in later), later
    assert st.service.agents[X1].team is None and not st.service.agents[X1].alive
    assert any(f"agent {X1!r} left" in e and "liveliness token is gone" in e for e in st.service.events), \
        st.service.events[-5:]


def test_silent_agent_is_dropped_after_drop_after_s(make_stack: Callable[..., Stack], buses: list[Bus]) -> None:
    st = running(make_stack, realtime_config(accept=True, drop_after_s=0.5))
    obs = Observer(st.cfg, buses)
    x1 = ExternalAgent(st.cfg, target_of(st), buses)
    x1.start()
    assert wait_until(lambda: X1 in st.service.teams["target"].members and x1.n_cmds() > 0, 10.0)
    x1.stop_publishing()  # silent, but its token stays
    assert wait_until(lambda: X1 not in st.service.teams["target"].members, 10.0), "the silent agent stayed"
    assert st.service.agents[X1].alive, "its token is still declared"
    assert any(f"agent {X1!r} left" in e and "silent for" in e for e in st.service.events), st.service.events[-5:]
    n = obs.count()
    assert wait_until(lambda: obs.count() >= n + 10, 10.0)
    assert all(X1 not in t for t in obs.teams(n))


def test_unknown_agent_is_refused_when_new_agents_are_not_accepted(
        make_stack: Callable[..., Stack], buses: list[Bus]) -> None:
    st = running(make_stack, realtime_config(accept=False))
    obs = Observer(st.cfg, buses)
    x1 = ExternalAgent(st.cfg, target_of(st), buses)
    x1.start()
    since = obs.count()
    stats = st.svc_bus.stats
    assert wait_until(lambda: stats.rejected_by_reason["unknown_agent"] >= 20, 10.0), stats
    assert wait_until(lambda: obs.count() >= since + 20, 10.0), "the team stopped being estimated"
    x1.stop_publishing()
    assert x1.n_cmds() == 0
    assert X1 not in st.service.agents
    assert st.service.teams["target"].members == ["a1", "a2"]
    assert all(sorted(t) == ["a1", "a2"] for t in obs.teams())
    assert stats.rejected == sum(stats.rejected_by_reason.values())
    assert set(stats.rejected_by_reason) == {"unknown_agent"}, stats.rejected_by_reason


@pytest.fixture(autouse=True)
def _no_thread_left_behind() -> Any:
    before = set(threading.enumerate())
    yield
    # the stacks' threads and the agents' threads end at teardown (daemon threads would hide a hang)
    assert wait_until(lambda: all(not t.is_alive() or t in before or t.name.startswith(("Dummy", "pyo3"))
                                  for t in threading.enumerate()), 10.0), [
        t.name for t in threading.enumerate() if t not in before]
