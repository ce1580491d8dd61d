"""Benchmark: the Tello driver (``drivers/tello.py``, djitellopy inside) against the Tello emulator (issue 7).

Everything stays on loopback: the emulated drones answer from 127.0.0.2, 127.0.0.3, ... Three measurements:

- **rc stream**: ``N`` drones (1, 4, 8) on one ``tello://`` link, connected and taken off, each given one
  command valid for the whole window (so only the link's 20 Hz stream sends rc); per drone, the rc
  datagrams the *emulator* received over ``--seconds``: rate [Hz] and the gaps between them (mean, sd, p99,
  max) [ms]; min/median/max over the drones.
- **state -> rc latency**: one drone; a telemetry sink that commands a new velocity on every odometry push (as a
  service answering each state would, without the bus); from the emulator handing a state string to its
  socket to the emulator receiving the rc that state caused (the command's velocity carries the state's
  number) [ms], p50 / p99 / max. The path: loopback UDP, djitellopy's receive thread, the link's 5 ms state
  poll, parsing, the sink, ``Vehicle.command`` (which sends its first rc at once), loopback UDP back.
- **dead-reckoning drift**: one drone flies a 1.2 m circle at 0.5 m/s for ``--drift-seconds`` (60 s), steered on
  its own dead-reckoned odometry (a circle-following P controller); the distance between that odometry,
  mapped to the world by the agent's frame, and the emulator's truth [m]: at the end, max, RMS. On the
  emulator the drift comes from the state string's resolution (velocity in whole dm/s, yaw in whole degrees)
  and the 10 Hz integration; a real Tello's optical flow adds its own.

Run::

    .venv/bin/python -m groundstation.app.bench_tello            # 1, 4, 8 drones; 60 s drift (about 2 min)
    .venv/bin/python -m groundstation.app.bench_tello --quick    # a smoke run (about 20 s)
"""

from __future__ import annotations

import argparse
import bisect
import math
import statistics
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from groundstation.core.frames import FrameParams, VehicleFrame
from groundstation.drivers.base import (
    LinkContext,
    Odometry,
    RangeReading,
    VehicleLimits,
    VehicleStatus,
    VelocityCommand,
)
from groundstation.sitl.tello_emulator import TelloEmulator, TelloEmulatorOptions, free_udp_port
from groundstation.sitl.world import SimVehicle

LIMITS = VehicleLimits(max_axis_speed_mps=1.0, max_horizontal_speed_mps=1.0, max_vertical_speed_mps=0.5)
_PORTS: list[int] = []


def _ports() -> tuple[int, int]:
    """djitellopy's process-wide (local command, state) ports: bound once, reused by every case."""
    from groundstation.drivers.tello import bound_ports

    b = bound_ports()
    if b is not None:
        return b
    if not _PORTS:
        _PORTS.extend((free_udp_port(), free_udp_port()))
    return _PORTS[0], _PORTS[1]


class _Sink:
    """Keeps odometry per agent; ``on_odom`` (if set) is called on the link's state thread."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.odom: dict[str, list[Odometry]] = {}
        self.on_odom: Any = None

    def odometry(self, agent_id: str, odom: Odometry) -> None:
        with self.lock:
            self.odom.setdefault(agent_id, []).append(odom)
        if self.on_odom is not None:
            self.on_odom(agent_id, odom)

    def ranges(self, agent_id: str, readings: list[RangeReading]) -> None:
        pass

    def status(self, agent_id: str, status: VehicleStatus) -> None:
        pass


@dataclass
class _Rig:
    emu: TelloEmulator
    link: Any
    sink: _Sink
    names: list[str]
    frames: dict[str, VehicleFrame]

    def close(self) -> None:
        self.link.close()
        self.emu.close()


def _rig(n: int) -> _Rig:
    from groundstation.drivers.tello import TelloLink, TelloLinkOptions

    local, state = _ports()
    port = free_udp_port("127.0.0.2")
    names = [f"t{i}" for i in range(n)]
    starts = {nm: (1.5 * i, 0.0) for i, nm in enumerate(names)}
    emu = TelloEmulator({nm: (f"127.0.0.{i + 2}", SimVehicle(nm, np.array([*starts[nm], 0.0]), yaw_rad=0.0))
                         for i, nm in enumerate(names)},
                        TelloEmulatorOptions(command_port=port, state_port=state, takeoff_s=0.5,
                                             takeoff_height_m=1.0))
    emu.start()
    sink = _Sink()
    frames = {nm: VehicleFrame(FrameParams(origin_m=(*starts[nm], 0.0), yaw_rad=0.0)) for nm in names}
    link = TelloLink("tello://127.0.0.2", TelloLinkOptions(command_port=port, local_command_port=local,
                                                           state_port=state, wifi_poll_s=0),
                     LinkContext(clock=time.monotonic, sink=sink, land_after_s=5.0, resources={"frames": frames}))
    for i, nm in enumerate(names):
        link.add_vehicle(nm, {"ip": f"127.0.0.{i + 2}"}, LIMITS)
    link.open(3.0)
    ths = [threading.Thread(target=_ready, args=(link.vehicles[nm],)) for nm in names]
    for th in ths:
        th.start()
    for th in ths:
        th.join()
    return _Rig(emu, link, sink, names, frames)


def _ready(v: Any) -> None:
    v.connect(5.0)
    v.takeoff(1.0, 10.0)


def _land(r: _Rig) -> None:
    for nm in r.names:
        r.link.vehicles[nm].land()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and any(d.flying for d in r.emu.drones.values()):
        time.sleep(0.05)


def rc_stream(n: int, seconds: float) -> dict[str, float]:
    """The rc stream of ``n`` drones: rate [Hz] and gaps [ms] as the emulator received them."""
    r = _rig(n)
    try:
        t0 = time.monotonic()
        for nm in r.names:
            r.link.vehicles[nm].command(VelocityCommand(0.0, 0.0, 0.0, None, t0 + seconds + 2.0))
        time.sleep(0.3)
        w0 = time.monotonic()
        time.sleep(seconds)
        w1 = time.monotonic()
        rates, means, sds, p99s, maxs = [], [], [], [], []
        for nm in r.names:
            d = r.emu.drones[nm]
            ts = [t for t, c in zip(d.received_t, d.received, strict=True) if w0 <= t <= w1 and c.startswith("rc ")]
            gaps = np.diff(ts) * 1000.0
            rates.append(len(ts) / (w1 - w0))
            means.append(float(gaps.mean()))
            sds.append(float(gaps.std()))
            p99s.append(float(np.percentile(gaps, 99)))
            maxs.append(float(gaps.max()))
        _land(r)
    finally:
        r.close()
    return {"rate_min_hz": min(rates), "rate_median_hz": statistics.median(rates),
            "gap_mean_ms": statistics.mean(means), "gap_sd_ms": statistics.mean(sds), "gap_p99_ms": max(p99s),
            "gap_max_ms": max(maxs)}


def state_to_rc(seconds: float) -> dict[str, float]:
    """Latency from a state string leaving the emulator to the rc it causes arriving there [ms]."""
    r = _rig(1)
    nm = r.names[0]
    v = r.link.vehicles[nm]
    d = r.emu.drones[nm]
    pushes: list[tuple[int, float]] = []
    try:
        def on_odom(agent_id: str, od: Odometry) -> None:
            k = len(pushes) % 40 + 1  # 1..40: rc forward = k (0.01 m/s per unit, heading 0)
            pushes.append((k, time.monotonic()))
            v.command(VelocityCommand(0.01 * k, 0.0, 0.0, None, time.monotonic() + 0.5))

        r.sink.on_odom = on_odom
        time.sleep(seconds)
        r.sink.on_odom = None
        time.sleep(0.2)
        states = list(d.state_sent_t)
        rx = [(t, int(c.split()[2])) for t, c in zip(d.received_t, d.received, strict=True) if c.startswith("rc ")]
        lat: list[float] = []
        # each push was caused by the last state sent before it (one clock: time.monotonic in one process);
        # its rc is the first one after the push carrying its number
        for k, t_push in pushes[1:]:
            i = bisect.bisect_right(states, t_push) - 1
            j = bisect.bisect_left(rx, (t_push, -1000))
            hit = next((t for t, f in rx[j:j + 10] if f == k), None)
            if i >= 0 and hit is not None:
                lat.append((hit - states[i]) * 1000.0)
        v.hold()
        _land(r)
    finally:
        r.close()
    a = np.array(lat)
    return {"samples": float(len(a)), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max())}


def drift(seconds: float, radius_m: float = 1.2, speed_mps: float = 0.5) -> dict[str, float]:
    """Dead-reckoning drift [m] of one drone flying a circle for ``seconds``, steered on its own odometry."""
    r = _rig(1)
    nm = r.names[0]
    v = r.link.vehicles[nm]
    frame = r.frames[nm]
    cx, cy = frame.params.origin_m[0] + radius_m, frame.params.origin_m[1]  # the circle passes the take-off point
    omega = speed_mps / radius_m
    errs: list[float] = []
    try:
        t0 = time.monotonic()
        next_sample = t0 + 1.0
        while (now := time.monotonic()) < t0 + seconds:
            with r.sink.lock:
                od = r.sink.odom[nm][-1]
            x, y, _ = frame.position_to_world(od.position_m)
            # desired point on the circle (phase from the start, counter-clockwise from the take-off point)
            ph = math.pi + omega * (now - t0)
            dx, dy = cx + radius_m * math.cos(ph), cy + radius_m * math.sin(ph)
            ff = (-speed_mps * math.sin(ph), speed_mps * math.cos(ph))
            vx, vy = ff[0] + 1.0 * (dx - x), ff[1] + 1.0 * (dy - y)
            n = frame.velocity_to_vehicle((vx, vy, 0.0))
            v.command(VelocityCommand(n[0], n[1], 0.0, 0.0, now + 0.3))
            if now >= next_sample:
                tx, ty, _, _ = r.emu.truth(nm)
                errs.append(math.hypot(x - tx, y - ty))
                next_sample += 1.0
            time.sleep(0.1)
        v.hold()
        _land(r)
    finally:
        r.close()
    e = np.array(errs)
    return {"seconds": seconds, "final_m": float(e[-1]), "max_m": float(e.max()),
            "rms_m": float(np.sqrt((e ** 2).mean()))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--drones", type=int, nargs="*", default=[1, 4, 8], help="rc stream cases (default: 1 4 8)")
    p.add_argument("--seconds", type=float, default=5.0, help="rc stream and latency window [s] (default 5)")
    p.add_argument("--drift-seconds", type=float, default=60.0, help="the encirclement's length [s] (default 60)")
    p.add_argument("--quick", action="store_true", help="a smoke run: 1 and 2 drones, 2 s windows, 8 s circle")
    a = p.parse_args(argv)
    if a.quick:
        a.drones, a.seconds, a.drift_seconds = [1, 2], 2.0, 8.0
    print("rc stream (the link's 20 Hz stream alone; as received by the emulator):")
    print("| drones | rate per drone min / median [Hz] | gap mean / sd [ms] | gap p99 / max [ms] |")
    print("|---:|---:|---:|---:|")
    for n in a.drones:
        s = rc_stream(n, a.seconds)
        print(f"| {n} | {s['rate_min_hz']:.1f} / {s['rate_median_hz']:.1f} | {s['gap_mean_ms']:.1f} / "
              f"{s['gap_sd_ms']:.1f} | {s['gap_p99_ms']:.1f} / {s['gap_max_ms']:.1f} |", flush=True)
    lat = state_to_rc(a.seconds)
    print(f"state -> rc latency (1 drone, {lat['samples']:.0f} states): p50 {lat['p50_ms']:.1f} ms, "
          f"p99 {lat['p99_ms']:.1f} ms, max {lat['max_ms']:.1f} ms", flush=True)
    dr = drift(a.drift_seconds)
    print(f"dead-reckoning drift over a {dr['seconds']:.0f} s circle (r 1.2 m, 0.5 m/s): final {dr['final_m']:.3f} m, "
          f"max {dr['max_m']:.3f} m, RMS {dr['rms_m']:.3f} m", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
