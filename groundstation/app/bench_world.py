"""Benchmark: the SITL world's side of a real-time tick (issue 10), without a service.

``python -m groundstation.app.bench_world [--agents 2 64 256 1000] [--ticks 40] [--skip 5] [--digest]``

Builds what ``groundstation sim`` runs in the world's process for ``--agents`` agents in two-agent teams
(``multi_team_scenario``, ``zenoh.batch`` on, 10 Hz, 10 physics substeps a tick): the world, the
``sitl://`` links, the :class:`~groundstation.drivers.host.DriverHost` on a real Zenoh session (loopback,
no subscriber), the :class:`~groundstation.drivers.sitl_runner.SimRunner`. Every tick each vehicle gets a
velocity command through the host's command handler (as a service's would arrive), then the tick runs as
:meth:`SimRunner.run_realtime` runs it (its objects frozen out of the full garbage collections, as a stack
does), unpaced, each part timed with ``time.perf_counter``:

- ``publish``: :meth:`SimRunner._publish_tick` (the tick's odometry and ranges measured and published as
  telemetry batches, the truth and the clock): what ``bench scale`` counts from the first odometry on;
- ``physics``: the tick's substeps (:meth:`SimWorld.substep`, with the links' watchdog before each);
- ``host``: :meth:`DriverHost.tick` after the publish (gates, status when due);
- ``commands``: the host's handling of one command per agent (gate, frame, the link's set-point).

Prints p50 / p99 [ms] of each over the ticks after ``--skip``. ``--digest`` also prints a SHA-256 of every
payload published and of the final vehicle states, with range noise (0.05 m) and dropouts (10 %) on
(slower: every payload is encoded once more for the hash; read the timings of a run without it): two
versions of the code that print the same digest published the same bytes and flew the same trajectories
(the wall-clock parts of a message, none in this setup, would differ). One process; the only I/O is the
loopback Zenoh session and the printout.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import hashlib
import math
import statistics
import time
from collections.abc import Sequence
from typing import Any

from groundstation.bus import Bus
from groundstation.config import Config, multi_team_scenario, paper_scenario


def _cfg(agents: int, noisy: bool = False) -> Config:
    teams = max(1, agents // 2)
    cfg = multi_team_scenario(teams, 2) if teams > 1 else paper_scenario()
    if noisy:  # (the digest's runs: every range drawn with noise, some dropped)
        cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, range_noise_m=0.05, dropout_probability=0.1))
    return cfg.replace(dt_s=0.1, zenoh=dataclasses.replace(cfg.zenoh, batch=True),
                       service=dataclasses.replace(cfg.service, mode="realtime", rate_hz=10.0))


def _q(xs: Sequence[float], pct: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, math.ceil(pct / 100 * len(s)) - 1))]


def run(agents: int, ticks: int, digest: bool = False) -> dict[str, Any]:
    """Time ``ticks`` world ticks of ``agents`` agents; returns per-part lists [ms] (and the digest)."""
    from groundstation.app.launcher import service_settings
    from groundstation.app.run import with_loopback_port
    from groundstation.drivers.sitl_runner import SimRunner

    cfg = with_loopback_port(_cfg(agents, noisy=digest))
    bus = Bus(service_settings(cfg.zenoh), name="bench-world").open()
    h = hashlib.sha256()
    if digest:
        publish = bus.publish

        def hashing_publish(kind: str, key: str, msg: Any) -> None:
            from groundstation.wire.protocol import encode_message

            stable_key = key.replace(runner.host.host_id, "HOST")  # (the host's id is random)
            h.update(stable_key.encode() + b"\0" + encode_message(kind, msg)[0] + b"\n")
            publish(kind, key, msg)

        bus.publish = hashing_publish  # type: ignore[method-assign]
    runner = SimRunner(cfg, bus)
    out: dict[str, Any] = {"publish": [], "physics": [], "host": [], "commands": []}
    try:
        runner.start(takeoff=True)
        gc.collect()
        gc.freeze()  # (as launcher.Stack does for the life of a stack)
        host, world = runner.host, runner.world
        ids = host.agent_ids
        runner._publish_tick()
        for k in range(ticks):
            t0 = time.perf_counter()
            for i, aid in enumerate(ids):  # a closed loop's commands: slow circles, one heading each
                ph = 0.05 * k + 0.7 * i
                host._on_cmd("cmd", {"agent": aid}, {
                    "v": 1, "t": world.t_s, "seq": k, "mode": "velocity", "vx": 0.8 * math.cos(ph),
                    "vy": 0.8 * math.sin(ph), "vz": 0.0, "yaw": math.remainder(ph, math.tau), "ttl_s": 0.5,
                    "tick": world.tick})
            t1 = time.perf_counter()
            while not world.substep():
                pass
            t2 = time.perf_counter()
            runner._publish_tick()
            t3 = time.perf_counter()
            host.tick(world.t_s)
            t4 = time.perf_counter()
            for part, a, b in (("commands", t0, t1), ("physics", t1, t2), ("publish", t2, t3), ("host", t3, t4)):
                out[part].append(1000.0 * (b - a))
        if digest:
            for aid, v in world.vehicles.items():
                h.update(repr((aid, v.position_m.tolist(), v.velocity_mps.tolist(), v.yaw_rad, v.flying)).encode())
            out["digest"] = h.hexdigest()[:16]
        out["batches"] = host.batches_published
    finally:
        gc.unfreeze()
        runner.land_on_exit = False
        runner.host.shutdown("benchmark ended")
        runner.close()
        bus.close()
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m groundstation.app.bench_world", description=__doc__.split("\n")[0])
    p.add_argument("--agents", type=int, nargs="+", default=[2, 64, 256, 1000])
    p.add_argument("--ticks", type=int, default=40)
    p.add_argument("--skip", type=int, default=5, help="ticks left out of the figures (the first ones)")
    p.add_argument("--digest", action="store_true", help="print a SHA-256 of what was published and flown")
    a = p.parse_args(argv)
    print("agents | publish p50 / p99 [ms] | physics p50 / p99 [ms] | host p50 [ms] | commands p50 [ms]"
          + (" | digest" if a.digest else ""))
    for n in a.agents:
        r = run(n, a.ticks + a.skip, a.digest)
        f = {k: r[k][a.skip:] for k in ("publish", "physics", "host", "commands")}
        print(f"{n:6d} | {statistics.median(f['publish']):7.2f} / {_q(f['publish'], 99):7.2f} | "
              f"{statistics.median(f['physics']):7.2f} / {_q(f['physics'], 99):7.2f} | "
              f"{statistics.median(f['host']):6.2f} | {statistics.median(f['commands']):6.2f}"
              + (f" | {r['digest']}" if a.digest else ""), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
