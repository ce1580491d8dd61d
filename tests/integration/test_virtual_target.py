"""The service's virtual target (``[[targets]] virtual = true``) over real Zenoh, on loopback.

- Two outside agents, each in its own process and written with plain zenoh + json
  (``docs/examples/plain_agent.py --virtual``), join the team of the virtual escaping target of
  ``docs/examples/virtual-target.toml`` through ``status.target`` and encircle it in real time,
  given only the ranges the service computes from their odometry. No SITL world runs.
- A lockstep dry run with a virtual target is the same run, bit for bit, as with the SITL
  world's target (noise-free): same path, same ranges.
- A sensor range to a virtual target is rejected (``virtual_target``).

Loopback only: the service listens on a free ``tcp/127.0.0.1`` port, everything else connects
there, and multicast and gossip scouting are off.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.app.recorder import Recorder
from groundstation.app.run import (
    RunOptions,
    build_summary,
    peer_settings,
    run_sitl,
    service_settings,
    with_loopback_port,
)
from groundstation.bus import Bus
from groundstation.config import load, paper_scenario
from groundstation.core.metrics import SETTLE_AFTER_JUMP_TICKS, error_stats, settled_mask
from groundstation.service.service import Service
from groundstation.wire.protocol import Keys
from integration.stack_helpers import wait_until

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "docs" / "examples" / "plain_agent.py"
CONFIG = ROOT / "docs" / "examples" / "virtual-target.toml"
AGENT_SECONDS = 24.0

# Measured on the development machine over six runs (real time, two agent processes, the bus in
# the loop, the window estimator): settled |e_hat| max 0.021-0.096 m (p95 0.021-0.091 m), settled
# |e_s| max 0.26-0.27 m (p95 0.03-0.18 m); the paper's settled figures (lockstep, its TPE) are
# 0.12 m and 0.38 m. The bounds leave about 3x margin for a loaded machine.
MAX_SETTLED_EST_M = 0.3
MAX_SETTLED_AS_M = 0.8


@pytest.mark.slow
def test_outside_agents_encircle_the_virtual_escaping_target(tmp_path: Path) -> None:
    cfg = with_loopback_port(load(CONFIG))
    (target,) = cfg.targets
    assert target.virtual and target.agents == () and cfg.service.mode == "realtime"
    endpoint = cfg.zenoh.listen[0]
    assert endpoint.startswith("tcp/127.0.0.1:")
    assert not cfg.zenoh.multicast_scouting and not cfg.zenoh.gossip_scouting
    keys = Keys(cfg.zenoh.prefix)

    svc_bus = Bus(service_settings(cfg.zenoh), keys, name="service").open()
    procs: list[subprocess.Popen[str]] = []
    th: threading.Thread | None = None
    service: Service | None = None
    try:
        recorder = Recorder(svc_bus, {target.id: []})
        recorder.start()
        service = Service(cfg, svc_bus)
        service.start()
        th = threading.Thread(target=service.run, name="service", daemon=True)
        th.start()
        t_wall0 = time.monotonic()
        for aid, start in (("ext1", ("0", "1.2")), ("ext2", ("0", "2.4"))):
            procs.append(subprocess.Popen(
                [sys.executable, str(EXAMPLE), "--virtual", "--connect", endpoint, "--id", aid,
                 "--target", target.id, "--start", *start, "--rate", "10", "--seconds", str(AGENT_SECONDS)],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT))
        reports = {}
        for p in procs:
            out, err = p.communicate(timeout=AGENT_SECONDS + 30)
            assert p.returncode == 0, err
            rep = json.loads(out.strip().splitlines()[-1])
            reports[rep["agent"]] = rep
        wall_s = time.monotonic() - t_wall0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        if service is not None:
            service.stop_event.set()
        if th is not None:
            th.join(timeout=10.0)
        if service is not None:
            service.shutdown("test ended")
        svc_bus.close()
    assert th is not None and not th.is_alive()

    # the agents flew the service's commands and heard their virtual ranges and the target's truth
    for aid in ("ext1", "ext2"):
        rep = reports[aid]
        assert rep["rejected"] == 0 and not rep["landed"], rep
        assert rep["commands"]["velocity"] >= 100, rep
        assert rep["vranges"] >= 100, rep
        assert rep["last_vrange"]["virtual"] is True and rep["target_m"] is not None, rep
        assert abs(rep["range_m"] - cfg.controller.radius_m) < 1.0, rep  # on the circle around the true target
    assert service.events and any("joined the team of target 'target'" in e for e in service.events)
    assert svc_bus.stats.rejected == 0, svc_bus.stats.rejected_by_reason

    # the recorder on the service's session scores the run as it does a SITL run
    ticks_csv, agents_csv = recorder.write(tmp_path)
    steps = recorder.latest_truth_tick
    summary = build_summary(cfg, recorder, steps, wall_s, {})
    assert set(summary["agents"]) <= {"ext1", "ext2"}  # those still in the team at the end
    assert len(summary["jumps"]) >= 3 and summary["lost_ticks"] == 0, summary
    with ticks_csv.open(newline="") as fh:
        trows = [r for r in csv.DictReader(fh) if r["target"] == target.id]
    assert trows and all(r["virtual"] == "1" for r in trows)
    # Score the two-agent formation: the summary's settled ticks (k >= 30, 20 ticks after a jump)
    # that are also 20 ticks after both agents flew, and before the first one left (the processes
    # start and end a few hundred ms apart; a formation of one has |e_s| = 2 r by definition).
    both = [int(r["tick"]) for r in trows if r["n_agents"] == "2" and r["est_err_m"] != ""]
    assert len(both) >= 150, len(both)
    first, last = min(both), max(both)
    rows = [r for r in trows if first + SETTLE_AFTER_JUMP_TICKS <= int(r["tick"]) <= last]
    ticks = np.array([int(r["tick"]) for r in rows])
    settled = settled_mask(ticks, summary["jumps"])
    est = error_stats(np.array([float(r["est_err_m"] or "nan") for r in rows]), settled)
    as_ = error_stats(np.array([float(r["as_err_m"] or "nan") for r in rows]), settled)
    print(f"\nvirtual target, 2 outside agents, real time: ticks {first}..{last} with both, jumps {summary['jumps']}, "
          f"settled ticks {int(settled.sum())}: |e_hat| {est}, |e_s| {as_}; recovery {summary['recovery_ticks']}")
    assert settled.sum() >= 60, int(settled.sum())
    assert est["settled_max"] is not None and est["settled_max"] <= MAX_SETTLED_EST_M, est
    assert as_["settled_max"] is not None and as_["settled_max"] <= MAX_SETTLED_AS_M, as_

    with agents_csv.open(newline="") as fh:
        arows = [r for r in csv.DictReader(fh) if r["agent"] in ("ext1", "ext2")]
    ranged = [r for r in arows if r["range_m"] != ""]
    assert len(ranged) >= 100
    assert all(r["range_virtual"] == "1" for r in ranged), "a recorded range is not marked virtual"


def test_lockstep_virtual_target_is_the_sitl_target_run_bit_for_bit(tmp_path: Path) -> None:
    base = paper_scenario()
    runs = {}
    for virtual in (False, True):
        t = dataclasses.replace(base.targets[0], virtual=virtual)
        cfg = with_loopback_port(base.replace(targets=(t,), sim=dataclasses.replace(base.sim, seed=3)))
        out = tmp_path / f"virtual-{virtual}"
        runs[virtual] = run_sitl(cfg, RunOptions(steps=120, speed=math.inf, headless=True, plots=False, out_dir=out))
        assert runs[virtual]["lockstep_timeouts"] == 0
        assert runs[virtual]["rejected_by_reason"] == {}
    assert runs[True]["estimation_error_m"] == runs[False]["estimation_error_m"]
    assert runs[True]["as_error_m"] == runs[False]["as_error_m"]
    assert runs[True]["jumps"] == runs[False]["jumps"] and runs[True]["jumps"]
    for name, marker in (("ticks.csv", "virtual"), ("agents.csv", "range_virtual")):
        with (tmp_path / "virtual-False" / name).open(newline="") as fa, \
                (tmp_path / "virtual-True" / name).open(newline="") as fb:
            ra, rb = list(csv.DictReader(fa)), list(csv.DictReader(fb))
        assert len(ra) == len(rb) > 100
        steps = max(int(r["tick"]) for r in ra)
        for x, y in zip(ra, rb, strict=True):
            if int(x["tick"]) == steps:
                continue  # the final tick's answer races the end of the run (see stack_helpers)
            assert {k: v for k, v in x.items() if k != marker} == {k: v for k, v in y.items() if k != marker}
            if name == "ticks.csv":
                assert (x[marker], y[marker]) == ("0", "1")
            elif y["range_m"] != "":
                assert (x[marker], y[marker]) == ("0", "1")


def test_a_sensor_range_to_a_virtual_target_is_rejected_and_status_target_joins() -> None:
    base = paper_scenario()
    t = dataclasses.replace(base.targets[0], virtual=True)
    cfg = with_loopback_port(base.replace(targets=(t,), service=dataclasses.replace(
        base.service, mode="realtime", accept_new_agents=True)))
    keys = Keys(cfg.zenoh.prefix)
    svc_bus = Bus(service_settings(cfg.zenoh), keys, name="service").open()
    peer = Bus(peer_settings(cfg.zenoh), keys, name="peer")
    try:
        service = Service(cfg, svc_bus, clock=lambda: 100.0)
        service.start()
        peer.open()
        assert peer.wait_for_presence(keys.alive_service(), 10.0)
        got: list[dict[str, Any]] = []
        truth: list[dict[str, Any]] = []
        peer.subscribe(keys.vrange("ext9", t.id), lambda kind, ids, msg: got.append(msg))
        peer.subscribe(keys.target_truth(t.id), lambda kind, ids, msg: truth.append(msg))
        time.sleep(0.3)  # let the subscriptions reach the service's session
        peer.publish("range", keys.range("ext9", t.id), {"v": 1, "t": 0.0, "seq": 0, "range_m": 2.0, "sigma_m": 0.0})
        assert wait_until(lambda: svc_bus.stats.rejected_by_reason["virtual_target"] == 1)
        assert service.agents["ext9"].team is None  # a rejected message joins no team
        peer.publish("status", keys.status("ext9"), {"v": 1, "t": 0.0, "seq": 0, "armed": True, "flying": True,
                                                     "mode": "flying", "link_ok": True, "target": t.id})
        assert wait_until(lambda: service.agents["ext9"].wants == t.id)
        assert service.agents["ext9"].team is None  # status alone joins no team: odometry must come first
        peer.publish("odom", keys.odom("ext9"), {"v": 1, "t": 5.0, "seq": 0, "x": 3.0, "y": 4.0, "z": 1.0,
                                                 "yaw": 0.0, "vx": 0.0, "vy": 0.0, "vz": 0.0})
        assert wait_until(lambda: service.agents["ext9"].odom is not None)
        assert service.agents["ext9"].team == t.id
        service.step(0, 100.0, None, step_s=0.1)
        assert wait_until(lambda: bool(got) and bool(truth))
        (msg,) = got
        s0 = np.array(t.motion.initial_m)  # tick 0: the target is at its initial position
        assert msg["virtual"] is True and msg["t"] == 5.0 and msg["tick"] == 0
        assert msg["range_m"] == float(np.linalg.norm(np.array([3.0, 4.0]) - s0))
        assert truth[0]["tick"] == 0 and (truth[0]["x"], truth[0]["y"]) == tuple(s0) and truth[0]["virtual"]
        service.step(1, 100.0, None, step_s=0.1)  # the same odometry: no second range
        time.sleep(0.2)
        assert len(got) == 1
    finally:
        peer.close()
        svc_bus.close()
