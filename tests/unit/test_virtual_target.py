"""Unit tests of the virtual target, ``groundstation/core/virtual_target.py``, and what depends on it.

Its path is the SITL world's target path of the same config and seed; ranges are computed at
the odometry sample's own tick; noise and dropouts come from streams of their own.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.app.config_toml import dump
from groundstation.app.recorder import Recorder
from groundstation.config import TargetConfig, load, paper_scenario
from groundstation.core.target import TargetParams, target_seed
from groundstation.core.virtual_target import MAX_ADVANCE_TICKS, VirtualTarget, virtual_sensor_seeds
from groundstation.sitl.build import build_world
from groundstation.sitl.world import SimVehicle, SimWorld
from groundstation.wire.protocol import Keys

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("seed", [0, 3, 12345])
def test_the_path_is_the_sitl_worlds_for_every_target_of_the_config(seed: int) -> None:
    motions = {"alpha": TargetParams(), "bravo": TargetParams(initial_m=(30.0, 0.0), extra_gap_mean_ticks=5.0),
               "charlie": TargetParams(gap_distribution="uniform", jump_m=3.0)}
    world = SimWorld(0.1, {"a1": SimVehicle("a1", np.zeros(3))}, motions, seed=seed, range_noise_m=0.1,
                     dropout_probability=0.2)
    virtual = {tid: VirtualTarget(p, 0.1, seed, i, range_noise_m=0.1, dropout_probability=0.2)
               for i, (tid, p) in enumerate(motions.items())}
    for k in range(400):
        jumping = set(world.jumping_now())
        for tid, vt in virtual.items():
            s = vt.position(k)
            assert s is not None
            assert np.array_equal(s, world.targets[tid].position_m), (tid, k)
            assert vt.jumped(k) == (tid in jumping), (tid, k)
        world.sense("a1")  # the world's sensors draw from their own streams: the path does not care
        world.advance()
    for tid, vt in virtual.items():
        assert vt.jump_ticks == world.targets[tid].jump_ticks[: len(vt.jump_ticks)]
        assert len(vt.jump_ticks) >= 5


def test_target_seed_is_the_worlds_derivation() -> None:
    root_targets = np.random.SeedSequence(7).spawn(3)[0]
    kids = root_targets.spawn(4)
    for i, kid in enumerate(kids):
        assert np.random.default_rng(target_seed(7, i)).random() == np.random.default_rng(kid).random()


def test_tick_at_counts_dt_from_the_start() -> None:
    vt = VirtualTarget(TargetParams(), 0.1, 0, 0)
    t0 = 1000.0
    assert vt.tick_at(t0 - 5.0, t0) == 0  # before the run started: the initial position
    assert vt.tick_at(t0, t0) == 0
    assert vt.tick_at(t0 + 0.0999, t0) == 0
    assert vt.tick_at(t0 + 0.1, t0) == 1  # no floating-point slip below an exact multiple
    assert vt.tick_at(t0 + 0.3, t0) == 3
    assert vt.tick_at(t0 + 12.34, t0) == 123


def test_range_is_computed_at_the_odometry_samples_own_tick() -> None:
    vt = VirtualTarget(TargetParams(), 0.1, 0, 0, history_ticks=50)
    s10 = vt.position(10)
    s40 = vt.position(40)
    assert s10 is not None and s40 is not None and vt.tick == 40
    agent = (3.0, -1.0)
    r = vt.measure(agent, 10)  # an older sample: the target where it was then, from the history
    assert r is not None and r.tick == 10
    assert r.range_m == r.true_range_m == pytest.approx(math.hypot(3.0 - s10[0], -1.0 - s10[1]), abs=1e-12)
    r40 = vt.measure(agent, 40)
    assert r40 is not None and r40.range_m == pytest.approx(math.hypot(3.0 - s40[0], -1.0 - s40[1]), abs=1e-12)
    assert vt.measure(agent, 45) is not None and vt.tick == 45  # a later tick advances the model
    vt.position(100)
    assert vt.oldest_tick == 51
    assert vt.position(50) is None and vt.measure(agent, 50) is None  # older than the history
    assert vt.position(51) is not None
    assert vt.position(vt.tick + MAX_ADVANCE_TICKS + 1) is None  # a garbage tick is refused, not computed
    assert vt.tick == 100


def test_noise_and_dropouts_come_from_their_own_streams() -> None:
    n = 2000
    clean = VirtualTarget(TargetParams(), 0.1, 5, 1)
    noisy = VirtualTarget(TargetParams(), 0.1, 5, 1, range_noise_m=0.05)
    both = VirtualTarget(TargetParams(), 0.1, 5, 1, range_noise_m=0.05, dropout_probability=0.3)
    noise_seq, drop_seq = virtual_sensor_seeds(5, 1)
    want_noise = np.random.default_rng(noise_seq).normal(0.0, 0.05, n)
    want_drop = np.random.default_rng(drop_seq).random(n) < 0.3
    agent = (10.0, 10.0)  # far enough that |d + noise| = d + noise
    for k in range(n):
        c, r, b = clean.measure(agent, k), noisy.measure(agent, k), both.measure(agent, k)
        assert c is not None and r is not None and b is not None
        assert c.range_m == c.true_range_m == r.true_range_m == b.true_range_m  # noise leaves the path alone
        assert r.range_m == pytest.approx(c.true_range_m + want_noise[k], abs=1e-12)
        assert r.sigma_m == 0.05 and c.sigma_m == 0.0
        if want_drop[k]:
            assert b.range_m is None
        else:
            assert b.range_m == r.range_m  # a dropout stream does not shift the noise
    # the streams are not the SITL world's sensor streams, nor another target's
    world_noise = np.random.SeedSequence(5).spawn(3)[1]
    assert not np.allclose(np.random.default_rng(world_noise).normal(0.0, 0.05, 10), want_noise[:10])
    other, _ = virtual_sensor_seeds(5, 0)
    assert not np.allclose(np.random.default_rng(other).normal(0.0, 0.05, 10), want_noise[:10])


def test_sitl_vehicles_do_not_range_to_a_virtual_target() -> None:
    base = paper_scenario()
    real = TargetConfig(id="real", initial_estimate_m=(30.0, 0.0), motion=TargetParams(initial_m=(30.0, 0.0)))
    cfg = base.replace(targets=(dataclasses.replace(base.targets[0], virtual=True), real))
    world = build_world(cfg)
    assert set(world.targets) == {"target", "real"}  # the world still moves it (its truth)
    assert world.range_targets == {"a1": (), "a2": ()}
    assert world.sense("a1") == []
    cfg2 = cfg.replace(targets=(cfg.targets[0], dataclasses.replace(real, agents=())))
    assert build_world(cfg2).range_targets["a1"] == ()


def test_config_virtual_loads_and_round_trips(tmp_path: Path) -> None:
    cfg = load(ROOT / "docs" / "examples" / "virtual-target.toml")
    (t,) = cfg.targets
    assert t.virtual and t.agents == () and cfg.service.mode == "realtime" and cfg.service.accept_new_agents
    assert paper_scenario().targets[0].virtual is False
    p = tmp_path / "again.toml"
    p.write_text(dump(cfg))
    assert "virtual = true" in p.read_text()
    assert load(p) == cfg


class _NoBus:
    keys = Keys()


def _feed(rec: Recorder, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
    rec._on_msg(kind, ids, {"v": 1, "seq": 0, **msg})


def test_recorder_scores_a_virtual_target_and_marks_virtual_ranges(tmp_path: Path) -> None:
    import csv

    now = [0.0]
    rec = Recorder(_NoBus(), {"target": []}, clock=lambda: now[0])  # type: ignore[arg-type]
    for k in range(3):
        now[0] = 100.0 + 0.1 * k  # everything of tick k arrives at once
        t = 100.0 + 0.1 * k
        _feed(rec, "target_truth", {"target": "target"},
              {"t": t, "tick": k, "x": 0.1 * k, "y": 0.0, "jumped": k == 0, "virtual": True, "last_jump_tick": 0})
        _feed(rec, "estimate", {"target": "target"},
              {"t": t, "tick": k, "x": 0.1 * k + 0.03, "y": 0.04, "cov": [[1, 0], [0, 1]], "min_info_eig": 1.0,
               "health": "ok", "agents": ["e1", "e2"], "team": ["e1", "e2"]})
        # outside agents: odometry without a tick; e2's sample of tick 1 never came (it is carried)
        _feed(rec, "odom", {"agent": "e1"}, {"t": t, "x": 0.1 * k, "y": 2.0, "z": 1.0, "yaw": 0.0,
                                             "vx": 0.0, "vy": 0.0, "vz": 0.0})
        if k != 1:
            _feed(rec, "odom", {"agent": "e2"}, {"t": t, "x": 0.1 * k, "y": -2.0, "z": 1.0, "yaw": 0.0,
                                                 "vx": 0.0, "vy": 0.0, "vz": 0.0})
        _feed(rec, "vrange", {"agent": "e1", "target": "target"},
              {"t": t, "tick": k, "range_m": 2.0, "sigma_m": 0.0, "virtual": True})
    assert rec.jumps["target"] == [0]
    tab = rec.target_table()["target"]
    assert list(tab["tick"]) == [0, 1, 2]
    assert np.allclose(tab["est_err_m"], 0.05)
    assert np.allclose(tab["as_err_m"], [0.0, 0.1, 0.0])  # tick 1: e2 at its tick-0 odometry
    ticks_csv, agents_csv = rec.write(tmp_path)
    trows = list(csv.DictReader(ticks_csv.open()))
    assert [r["virtual"] for r in trows] == ["1", "1", "1"] and [r["n_agents"] for r in trows] == ["2", "2", "2"]
    arows = list(csv.DictReader(agents_csv.open()))
    e1 = [r for r in arows if r["agent"] == "e1"]
    e2 = [r for r in arows if r["agent"] == "e2"]
    assert [r["range_virtual"] for r in e1] == ["1", "1", "1"]
    assert all(r["range_virtual"] == "" and r["range_m"] == "" for r in e2)  # no range: no mark
    # the live view: the newest truth tick has no virtual range yet (it was filed one tick behind)
    _feed(rec, "target_truth", {"target": "target"},
          {"t": 100.3, "tick": 3, "x": 0.3, "y": 0.0, "jumped": False, "virtual": True, "last_jump_tick": 0})
    _feed(rec, "estimate", {"target": "target"},
          {"t": 100.3, "tick": 3, "x": 0.33, "y": 0.04, "cov": [[1, 0], [0, 1]], "min_info_eig": 1.0,
           "health": "ok", "agents": ["e1", "e2"], "team": ["e1", "e2"]})
    _feed(rec, "odom", {"agent": "e1"}, {"t": 100.3, "x": 0.3, "y": 2.0, "z": 1.0, "yaw": 0.0,
                                         "vx": 0.0, "vy": 0.0, "vz": 0.0})
    snap = rec.snapshot(None, "realtime", 1.0, None)
    assert snap.tick == 3
    assert {a.id: a.range_m for a in snap.agents}.get("e1") == 2.0
