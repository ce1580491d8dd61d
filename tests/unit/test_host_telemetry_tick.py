"""``DriverHost.telemetry_tick`` (a SITL link's whole tick at once) queues exactly what ``ranges`` then
``odometry``, one agent after the other, queue: the same keys, bytes, sequence numbers and published-range
lists, through rotated and NED frames, dropped readings, an unknown agent, and a message its schema refuses
(NaN, out of range), which is refused alone and named, as one by one; batching off, it is the one-by-one path.
The SITL world's ``sense_many`` gives what ``sense`` gives agent after agent, draws included."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from groundstation.config import ZenohSettings, multi_team_scenario
from groundstation.core.failsafe import CommandGate
from groundstation.core.frames import IDENTITY, FrameParams, VehicleFrame
from groundstation.drivers.base import Odometry, RangeReading
from groundstation.drivers.host import DriverHost, _Slot
from groundstation.sitl.build import build_world
from groundstation.wire.protocol import Keys


class _Vehicle:
    def __init__(self, agent_id: str) -> None:
        self.agent_id = agent_id


class _Bus:
    """What the host uses of a Bus here: keys, settings, verifier, publish (kept, encoded as the Bus would)."""

    def __init__(self, batch: bool) -> None:
        self.keys = Keys("gs")
        self.settings = ZenohSettings(batch=batch)
        self.verifier = None
        self.published: list[tuple[str, str, Any]] = []

    def publish(self, kind: str, key: str, msg: Any) -> None:
        from groundstation.wire.protocol import encode_message

        self.published.append((kind, key, encode_message(kind, msg)[0]))


FRAMES = [IDENTITY, VehicleFrame(FrameParams(origin_m=(3.0, -1.0, 0.5), yaw_rad=0.7)),
          VehicleFrame(FrameParams(origin_m=(1.0, 2.0, 0.0), convention="ned"))]


def _host(batch: bool) -> DriverHost:
    h = DriverHost(_Bus(batch), clock=lambda: 12.5)  # type: ignore[arg-type]
    for i in range(6):
        aid = f"a{i}"
        h._slots[aid] = _Slot(vehicle=_Vehicle(aid), frame=FRAMES[i % 3], gate=CommandGate(3.0))  # type: ignore[arg-type]
    return h


def _tick(k: int) -> dict[str, Any]:
    ids = ["a0", "a1", "ghost", "a2", "a3", "a4", "a5"]
    pos = [[0.5 * i + k, -1.25 * i, 1.0 + 0.1 * k] for i in range(len(ids))]
    vel = [[0.1 * i, -0.2, 0.05 * k] for i in range(len(ids))]
    yaw = [0.3 * i - 2.0 + 0.1 * k for i in range(len(ids))]
    who = [0, 0, 1, 2, 3, 4, 5, 6]
    tids = ["t0", "t1", "t0", "t0", "t1", "t0", "t1", "t0"]
    rng: list[float | None] = [3.0 + k, None, 4.5, 2.0, 7.25 + 0.01 * k, 1.0, 9.0, 2.5]
    if k == 2:
        pos[3][0] = math.nan  # a2's odometry is refused (NaN) ...
        rng[6] = 2e5  # ... and a4's range (beyond MAX_RANGE_M)
    return {"t_s": 1.0 + 0.1 * k, "agent_ids": ids, "positions_m": pos, "yaws_rad": yaw, "velocities_mps": vel,
            "ranges": (who, tids, rng), "range_sigma_m": 0.05, "tick": k}


def _one_by_one(h: DriverHost, a: dict[str, Any]) -> None:
    who, tids, rng = a["ranges"]
    per: dict[int, list[RangeReading]] = {}
    for i, tid, r in zip(who, tids, rng, strict=True):
        if r is not None:
            per.setdefault(i, []).append(RangeReading(a["t_s"], tid, r, a["range_sigma_m"], a["tick"]))
    for i, readings in per.items():
        h.ranges(a["agent_ids"][i], readings)
    for aid, p, yaw, v in zip(a["agent_ids"], a["positions_m"], a["yaws_rad"], a["velocities_mps"], strict=True):
        h.odometry(aid, Odometry(a["t_s"], tuple(p), yaw, tuple(v), 0.0, "simulation", a["tick"]))


def _published(h: DriverHost) -> list[tuple[str, str, Any]]:
    return [(kind, key.replace(h.host_id, "HOST"), data) for kind, key, data in h.bus.published]  # type: ignore


@pytest.mark.parametrize("batch", [True, False])
def test_a_tick_at_once_is_the_one_by_one_path(batch: bool) -> None:
    fast, ref = _host(batch), _host(batch)
    for k in range(4):
        fast.telemetry_tick(**_tick(k), position_sigma_m=0.0, position_source="simulation")
        _one_by_one(ref, _tick(k))
        assert [(key, kind, data) for key, kind, data, _st in fast._pending] == \
               [(key, kind, data) for key, kind, data, _st in ref._pending]
        assert fast.take_published_ranges() == ref.take_published_ranges()
        assert _published(fast) == _published(ref)
        assert {a: s.seq for a, s in fast._slots.items()} == {a: s.seq for a, s in ref._slots.items()}
        assert [(s.speed_mps, s.errors, s.last_error) for s in fast._slots.values()] == \
               [(s.speed_mps, s.errors, s.last_error) for s in ref._slots.values()]
    assert fast._slots["a2"].errors == 1 and "odom" in (fast._slots["a2"].last_error or "")
    assert fast._slots["a4"].errors == 1 and "range_m" in (fast._slots["a4"].last_error or "")
    n = 4 * 6 - 1  # every agent's odometry of every tick but the refused one
    sent = fast.bus.published  # type: ignore[attr-defined]
    assert sum(data.count(b'/odom"') if kind == "telemetry_batch" else kind == "odom" for kind, _k, data in sent) == n


@pytest.mark.parametrize("fast", [True, False])
def test_sense_many_is_sense_agent_after_agent(fast: bool) -> None:
    cfg = multi_team_scenario(4, 2)
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, range_noise_m=0.2, dropout_probability=0.3))
    worlds = [build_world(cfg), build_world(cfg)]
    for w in worlds:
        w._fast = w._fast and fast
        for i, v in enumerate(w.vehicles.values()):
            v.position_m = v.position_m + np.array([0.3 * i, -0.1 * i, 1.0])
    ids = list(worlds[0].vehicles)
    ids = ids[3:] + ids[:3]  # (any order)
    worlds[0].range_targets[ids[1]] = tuple(worlds[0].targets)  # one agent senses every target
    worlds[1].range_targets[ids[1]] = tuple(worlds[1].targets)
    for _ in range(5):
        who, tids, rng = worlds[0].sense_many(ids)
        one = [(i, r.target_id, r.range_m) for i, a in enumerate(ids) for r in worlds[1].sense(a)]
        assert list(zip(who, tids, rng, strict=True)) == one
        assert any(r is None for r in rng) and any(r is not None for r in rng)
        for w in worlds:
            w.advance()


@pytest.mark.parametrize("limit", ["items", "bytes"])
def test_a_flush_beyond_a_batchs_limits_splits_it_in_order(limit: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from groundstation.drivers import host as host_mod
    from groundstation.wire.protocol import decode_batch

    if limit == "items":
        monkeypatch.setattr(host_mod, "MAX_BATCH_ITEMS", 4)
    else:
        monkeypatch.setattr(host_mod, "MAX_BATCH_BYTES", 256 + 700)  # (the host keeps 256 bytes for the envelope)
    h = _host(True)
    h.telemetry_tick(**_tick(0), position_sigma_m=0.0, position_source="simulation")
    queued = [(key, data) for key, _kind, data, _st in h._pending]
    assert h.flush_telemetry() == len(h.bus.published) > 2  # type: ignore[attr-defined]
    items = []
    for kind, _key, payload in h.bus.published:  # type: ignore[attr-defined]
        got = decode_batch(kind, payload)[1]
        assert got and (len(got) <= 4 if limit == "items" else len(payload) <= 256 + 700)
        items += [e.key for e in got]
    assert items == [key for key, _data in queued]
