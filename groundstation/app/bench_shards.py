"""Lockstep speed with the service sharded (issue 10 part 4, docs/scaling.md): ``python -m
groundstation.app.bench_shards [--teams 32] [--steps 200] [--shards 1 4]``.

Each run is separate processes on loopback, as on several machines: ``groundstation router`` (zenoh-python in
router mode), N ``groundstation service --shard I/N`` and ``groundstation sim --speed max`` (the SITL world and
its driver host), all sessions in client mode through the router, scouting off. Also, for reference, one
service without a router (the default star: the service listens, the world connects). The figure is the
world's own: ticks run over the wall time of its lockstep loop (``sim: done: ... in X s``).

Prints a table. Run it on a quiet machine: on 2 cores, N shards and the world share them.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from groundstation.app.config_toml import dump
from groundstation.bus import free_loopback_port
from groundstation.config import Config, ZenohSettings, multi_team_scenario

DONE_RE = re.compile(r"sim: done: (\d+) ticks .* in ([0-9.]+) s.*lockstep timeouts (\d+)")


class _Proc:
    """``python -m groundstation ARGS`` with its stderr collected."""

    def __init__(self, *args: str) -> None:
        self.lines: list[str] = []
        self.p = subprocess.Popen([sys.executable, "-m", "groundstation", *args], stdin=subprocess.DEVNULL,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                  env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.p.stderr is not None
        for line in self.p.stderr:
            self.lines.append(line.rstrip("\n"))

    def wait_line(self, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not any(text in ln for ln in self.lines):
            if self.p.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"no {text!r}: " + " | ".join(self.lines[-5:]))
            time.sleep(0.02)

    def cpu_s(self) -> float:
        """CPU time (user + system) the process has used so far [s] (Linux /proc)."""
        try:
            fields = Path(f"/proc/{self.p.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return float("nan")
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(15)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._t.join(5)


def _scenario(teams: int, steps: int) -> Config:
    cfg = multi_team_scenario(teams, 2)
    return cfg.replace(sim=dataclasses.replace(cfg.sim, steps=steps),
                       service=dataclasses.replace(cfg.service, mode="lockstep", lockstep_timeout_s=10.0))


def run(cfg: Config, shards: int, router: bool, folder: Path) -> tuple[float, int, list[float], float]:
    """(lockstep ticks per second of wall time, lockstep timeouts, each service's CPU seconds during the run, the
    router's) of one run."""
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    if router:
        z = ZenohSettings(mode="client", listen=(), connect=(ep,))
        (folder / "router.toml").write_text(dump(cfg.replace(zenoh=ZenohSettings(listen=(ep,)))), encoding="utf-8")
    else:
        z = ZenohSettings(listen=(ep,))
    swarm = folder / f"swarm-{shards}-{int(router)}.toml"
    swarm.write_text(dump(cfg.replace(zenoh=z, service=dataclasses.replace(cfg.service, shards=shards))),
                     encoding="utf-8")
    procs: list[_Proc] = []
    try:
        if router:
            procs.append(_Proc("router", "--config", str(folder / "router.toml")))
            procs[-1].wait_line("router: listening", 30)
        services = [_Proc("service", "--config", str(swarm), *(["--shard", f"{i}/{shards}"] if shards > 1 else []))
                    for i in range(shards)]
        procs.extend(services)
        for s in services:
            s.wait_line("service: lockstep", 60)
        cpu0 = [p.cpu_s() for p in procs]
        sim = _Proc("sim", "--config", str(swarm), "--speed", "max")
        procs.append(sim)
        sim.p.wait(600)
        sim._t.join(5)
        cpu = [p.cpu_s() - c0 for p, c0 in zip(procs, cpu0, strict=False)]
        router_cpu = cpu.pop(0) if router else float("nan")
        for line in sim.lines:
            m = DONE_RE.search(line)
            if m:
                return int(m.group(1)) / float(m.group(2)), int(m.group(3)), cpu, router_cpu
        raise RuntimeError("the world did not finish: " + " | ".join(sim.lines[-5:]))
    finally:
        for p in reversed(procs):
            p.stop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--teams", type=int, default=32, help="two-agent teams (default 32: 64 agents)")
    ap.add_argument("--steps", type=int, default=200, help="lockstep ticks per run (default 200)")
    ap.add_argument("--shards", type=int, nargs="+", default=[1, 4], help="shard counts to run (default 1 4)")
    args = ap.parse_args(argv)
    cfg = _scenario(args.teams, args.steps)
    print(f"lockstep, {2 * args.teams} agents ({args.teams} teams), {args.steps} ticks, separate processes on "
          f"loopback, {os.cpu_count()} cores")
    print("| layout | processes | ticks/s | ms/tick | timeouts | service CPU ms/tick: total (busiest) | router CPU "
          "ms/tick |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        layouts = [("1 service, no router (peer star)", 1, False)]
        layouts += [(f"router + {n} service{' shards' if n > 1 else ''}", n, True) for n in args.shards]
        for name, n, router in layouts:
            rate, timeouts, cpu, router_cpu = run(cfg, n, router, Path(tmp))
            per = 1000 / args.steps
            print(f"| {name} | {n + 1 + int(router)} | {rate:.1f} | {1000 / rate:.1f} | {timeouts} | "
                  f"{sum(cpu) * per:.1f} ({max(cpu) * per:.1f}) | "
                  f"{'-' if not router else f'{router_cpu * per:.1f}'} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
