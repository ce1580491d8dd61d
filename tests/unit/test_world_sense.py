"""The SITL world's range sensor (``SimWorld.sense``): each agent measures the targets of its
``range_targets`` entry (absent: every target) in the order of ``SimWorld.targets``, the order its noise
and dropout draws are made in, whatever order the entry lists them in; a changed entry is followed."""

from __future__ import annotations

import dataclasses
import math

from groundstation.config import multi_team_scenario
from groundstation.sitl.build import build_world


def test_an_agent_senses_its_targets_in_the_worlds_order_and_follows_a_changed_entry() -> None:
    cfg = multi_team_scenario(3, 2)
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, range_noise_m=0.0, dropout_probability=0.0))
    world = build_world(cfg)
    a = next(iter(world.vehicles))
    order = list(world.targets)
    assert [r.target_id for r in world.sense(a)] == [order[0]]  # its own team's target, as built
    world.range_targets[a] = (order[2], order[0])
    got = world.sense(a)
    assert [r.target_id for r in got] == [order[0], order[2]]  # the world's order, not the entry's
    pos = world.vehicles[a].position_m
    for r in got:
        tgt = world.targets[r.target_id].position_m
        assert r.range_m is not None and math.isclose(r.range_m, math.dist(pos[:2], tgt), abs_tol=1e-12)
    del world.range_targets[a]
    assert [r.target_id for r in world.sense(a)] == order  # no entry: every target
    world.range_targets[a] = ()
    assert world.sense(a) == []
