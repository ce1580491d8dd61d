"""The SITL world of a config: its simulated vehicles and every target's motion. Pure (no I/O)."""

from __future__ import annotations

import numpy as np

from groundstation.config import Config
from groundstation.sitl.world import SimVehicle, SimWorld


def build_world(cfg: Config) -> SimWorld:
    """The SITL world of a config: its ``sitl`` agents and every target's motion."""
    vehicles = {
        a.id: SimVehicle(
            agent_id=a.id,
            position_m=np.array([a.initial_position_m[0], a.initial_position_m[1], 0.0]),
            response_lag_s=cfg.sim.response_lag_s,
            max_axis_speed_mps=cfg.sim.max_axis_speed_mps,
        )
        for a in cfg.agents_on("sitl")
    }
    targets = {t.id: t.motion for t in cfg.targets}
    world = SimWorld(
        dt_s=cfg.dt_s,
        vehicles=vehicles,
        targets=targets,
        seed=cfg.sim.seed,
        range_noise_m=cfg.sim.range_noise_m,
        dropout_probability=cfg.sim.dropout_probability,
        substeps=cfg.sim.substeps,
    )
    # an agent's range sensor measures its own team's target (an agent in no team: every target);
    # never a virtual target: the service computes those ranges from odometry (there is nothing
    # to sense), so a vehicle of a virtual target's team senses nothing
    for t in cfg.targets:
        for aid in t.agents:
            if aid in vehicles:
                own = world.range_targets.get(aid, ())
                world.range_targets[aid] = own if t.virtual else (*own, t.id)
    if any(t.virtual for t in cfg.targets):
        sensed = tuple(t.id for t in cfg.targets if not t.virtual)
        for aid in vehicles:
            world.range_targets.setdefault(aid, sensed)
    return world
