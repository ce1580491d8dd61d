"""Benchmark: the service's step (:meth:`groundstation.service.service.Service.step`) team by team against
batched (estimators and controller in one numpy pass each), without a bus.

``python -m groundstation.app.bench_service_step [--agents 2 64 256 1000] [--steps 40]``

A lockstep closed loop of two-agent teams (``multi_team_scenario``, noise-free ranges as the paper
scenario): the SITL world's odometry and ranges go into the service's bus callbacks, the step's commands
fly the world's vehicles; the bus is a stand-in that keeps what is published (no encoding, no Zenoh). It
prints the step's median and mean wall time over the ticks after ``--skip`` (the first ticks run the
window estimator's several-start search), per team and batched, and whether both runs published the
same messages (they must: to the last bit). One process, ``time.perf_counter``; no I/O but the printout.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from collections.abc import Sequence
from typing import Any

from groundstation.config import Config, multi_team_scenario
from groundstation.service.service import Service
from groundstation.sitl.build import build_world
from groundstation.wire.protocol import Keys


class _Bus:
    """What the service uses of a Bus: keys, reject, publish (kept)."""

    def __init__(self) -> None:
        self.keys = Keys("gs")
        self.published: list[tuple[str, str, dict[str, Any]]] = []

    def reject(self, key: str, reason: str, detail: str) -> None:
        pass

    def publish(self, kind: str, key: str, msg: dict[str, Any]) -> None:
        self.published.append((kind, key, msg))


def run(cfg: Config, steps: int, batch: bool) -> tuple[list[float], list[tuple[str, str, dict[str, Any]]]]:
    """The step times [ms] of a lockstep closed loop, and everything the service published."""
    world = build_world(cfg)
    for v in world.vehicles.values():
        v.armed, v.flying = True, True
        v.position_m[2] = cfg.limits.altitude_m
    bus = _Bus()
    svc = Service(cfg, bus, clock=lambda: 0.0, batch=batch)  # type: ignore[arg-type]
    for a in world.vehicles:
        svc._on_presence(f"gs/alive/agent/{a}", True)
    ms: list[float] = []
    for k in range(steps):
        t = world.t_s
        svc._on_clock("clock", {}, {"t": t, "tick": k})
        for aid, v in world.vehicles.items():
            p, vel = v.position_m, v.velocity_mps
            svc._on_agent_msg("odom", {"agent": aid}, {
                "v": 1, "t": t, "seq": k, "x": float(p[0]), "y": float(p[1]), "z": float(p[2]), "yaw": 0.0,
                "vx": float(vel[0]), "vy": float(vel[1]), "vz": float(vel[2]), "tick": k})
            for r in world.sense(aid):
                if r.range_m is not None:
                    svc._on_agent_msg("range", {"agent": aid, "target": r.target_id}, {
                        "v": 1, "t": t, "seq": k, "range_m": r.range_m, "sigma_m": r.sigma_m, "tick": k})
        n0 = len(bus.published)
        t0 = time.perf_counter()
        svc.step(k, t, k)
        ms.append(1000.0 * (time.perf_counter() - t0))
        for kind, key, msg in bus.published[n0:]:
            aid = key.split("/")[-2]
            if kind == "cmd" and aid in world.vehicles:
                world.vehicles[aid].command((msg["vx"], msg["vy"], msg["vz"]), msg["yaw"])
        world.advance()
    return ms, bus.published


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m groundstation.app.bench_service_step",
                                description=(__doc__ or "").split("\n")[0])
    p.add_argument("--agents", type=int, nargs="+", default=[2, 64, 256, 1000])
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--skip", type=int, default=20, help="ticks left out of the figures (default 20)")
    a = p.parse_args(argv)
    print(f"Service.step, lockstep closed loop without a bus, {a.steps} ticks, figures over ticks {a.skip}.."
          f"{a.steps - 1}; load average at start {'/'.join(f'{x:.2f}' for x in os.getloadavg())}")
    print("agents | teams | per team: median / mean [ms] | batched: median / mean [ms] | batched us/agent | same")
    same_all = True
    for n_agents in a.agents:
        teams = max(1, n_agents // 2)
        cfg = multi_team_scenario(teams, 2)
        cfg = cfg.replace(service=dataclasses.replace(cfg.service, mode="lockstep"))
        per_ms, per_out = run(cfg, a.steps, False)
        bat_ms, bat_out = run(cfg, a.steps, True)
        same = per_out == bat_out
        same_all &= same
        ps, bs = per_ms[a.skip:], bat_ms[a.skip:]
        print(f"{2 * teams:6d} | {teams:5d} | {statistics.median(ps):8.2f} / {statistics.mean(ps):8.2f} | "
              f"{statistics.median(bs):8.2f} / {statistics.mean(bs):8.2f} | "
              f"{1000 * statistics.median(bs) / (2 * teams):8.1f} | {'yes' if same else 'NO'}", flush=True)
    print(f"load average at the end {'/'.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0 if same_all else 1


if __name__ == "__main__":
    raise SystemExit(main())
