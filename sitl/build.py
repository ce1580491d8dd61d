"""The SITL world of a config: its simulated vehicles and every target's motion. Pure (no I/O)."""

from __future__ import annotations

import numpy as np
from groundstation.sitl.world import SimVehicle, SimWorld

from groundstation.config import Config


def build_world(cfg: Config) -> SimWorld:
    """The SITL world of a config: its ``sitl`` agents and every target's motion."""
    vehicles = {
        a.id: SimVehicle(
            agent_id=a.id,
            position_m=np.array([a.initial_position_m[0], a.initial_position_m[1], 0.0]),
            response_lag_s=cfg.sim.response_lag_s,
            max_axis_speed_mps=cfg.sim.max_axis_speed_mps,
        )
        for a in cfg.agents
        if a.driver == "sitl"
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
    # an agent's range sensor measures its own team's target (an agent in no team: every target)
    for t in cfg.targets:
        for aid in t.agents:
            if aid in vehicles:
                world.range_targets[aid] = (*world.range_targets.get(aid, ()), t.id)
    return world
