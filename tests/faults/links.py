"""Fault injection on the vehicle links (issue 9, part 5): the Tello SDK over UDP and MAVLink over UDP, each
through the lossy proxy (tests/faults/proxy.py) to its emulator, on loopback only.

The test plays the host: it commands the vehicle at 10 Hz with deadlines (``ttl_s``), a ramp of speeds so that
the emulator can tell which command each set-point it applies came from (command k: ``0.10 + 0.01 k`` m/s
forward), stops for a while (the link's watchdog must hold the vehicle at the deadline), and repeats; the last
stop ends in the watchdog's landing. Measured on the emulator, on the wall clock both sides share:

- ``out_of_order``: set-points applied that come from an older command than one already applied;
- ``lost``: commands of which no set-point reached the vehicle;
- hold: from a command's deadline to the first zero set-point after which no non-zero one is applied;
- land: from the last deadline to the landing (the emulator's ``land``, or PX4's AUTO_LAND).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from faults.harness import Result
from faults.proxy import Faults, UdpProxy
from groundstation.drivers.base import LinkContext, VehicleLimits, VelocityCommand

TTL_S = 0.25
LAND_AFTER_S = 1.5
PERIOD_S = 0.1
RAMP0 = 0.10
RAMP_STEP = 0.01
LINK_FAULTS = Faults(loss=0.2, delay_s=0.01, jitter_s=0.02, reorder=0.2, reorder_s=0.08, duplicate=0.2)


def _moving_rc(data: bytes) -> bool:
    return data.startswith(b"rc ") and data.strip() != b"rc 0 0 0 0"


LATE_RC = Faults(reorder_s=0.2, late=_moving_rc)
"""Every non-zero rc reaches the drone 200 ms late: the last one before a deadline arrives after the stop's
first zeros (a Wi-Fi retry burst does this)."""


class _Sink:
    def odometry(self, agent_id: str, odom: Any) -> None:
        pass

    def ranges(self, agent_id: str, readings: list[Any]) -> None:
        pass

    def status(self, agent_id: str, status: Any) -> None:
        pass


@dataclass
class Stall:
    """Freeze the link (every datagram held, both ways) ``after_s`` into the second cycle for ``for_s``, then
    release the backlog at once. Filled in: when it was released and the index of the newest command then."""

    proxies: tuple[UdpProxy, ...]
    after_s: float = 0.2
    for_s: float = 0.5
    restored_at: float | None = None
    newest_k: int = -1


def _fly_cycles(cmd: Callable[[VelocityCommand], None], cycles: int, fly_s: float,
                pause_s: float, stall: Stall | None = None) -> tuple[list[float], list[float], list[float]]:
    """Command the ramp for ``fly_s``, pause ``pause_s`` (the last pause: until landed, by the caller);
    returns (each cycle's start, the deadline of each cycle's last command, the speed of every command sent)."""
    starts: list[float] = []
    deadlines: list[float] = []
    speeds: list[float] = []
    k = 0
    for c in range(cycles):
        starts.append(time.monotonic())
        end = time.monotonic() + fly_s
        dl = time.monotonic()
        while time.monotonic() < end:
            if stall is not None and c == 1:
                into = time.monotonic() - starts[-1]
                if stall.restored_at is None and into >= stall.after_s + stall.for_s:
                    for p in stall.proxies:
                        p.restore()
                    stall.restored_at, stall.newest_k = time.monotonic(), k - 1
                elif stall.restored_at is None and into >= stall.after_s and not stall.proxies[0].counts.held:
                    for p in stall.proxies:
                        p.stall()
            v = RAMP0 + RAMP_STEP * k
            k += 1
            speeds.append(v)
            dl = time.monotonic() + TTL_S
            cmd(VelocityCommand(v, 0.0, 0.0, None, dl))
            time.sleep(PERIOD_S)
        deadlines.append(dl)
        if c < cycles - 1:
            time.sleep(pause_s)
    return starts, deadlines, speeds


HOLD_BOUND_S = 0.5
"""A hold must come within this of the deadline on the faulted links (20 Hz streams, 20 % loss, late ones)."""


def _analyse_stall(r: Result, applied: list[tuple[float, float]], stall: Stall) -> None:
    """After the link returned: set-points applied from commands older than the newest one sent before the
    release (the backlog replayed), and for how long."""
    if stall.restored_at is None:
        r.check(False, "the stall never ended")
        return
    stale = [t for t, v in applied if t >= stall.restored_at and v > 0.0
             and round((v - RAMP0) / RAMP_STEP) < stall.newest_k - 1]
    r.extra["replayed_after_return"] = len(stale)
    r.extra["replay_lasted_s"] = round(max(stale) - stall.restored_at, 3) if stale else 0.0
    r.bad += len(stale)


def _analyse(r: Result, applied: list[tuple[float, float]], starts: list[float], deadlines: list[float],
             speeds: list[float], landed_at: float | None) -> None:
    """``applied``: (time, forward speed [m/s]) of every set-point the vehicle applied, in order."""
    newest = -1
    seen: set[int] = set()
    for _, v in applied:
        if v <= 0.0:
            continue
        k = round((v - RAMP0) / RAMP_STEP)
        if k < newest:
            r.bad += 1
        newest = max(newest, k)
        seen.add(k)
    r.lost += sum(1 for k in range(len(speeds)) if k not in seen)
    holds: list[float] = []
    for i, dl in enumerate(deadlines):
        end = starts[i + 1] if i + 1 < len(deadlines) else (landed_at or dl + LAND_AFTER_S + 1.0)
        window = [(t, v) for t, v in applied if dl - 0.05 <= t < end]
        last_nonzero = max((t for t, v in window if v > 0.0), default=None)
        zero = [t for t, v in window if v == 0.0 and t >= dl - 0.05 and (last_nonzero is None or t > last_nonzero)]
        if zero:
            holds.append(max(0.0, zero[0] - dl))
        else:
            r.check(False, f"cycle {i}: no zero set-point after the last non-zero one (flew on until {end - dl:.2f} s)")
            holds.append(end - dl)
    r.hold_s = max(holds) if holds else None
    r.check(r.hold_s is not None and r.hold_s <= HOLD_BOUND_S, f"held {r.hold_s} s after a deadline")
    r.extra["holds_s"] = [round(h, 3) for h in holds]
    if landed_at is None:
        r.check(False, "never landed")
    else:
        r.land_s = landed_at - deadlines[-1]


def tello_link(seed: int = 0, faults: Faults | None = None, cycles: int = 4, fly_s: float = 0.8,
               pause_s: float = 0.5, directions: tuple[str, ...] = ("up", "down"),
               stall_s: float | None = None) -> Result:
    from contract.factories_tello import process_ports

    from groundstation.drivers.tello import TelloLink, TelloLinkOptions
    from groundstation.sitl.tello_emulator import TelloEmulator, TelloEmulatorOptions, free_udp_port
    from groundstation.sitl.world import SimVehicle

    f = faults or LINK_FAULTS
    way = "both ways" if len(directions) == 2 else "to the drone"
    r = Result(f"Tello SDK link frozen {stall_s:g} s mid-flight, the backlog released at once" if stall_s else
               f"Tello SDK link: every moving rc {f.reorder_s * 1000:.0f} ms late ({way})" if f.late else
               f"Tello SDK link: {f.loss:.0%} loss, {f.delay_s * 1000:.0f}+{f.jitter_s * 1000:.0f} ms, "
               f"{f.duplicate:.0%} dup, {f.reorder:.0%} reorder by {f.reorder_s * 1000:.0f} ms ({way})")
    local, state = process_ports()
    drone_ip, proxy_ip, client_ip = "127.0.0.2", "127.0.0.9", "127.0.0.10"
    port = free_udp_port(drone_ip)
    emu_state = free_udp_port(client_ip)
    emu = TelloEmulator({"d0": (drone_ip, SimVehicle("d0", np.array([0.0, 0.0, 0.0])))},
                        TelloEmulatorOptions(command_port=port, state_port=emu_state, takeoff_s=0.5,
                                             takeoff_height_m=1.0))
    emu.start()
    # commands and replies: driver <-> 127.0.0.9 (the proxy) <-> the drone; the drone sees the client 127.0.0.10
    cmd_proxy = UdpProxy((drone_ip, port), f, seed=seed, listen=(proxy_ip, port), bind_ip=client_ip,
                         directions=directions).start()
    # state: the drone -> 127.0.0.10 (the proxy) -> djitellopy's state port, from 127.0.0.9 (the drone it knows)
    st_proxy = UdpProxy(("127.0.0.1", state), f, seed=seed + 1, listen=(client_ip, emu_state),
                        bind_ip=proxy_ip).start()
    link = TelloLink(f"tello://{proxy_ip}", TelloLinkOptions(command_port=port, local_command_port=local,
                                                             state_port=state),
                     LinkContext(clock=time.monotonic, sink=_Sink(), land_after_s=LAND_AFTER_S))
    v = link.add_vehicle("t1", {"ip": proxy_ip}, VehicleLimits())
    d = emu.drones["d0"]
    applied: list[tuple[float, float]] = []
    landed_at: list[float] = []
    orig = d.handle
    flying = threading.Event()

    def handle(data: bytes, addr: tuple[str, int], now_s: float) -> None:
        text = data.decode("ascii", "replace").strip()
        if flying.is_set() and text.startswith("rc "):
            applied.append((now_s, int(text.split()[2]) * 0.01))
        elif flying.is_set() and text == "land" and not landed_at:
            landed_at.append(now_s)
        orig(data, addr, now_s)

    d.handle = handle  # type: ignore[method-assign]
    try:
        link.open(2.0)
        v.connect(5.0)
        v.takeoff(1.0, 10.0)
        flying.set()
        cmd_proxy.active = st_proxy.active = True
        stall = None if stall_s is None else Stall((cmd_proxy, st_proxy), for_s=stall_s)
        starts, deadlines, speeds = _fly_cycles(v.command, cycles, max(fly_s, 0.4 + (stall_s or 0.0)), pause_s,
                                                stall)
        end = time.monotonic() + LAND_AFTER_S + 3.0
        while not landed_at and time.monotonic() < end:
            time.sleep(0.02)
        _analyse(r, applied, starts, deadlines, speeds, landed_at[0] if landed_at else None)
        if stall is not None:
            _analyse_stall(r, applied, stall)
        r.extra["proxy"] = {"cmd": cmd_proxy.counts.dropped, "state": st_proxy.counts.dropped}
    finally:
        with contextlib.suppress(Exception):
            link.close()
        cmd_proxy.close()
        st_proxy.close()
        emu.close()
    return r


def mavlink_link(seed: int = 0, faults: Faults | None = None, cycles: int = 4, fly_s: float = 0.8,
                 pause_s: float = 0.5, stall_s: float | None = None) -> Result:
    from groundstation.drivers.mavlink import MavlinkLink, MavlinkLinkOptions, MavlinkVehicleOptions
    from groundstation.sitl.mavlink_emulator import EmulatedVehicle, MavlinkEmulator
    from groundstation.sitl.world import SimVehicle, SimWorld

    f = faults or LINK_FAULTS
    r = Result(f"MAVLink link frozen {stall_s:g} s mid-flight, the backlog released at once" if stall_s else
               f"MAVLink link: {f.loss:.0%} loss, {f.delay_s * 1000:.0f}+{f.jitter_s * 1000:.0f} ms, "
               f"{f.duplicate:.0%} dup, {f.reorder:.0%} reorder by {f.reorder_s * 1000:.0f} ms (both ways)")
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    world = SimWorld(dt_s=0.1, vehicles={"m1": SimVehicle("m1", np.array([0.0, 0.0, 0.0]))}, targets={}, seed=0)
    link = MavlinkLink(f"mavlink+udpin://127.0.0.1:{port}", MavlinkLinkOptions(),
                       LinkContext(clock=time.monotonic, sink=_Sink(), land_after_s=LAND_AFTER_S))
    v = link.add_vehicle("m1", MavlinkVehicleOptions(system_id=1), VehicleLimits())
    link.open(2.0)
    proxy = UdpProxy(("127.0.0.1", port), f, seed=seed).start()
    emu = MavlinkEmulator(world, [EmulatedVehicle("m1", 1, proxy.port)]).start()
    ev = emu.vehicle(1)
    applied: list[tuple[float, float]] = []
    landed_at: list[float] = []
    orig = ev.setpoint
    flying = threading.Event()

    def setpoint(msg: Any, now_s: float) -> None:
        if flying.is_set():
            applied.append((now_s, float(msg.vx)))
        orig(msg, now_s)

    ev.setpoint = setpoint  # type: ignore[method-assign]
    try:
        v.connect(5.0)
        v.arm(5.0)
        v.takeoff(1.0, 10.0)
        flying.set()
        proxy.active = True
        stall = None if stall_s is None else Stall((proxy,), for_s=stall_s)
        starts, deadlines, speeds = _fly_cycles(v.command, cycles, max(fly_s, 0.4 + (stall_s or 0.0)), pause_s,
                                                stall)
        end = time.monotonic() + LAND_AFTER_S + 3.0
        while time.monotonic() < end:
            if ev.mode == "auto.land":
                landed_at.append(time.monotonic())
                break
            time.sleep(0.005)
        _analyse(r, applied, starts, deadlines, speeds, landed_at[0] if landed_at else None)
        if stall is not None:
            _analyse_stall(r, applied, stall)
        r.extra["proxy"] = dataclasses_counts(proxy)
    finally:
        with contextlib.suppress(Exception):
            link.close()
        emu.stop()
        proxy.close()
    return r


def dataclasses_counts(proxy: UdpProxy) -> dict[str, Any]:
    import dataclasses

    return dataclasses.asdict(proxy.counts)
