"""The service with its teams' estimators batched (one vectorized call per step,
``Service(batch=True)``) publishes exactly what it publishes team by team: every estimate,
command, virtual range, truth and event, to the last bit, in the same order.

Closed loop without Zenoh (as tests/unit/test_service_inputs.py): a SITL world of 8 two-agent teams
with range noise and dropouts (one target virtual, the targets jumping) feeds the service's bus
callbacks; the service's commands fly the world's vehicles. The runs also take the step's other
branches: an agent whose odometry stops (held, then flown again), a team whose ranges stop for longer
than ``service.ranges_lost_hold_s`` (held, then circling again), an outside agent that joins a team
(the batch widens to three agents), and in real time late ranges with their own measurement times
and teams without a new range (not updated that step).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from test_service_inputs import FakeBus

from groundstation.config import Config, multi_team_scenario
from groundstation.core.batch_window import BatchTeamView
from groundstation.service.service import Service
from groundstation.sitl.build import build_world

N_TEAMS = 8
STEPS = 90
SILENT = ("t2a1", range(20, 26))
"""(agent, ticks) whose odometry and ranges are not sent: it goes stale and is held."""
BLIND = ("target4", range(30, 70))
"""(target, ticks) no agent's range to it arrives: its team holds once ranges_lost_hold_s passes."""
OUTSIDER = ("x1", "target1", 10)
"""(agent, target, first tick) an outside agent that flies near the team and ranges to its target."""


def scenario(kind: str, mode: str) -> Config:
    base = multi_team_scenario(N_TEAMS, 2)
    targets = list(base.targets)
    targets[3] = dataclasses.replace(targets[3], virtual=True)
    return base.replace(
        sim=dataclasses.replace(base.sim, range_noise_m=0.02, dropout_probability=0.1),
        estimator=dataclasses.replace(base.estimator, kind=kind), targets=tuple(targets),
        service=dataclasses.replace(base.service, mode=mode, ranges_lost_hold_s=1.0, admit_agents=("x1",),
                                    stale_after_s=0.25))


def fly(cfg: Config, batched: bool) -> tuple[list[tuple[str, str, dict[str, Any]]], Service]:
    """Run the closed loop; everything the service published, and the service."""
    world = build_world(cfg)
    for v in world.vehicles.values():
        v.armed, v.flying = True, True
        v.position_m[2] = cfg.limits.altitude_m
    bus = FakeBus()
    now = [0.0]
    svc = Service(cfg, bus, clock=lambda: now[0], batch=batched)  # type: ignore[arg-type]
    assert (svc._batch is not None) == batched
    realtime = cfg.service.mode == "realtime"
    for a in world.vehicles:
        svc._on_presence(f"gs/alive/agent/{a}", True)
    outsider, o_target, o_from = OUTSIDER
    o_pos = np.array(cfg.targets[min(1, len(cfg.targets) - 1)].motion.initial_m) + np.array([0.0, -2.5])
    seq = 0
    late: list[tuple[float, str, str, float]] = []  # real time: ranges sent 0.15 s after they were taken
    for k in range(STEPS):
        t = world.t_s
        now[0] = 100.0 + t
        tick = None if realtime else k
        if not realtime:
            svc._on_clock("clock", {}, {"t": t, "tick": k})
        stamp = {} if realtime else {"tick": k}
        for aid, v in world.vehicles.items():
            if aid == SILENT[0] and k in SILENT[1]:
                continue
            p, vel = v.position_m, v.velocity_mps
            svc._on_agent_msg("odom", {"agent": aid}, {
                "v": 1, "t": t, "seq": k, "x": float(p[0]), "y": float(p[1]), "z": float(p[2]), "yaw": 0.0,
                "vx": float(vel[0]), "vy": float(vel[1]), "vz": float(vel[2]), **stamp})
            for r in world.sense(aid):
                if r.range_m is None or (r.target_id == BLIND[0] and k in BLIND[1]):
                    continue
                if realtime and k % 3 == 1:
                    late.append((t + 0.15, aid, r.target_id, r.range_m))  # a camera's latency
                    continue
                seq += 1
                svc._on_agent_msg("range", {"agent": aid, "target": r.target_id}, {
                    "v": 1, "t": t, "seq": seq, "range_m": r.range_m, "sigma_m": r.sigma_m, **stamp})
        if k >= o_from:
            o_pos = o_pos + np.array([0.05 * math.cos(0.1 * k), 0.05 * math.sin(0.1 * k)])
            svc._on_agent_msg("odom", {"agent": outsider}, {
                "v": 1, "t": t, "seq": k, "x": float(o_pos[0]), "y": float(o_pos[1]), "z": 1.0, "yaw": 0.0,
                "vx": 0.0, "vy": 0.0, "vz": 0.0, **stamp})
            truth = world.targets[o_target].position_m
            seq += 1
            svc._on_agent_msg("range", {"agent": outsider, "target": o_target}, {
                "v": 1, "t": t, "seq": seq, "range_m": float(np.linalg.norm(o_pos - truth)), "sigma_m": 0.02,
                **stamp})
        for due in [m for m in late if m[0] <= t + 1e-9]:
            late.remove(due)
            seq += 1
            svc._on_agent_msg("range", {"agent": due[1], "target": due[2]}, {
                "v": 1, "t": due[0] - 0.15, "seq": seq, "range_m": due[3], "sigma_m": 0.02})
        n_before = len(bus.published)
        svc.step(k, now[0] if realtime else t, tick, step_s=cfg.dt_s)
        for kind, key, msg in bus.published[n_before:]:
            aid = key.split("/")[-2]
            if kind == "cmd" and aid in world.vehicles:
                world.vehicles[aid].command((msg["vx"], msg["vy"], msg["vz"]), msg["yaw"])
        world.advance()
    return bus.published, svc


@pytest.mark.parametrize(("kind", "mode"), [("window", "lockstep"), ("paper", "lockstep"), ("window", "realtime")])
def test_batched_service_publishes_what_the_per_team_service_does(kind: str, mode: str,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = scenario(kind, mode)
    per, svc_per = fly(cfg, batched=False)
    import groundstation.service.service as svcmod

    sizes: list[int] = []
    batch_cmds = svcmod.batch_team_commands

    def counted(*args: Any) -> Any:
        sizes.append(len(args[5]))  # (the teams' boost states)
        return batch_cmds(*args)

    monkeypatch.setattr(svcmod, "batch_team_commands", counted)
    bat, svc_bat = fly(cfg, batched=True)
    assert sizes and max(sizes) >= N_TEAMS - 2  # the commands were batched (the outsider's team of 3 apart)
    assert len(bat) == len(per)
    for a, b in zip(per, bat, strict=True):
        assert b == a  # kind, key and message: every float to the last bit
    # the runs did take the branches the docstring names
    codes = [m["code"] for kind_, _, m in per if kind_ == "event"]
    for code in ("failsafe_hold", "failsafe_resume", "failsafe_ranges_lost", "failsafe_ranges_back", "agent_joined"):
        assert code in codes, code
    assert "x1" in svc_bat.teams["target1"].members
    assert svc_bat._batch is not None and svc_bat._batch.n_agents == 3  # widened for the outsider
    estimates = [m for kind_, _, m in per if kind_ == "estimate"]
    assert any("x1" in m["agents"] for m in estimates)
    assert {m["estimator"] for kind_, _, m in bat if kind_ == "estimate"} == {kind}
    if kind == "window":
        assert sum(int(t.estimator.jumps_detected) for t in svc_bat.teams.values()) > 0
        assert [t.jumps_detected for t in svc_per.teams.values()] == [t.jumps_detected for t in svc_bat.teams.values()]
    if mode == "realtime":  # some steps updated only some teams (no new range): the batch took a subset
        n_est = sum(1 for kind_, _, _m in per if kind_ == "estimate")
        assert n_est == sum(1 for kind_, _, _m in bat if kind_ == "estimate")


def test_batching_is_on_by_default_from_the_threshold_and_off_for_track() -> None:
    from groundstation.service.service import BATCH_MIN_TEAMS

    few = multi_team_scenario(BATCH_MIN_TEAMS["window"] - 1, 2)
    many = multi_team_scenario(BATCH_MIN_TEAMS["window"], 2)
    assert Service(few, FakeBus())._batch is None  # type: ignore[arg-type]
    svc = Service(many, FakeBus())  # type: ignore[arg-type]
    assert svc._batch is not None
    assert all(isinstance(t.estimator, BatchTeamView) and t.takes_range_times for t in svc.teams.values())
    track = many.replace(estimator=dataclasses.replace(many.estimator, kind="track"))
    assert Service(track, FakeBus(), batch=True)._batch is None  # type: ignore[arg-type]
    paper = multi_team_scenario(2, 2)
    paper = paper.replace(estimator=dataclasses.replace(paper.estimator, kind="paper"))
    svc = Service(paper, FakeBus(), batch=True)  # type: ignore[arg-type]
    assert svc._batch is not None and not svc.teams["target0"].takes_range_times


def test_bench_service_step_prints_its_table(capsys: pytest.CaptureFixture[str]) -> None:
    from groundstation.app import bench_service_step

    assert bench_service_step.main(["--agents", "2", "12", "--steps", "6", "--skip", "2"]) == 0  # 0: same messages
    rows = [line for line in capsys.readouterr().out.splitlines() if line.split("|")[0].strip().isdigit()]
    assert [int(r.split("|")[0]) for r in rows] == [2, 12] and all(r.rstrip().endswith("yes") for r in rows)
