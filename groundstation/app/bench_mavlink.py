"""Benchmark: telemetry ingest and command latency through the pymavlink or the MAVSDK driver (issue 8).

``N`` PX4-like emulated vehicles (``groundstation.sitl.mavlink_emulator``, each its own UDP socket on
127.0.0.1) stream to one link: ``mavlink+udpin://127.0.0.1:<port>`` (``--driver mavlink``, the default)
or ``px4+mavsdk://udpin://127.0.0.1:<port>`` (``--driver mavsdk``); every vehicle is connected
(LOCAL_POSITION_NED asked at 50 Hz), armed and taken off into OFFBOARD, then:

- **ingest**: for ``--seconds`` the odometry the link pushes per vehicle [Hz] (min and median over
  the vehicles) and in all [messages/s];
- **command latency**: from ``Vehicle.command`` with a new velocity to the emulated autopilot
  holding that set-point (polled every 0.2 ms) [ms], ``--commands`` per vehicle, p50 / p99 / max.

Everything stays on loopback. Run::

    .venv/bin/python -m groundstation.app.bench_mavlink            # 1, 8 and 32 vehicles
    .venv/bin/python -m groundstation.app.bench_mavlink --vehicles 4 --seconds 2
    .venv/bin/python -m groundstation.app.bench_mavlink --driver mavsdk --vehicles 1 8
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from groundstation.core.frames import FrameParams
from groundstation.drivers.base import (
    LinkContext,
    Odometry,
    RangeReading,
    Vehicle,
    VehicleLimits,
    VehicleStatus,
    VelocityCommand,
)
from groundstation.drivers.registry import make_link
from groundstation.sitl.mavlink_emulator import EmulatedVehicle, MavlinkEmulator
from groundstation.sitl.tello_emulator import free_udp_port
from groundstation.sitl.world import SimVehicle, SimWorld


class _Counter:
    """A telemetry sink that counts odometry per agent."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.odom: dict[str, int] = {}

    def odometry(self, agent_id: str, odom: Odometry) -> None:
        with self.lock:
            self.odom[agent_id] = self.odom.get(agent_id, 0) + 1

    def ranges(self, agent_id: str, readings: list[RangeReading]) -> None:
        pass

    def status(self, agent_id: str, status: VehicleStatus) -> None:
        pass


URIS = {"mavlink": "mavlink+udpin://127.0.0.1:{port}", "mavsdk": "px4+mavsdk://udpin://127.0.0.1:{port}"}
"""The link URI of each ``--driver``."""


def run(n: int, seconds: float, commands: int, driver: str = "mavlink") -> dict[str, float]:
    """One case: ``n`` vehicles on one link of ``driver`` (a key of :data:`URIS`). Returns the figures (see the
    module docstring)."""
    starts = {f"v{i}": (3.0 * (i % 8), 3.0 * (i // 8), 0.0) for i in range(n)}
    world = SimWorld(dt_s=0.1, vehicles={a: SimVehicle(a, np.array(p)) for a, p in starts.items()}, targets={},
                     seed=0)
    port = free_udp_port()
    sink = _Counter()
    # land_after_s: no vehicle lands by the watchdog while the others still take off
    link = make_link(URIS[driver].format(port=port), {}, LinkContext(clock=time.monotonic, sink=sink,
                                                                     land_after_s=60.0))
    vehicles: list[Vehicle] = [link.add_vehicle(f"a{i}", {"system_id": i + 1}, VehicleLimits()) for i in range(n)]
    link.open(5.0)
    emu = MavlinkEmulator(world, [EmulatedVehicle(a, i + 1, port, native=FrameParams(origin_m=p, convention="ned"))
                                  for i, (a, p) in enumerate(starts.items())]).start()
    try:
        t0 = time.monotonic()
        with ThreadPoolExecutor(max_workers=min(32, n)) as pool:
            list(pool.map(lambda v: (v.connect(20.0), v.arm(30.0), v.takeoff(1.0, 40.0)), vehicles))
        ready_s = time.monotonic() - t0
        with sink.lock:
            before = dict(sink.odom)
        time.sleep(seconds)
        with sink.lock:
            after = dict(sink.odom)
        rates = [(after.get(v.agent_id, 0) - before.get(v.agent_id, 0)) / seconds for v in vehicles]
        lat_ms: list[float] = []
        for k in range(commands):
            for i, v in enumerate(vehicles):
                vx = 0.1 + 0.01 * ((k * n + i) % 37)  # a new value each time (north in the vehicle's NED)
                ap = emu.vehicle(i + 1)
                t_cmd = time.monotonic()
                v.command(VelocityCommand(vx, 0.0, 0.0, None, t_cmd + 0.5))
                while abs(ap.setpoint_ned[0] - vx) > 1e-4:
                    if time.monotonic() - t_cmd > 1.0:
                        break
                    time.sleep(0.0002)
                lat_ms.append((time.monotonic() - t_cmd) * 1e3)
        lat_ms.sort()
        return {"vehicles": n, "ready_s": ready_s, "odom_min_hz": min(rates),
                "odom_median_hz": statistics.median(rates), "odom_total_per_s": sum(rates),
                "cmd_p50_ms": lat_ms[len(lat_ms) // 2],
                "cmd_p99_ms": lat_ms[min(len(lat_ms) - 1, int(0.99 * len(lat_ms)))], "cmd_max_ms": lat_ms[-1]}
    finally:
        for v in vehicles:
            try:
                v.land()
            except Exception:  # noqa: BLE001 - tearing down
                pass
        link.close()
        emu.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vehicles", type=int, nargs="*", default=[1, 8, 32], help="cases (default: 1 8 32)")
    p.add_argument("--seconds", type=float, default=3.0, help="ingest window per case [s] (default 3)")
    p.add_argument("--commands", type=int, default=20, help="commands per vehicle for the latency (default 20)")
    p.add_argument("--driver", choices=sorted(URIS), default="mavlink", help="the driver measured (default mavlink)")
    a = p.parse_args(argv)
    print(f"driver: {a.driver} ({URIS[a.driver].split('://')[0]})")
    print("| vehicles | connect+arm+take-off [s] | odometry per vehicle min / median [Hz] | odometry in all [1/s] "
          "| command latency p50 / p99 / max [ms] |")
    print("|---:|---:|---:|---:|---:|")
    for n in a.vehicles:
        r = run(n, a.seconds, a.commands, a.driver)
        print(f"| {n} | {r['ready_s']:.1f} | {r['odom_min_hz']:.1f} / {r['odom_median_hz']:.1f} | "
              f"{r['odom_total_per_s']:.0f} | {r['cmd_p50_ms']:.2f} / {r['cmd_p99_ms']:.2f} / {r['cmd_max_ms']:.2f} |",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
