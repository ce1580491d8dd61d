"""Garbage on every key of the contract must change nothing, and must be counted.

During a lockstep dry run a separate Zenoh session (connected to the service's endpoint)
puts raw garbage on every key of the v1 contract, on keys with invalid ids and on keys
outside the contract. The run must be identical to a clean run of the same seed, and the
summary must count every garbage message that reached a subscriber as rejected, by reason.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.app.run import RunOptions, peer_settings, run_sitl, with_loopback_port
from groundstation.bus import Bus, free_loopback_port
from groundstation.config import Config, ZenohSettings, paper_scenario
from groundstation.core.target import TargetParams
from groundstation.drivers.fleet import fly_now, sitl_fleet
from groundstation.sitl.world import SimVehicle, SimWorld
from groundstation.wire.protocol import MAX_PAYLOAD_BYTES, Keys, ProtocolError, decode
from integration.stack_helpers import assert_same_run_file, wait_until

SEED = 3
STEPS = 150
FIRST_ROUND_TICK = 10
LAST_ROUND_TICK = 100  # leaves 50 ticks for the last garbage to be delivered before the counts are read
ROUND_EVERY = 3

COMMON: dict[str, Any] = {"v": 1, "t": 1.0, "seq": 0}
VALID: dict[str, dict[str, Any]] = {
    "odom": {**COMMON, "x": 1.0, "y": 2.0, "z": 1.0, "yaw": 0.0, "vx": 0.0, "vy": 0.0, "vz": 0.0, "tick": 5},
    "range": {**COMMON, "range_m": 2.0, "sigma_m": 0.0, "tick": 5},
    "status": {**COMMON, "armed": True, "flying": True, "mode": "flying", "link_ok": True},
    "cmd": {**COMMON, "mode": "velocity", "vx": 5.0, "vy": 5.0, "vz": 0.0, "yaw": 0.0, "ttl_s": 10.0, "tick": 5},
    "estimate": {**COMMON, "x": 50.0, "y": 50.0, "cov": [[1.0, 0.0], [0.0, 1.0]], "min_info_eig": 1.0,
                 "health": "ok", "agents": ["a1", "a2"], "tick": 5},
    "clock": {**COMMON, "tick": 5, "dt_s": 0.1, "agents": ["a1", "a2"]},
    "tick_done": {**COMMON, "tick": 5, "agents": ["a1", "a2"]},
    "truth": {**COMMON, "tick": 5, "targets": {"target": {"x": 9.0, "y": 9.0}},
              "agents": {"a1": {"x": 0.0, "y": 0.0, "z": 1.0}}, "jumped": ["target"]},
    "event": {**COMMON, "level": "error", "source": "garbage", "text": "nothing happened"},
}

K = Keys("gs")
# key -> the kind its payloads would be decoded as
CONTRACT_KEYS: dict[str, str] = {
    K.odom("a1"): "odom", K.range("a1", "target"): "range", K.status("a1"): "status", K.cmd("a1"): "cmd",
    K.odom("a2"): "odom", K.range("a2", "target"): "range", K.status("a2"): "status", K.cmd("a2"): "cmd",
    K.estimate("target"): "estimate", K.clock(): "clock", K.tick_done(): "tick_done", K.truth(): "truth",
    K.event(): "event",
}
# keys that no payload can make valid: invalid ids and keys outside the contract (all under gs/)
BAD_KEYS: dict[str, str] = {
    "gs/agent/bad id/odom": "odom",
    "gs/agent/a1/range/bad id": "range",
    "gs/target/bad id/estimate": "estimate",
    f"gs/agent/{'x' * 65}/cmd": "cmd",
    "gs/agent/a1/unknown": "odom",
    "gs/agent/a1/range/target/extra": "range",
    "gs/agent/a1": "odom",
    "gs/target/target/unknown": "estimate",
    "gs/service/other": "tick_done",
    "gs/nobody/listens/here": "event",
}

# Keys whose garbage must reach at least one subscriber on the service's session in a dry run,
# whatever the subscriptions look like in detail: the service reads every agent's odom, range
# and status and (lockstep) the clock; the recorder reads truth, estimates, commands and events;
# a key with a bad id in the agent or target chunk matches any wildcard subscription of its kind.
# (gs/service/tick_done is read only by the SITL world, whose session is another peer of the
# service: peers do not relay for each other, so garbage put by a peer of the service does not
# reach it; test_driver_host_ignores_garbage_commands puts garbage straight to a driver host.)
MUST_REACH = {k for k, kind in CONTRACT_KEYS.items() if kind != "tick_done"} | {
    "gs/agent/bad id/odom", "gs/agent/a1/range/bad id", "gs/target/bad id/estimate", f"gs/agent/{'x' * 65}/cmd"}
# Messages whose count differs between two clean runs of one seed (the end of the run: the answer to
# the final tick, the last commands around shutdown).
JITTER = 24


def garbage_payloads(kind: str) -> list[tuple[str, bytes]]:
    """(what, bytes) pairs, none of them a valid ``kind`` message."""
    valid = VALID[kind]

    def js(d: object) -> bytes:
        return json.dumps(d).encode()

    def with_(**changes: Any) -> bytes:
        d = copy.deepcopy(valid)
        d.update(changes)
        return js(d)

    missing = {k: v for k, v in valid.items() if k != "t"}
    text = json.dumps(valid)
    return [
        ("not JSON", b"this is not JSON {"),
        ("empty", b""),
        ("NaN literal", text.replace('"t": 1.0', '"t": NaN').encode()),
        ("Infinity literal", text.replace('"t": 1.0', '"t": -Infinity').encode()),
        ("overflowing number", text.replace('"t": 1.0', '"t": 1e999').encode()),
        ("wrong type", with_(t="soon")),
        ("bool as number", with_(seq=True)),
        ("negative seq", with_(seq=-1)),
        ("missing field", js(missing)),
        ("only the version", b'{"v": 1}'),
        ("version 2", with_(v=2)),
        ("version true", with_(v=True)),
        ("oversize", with_(pad="x" * (MAX_PAYLOAD_BYTES + 1024))),
        ("not UTF-8", b'{"v": 1, "t": "\xff\xfe", "seq": 0}'),
        ("JSON array", js([valid])),
        ("JSON string", b'"hello"'),
        ("deep nesting", b"[" * 12_000),
    ]


def garbage_round() -> list[tuple[str, bytes]]:
    return [(key, p) for key, kind in {**CONTRACT_KEYS, **BAD_KEYS}.items() for _, p in garbage_payloads(kind)]


def test_every_garbage_message_is_invalid() -> None:
    """Self-check of the fixture: the protocol rejects every (key, payload) of a round."""
    for key, payload in garbage_round():
        kind = {**CONTRACT_KEYS, **BAD_KEYS}[key]
        with pytest.raises(ProtocolError):
            K.classify(key)
            decode(kind, payload)
    # and the valid bases really are valid (so that "version 2" or "oversize" test one thing)
    for kind, msg in VALID.items():
        decode(kind, json.dumps(msg).encode())


class Garbler:
    """Puts a round of garbage from its own thread each time the world asks for one."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.sent: Counter[str] = Counter()
        self.rounds = 0
        self._due = 0
        self._cond = threading.Condition()
        self._closed = False
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._main, name="garbler", daemon=True)

    def on_tick(self, k: int) -> None:  # RunOptions.on_tick: called by the world after every tick
        if FIRST_ROUND_TICK <= k < LAST_ROUND_TICK and (k - FIRST_ROUND_TICK) % ROUND_EVERY == 0:
            with self._cond:
                self._due += 1
                self._cond.notify_all()
        elif k == LAST_ROUND_TICK:
            self.finish()

    def finish(self) -> None:
        """Let the thread put the rounds due and end; wait for it."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self.thread.join(timeout=30.0)

    def _main(self) -> None:
        try:
            if not self.bus.wait_for_presence(self.bus.keys.alive_service(), 20.0):
                raise RuntimeError("the garbage session never reached the service")
            payloads = garbage_round()
            while True:
                with self._cond:
                    self._cond.wait_for(lambda: self._due > 0 or self._closed)
                    if self._due == 0:
                        return
                    self._due -= 1
                for i, (key, data) in enumerate(payloads):
                    self.bus.put_raw(key, data)
                    self.sent[key] += 1
                    if i % 25 == 24:
                        time.sleep(0.001)  # put_raw drops on congestion: do not flood the queue
                self.rounds += 1
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc


def seeded(seed: int) -> Config:
    cfg = with_loopback_port(paper_scenario())
    return cfg.replace(sim=dataclasses.replace(cfg.sim, seed=seed))


def test_garbage_on_every_key_changes_nothing_and_is_counted(tmp_path: Path) -> None:
    clean_dir, dirty_dir = tmp_path / "clean", tmp_path / "garbage"
    clean = run_sitl(seeded(SEED), RunOptions(steps=STEPS, speed=math.inf, headless=True, out_dir=clean_dir,
                                              plots=False))
    assert clean["bus"]["rejected"] == 0

    cfg = seeded(SEED)
    with Bus(peer_settings(cfg.zenoh), Keys(cfg.zenoh.prefix), name="garbage") as gbus:
        garbler = Garbler(gbus)
        garbler.thread.start()
        try:
            dirty = run_sitl(cfg, RunOptions(steps=STEPS, speed=math.inf, headless=True, out_dir=dirty_dir,
                                             plots=False, on_tick=garbler.on_tick))
        finally:
            garbler.finish()
    if garbler.error is not None:
        raise garbler.error

    expected_rounds = len(range(FIRST_ROUND_TICK, LAST_ROUND_TICK, ROUND_EVERY))
    assert garbler.rounds == expected_rounds
    must_reach = sum(n for key, n in garbler.sent.items() if key in MUST_REACH)
    assert must_reach > 0

    # the run is exactly the clean one: the same trajectory, the same estimates, row by row
    # (the service's answer to the extra final tick is racy: see assert_same_run_file)
    assert_same_run_file(dirty_dir / "ticks.csv", clean_dir / "ticks.csv", STEPS)
    assert_same_run_file(dirty_dir / "agents.csv", clean_dir / "agents.csv", STEPS)
    assert dirty["jumps"] == clean["jumps"]
    assert dirty["lockstep_timeouts"] == 0
    assert abs(dirty["bus"]["published"] - clean["bus"]["published"]) <= JITTER, "garbage made something publish"

    # ... and every piece of garbage that reached a subscriber was rejected: at least once for each
    # message that must have reached one, and every sample received beyond the clean run's was rejected
    rejected = dirty["bus"]["rejected"]
    assert rejected >= must_reach
    garbage_received = dirty["bus"]["received"] - clean["bus"]["received"]
    assert abs(garbage_received - rejected) <= JITTER, (garbage_received, rejected)
    reasons = dirty["rejected_by_reason"]
    assert sum(reasons.values()) == dirty["bus"]["rejected"]
    for reason in ("not_json", "not_finite", "bad_version", "too_large", "not_utf8", "not_object",
                   "missing_field", "bad_type", "out_of_range", "bad_id", "bad_key"):
        assert reasons.get(reason, 0) > 0, (reason, reasons)
    assert "unknown_agent" not in reasons  # garbage is rejected before the service looks at it


# --------------------------------------------------------------------------- the drivers' side


def test_driver_host_ignores_garbage_commands() -> None:
    """In the dry run garbage cannot reach the world's session; here it is put straight to a DriverHost."""
    world = SimWorld(dt_s=0.1, vehicles={"v1": SimVehicle("v1", np.zeros(3))},
                     targets={"target": TargetParams(jumps_enabled=False)}, seed=0)
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    with Bus(ZenohSettings(listen=(ep,)), name="host") as hbus, \
            Bus(ZenohSettings(listen=(), connect=(ep,)), name="garbage") as gbus:
        fleet = sitl_fleet(hbus, world, land_after_s=1.0)
        fly_now(fleet, 1.0)
        host = fleet.host
        keys = hbus.keys
        assert gbus.wait_for_presence(keys.alive_agent("v1"), 10.0)

        # Bus.put_raw puts with Zenoh's default congestion control (drop): under load a put can be lost,
        # and puts made before the garbage session knows the host's subscription go nowhere. So every
        # payload is put until it has arrived.
        for what, data in garbage_payloads("cmd") * 2:
            def delivered(before: int = hbus.stats.received, data: bytes = data) -> bool:
                gbus.put_raw(keys.cmd("v1"), data)
                return wait_until(lambda: hbus.stats.received > before, 0.5)

            assert wait_until(delivered, 15.0, period_s=0.0), f"{what}: never reached the host"
        assert wait_until(lambda: hbus.stats.rejected == hbus.stats.received, 5.0), hbus.stats
        assert hbus.stats.received >= 2 * len(garbage_payloads("cmd"))
        assert set(hbus.stats.rejected_by_reason) >= {"not_json", "not_finite", "bad_version", "too_large",
                                                      "not_utf8", "not_object", "missing_field", "bad_type"}
        assert host.commands_received == 0 and host.gate("v1").command is None
        host.tick(world.t_s)
        world.advance()
        assert host.last_action("v1").value == "hold"
        assert np.allclose(world.vehicles["v1"].position_m, [0.0, 0.0, 1.0])

        # a valid command after all that garbage is still obeyed
        good = json.dumps({**VALID["cmd"], "vx": 1.0, "vy": 0.0, "ttl_s": 1.0}).encode()

        def obeyed() -> bool:
            gbus.put_raw(keys.cmd("v1"), good)
            return wait_until(lambda: host.commands_received >= 1, 0.5)

        assert wait_until(obeyed, 15.0, period_s=0.0)
        host.tick(world.t_s)
        world.advance()
        assert host.last_action("v1").value == "velocity"
        assert world.vehicles["v1"].position_m[0] == pytest.approx(0.1)
        host.shutdown("test over")
        fleet.close()
