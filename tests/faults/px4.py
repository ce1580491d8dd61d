"""kill -9 of the service mid-flight against a real PX4 SITL (SIH) flown by the pymavlink driver or the MAVSDK
driver (issue 9, part 5).

Everything runs inside one ``unshare -n`` namespace with only ``lo`` up (PX4 binds 0.0.0.0): PX4 instance
:data:`INSTANCE` (system id INSTANCE + 1, offboard link to 127.0.0.1:14540 + INSTANCE), ``groundstation
service`` as a subprocess (real time, signed with a key from ``groundstation keygen``) and, in the client process
(this file run as a script), the drivers: a ``mavlink+udpin://`` link (``pymavlink``) or a
``px4+mavsdk://udpin://`` one (``mavsdk``), connect, arm, take off, then the host's own loop. The team is one agent
around a virtual target (the service computes its range). Once the service flies the vehicle, it is killed -9;
measured on the host clock: the time to the first zero set-point the driver streams (pymavlink: its own stream's
command; MAVSDK: the set-point libmavsdk re-sends at 20 Hz by itself) and to PX4's own report of landing
(EXTENDED_SYS_STATE's landed state, or AUTO_LAND in its heartbeat, read raw from the driver: its ``status()`` says
LANDING as soon as the driver commands it, ``land_commanded_s``), and whether a non-zero set-point was streamed
after. MAVSDK also: when its stream stopped, and whether it was still on in any sample after PX4 was seen landing
(it must not be). Both: PX4's horizontal speed (the host's odometry) at the fault and 1 s after it.

:func:`px4_kill9` (the runner's ``px4`` and ``px4-mavsdk`` faults; ``driver``: :data:`DRIVERS`) unpacks
``../shared/px4-sitl/px4-sitl-sih.tar.xz`` (or uses ``GS_PX4_SITL_DIR``) and runs it; it raises
:class:`UnavailableError` when there is no PX4, no ``unshare -n``, or (``mavsdk``) no MAVSDK driver.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from faults.harness import Result

ROOT = Path(__file__).resolve().parents[2]
TARBALL = ROOT.parent / "shared" / "px4-sitl" / "px4-sitl-sih.tar.xz"
INSTANCE = 2
FAULTS = ("kill9", "sigstop")
SIGSTOP_S = 1.2
"""How long ``fault = "sigstop"`` keeps the service stopped [s] (longer than ``failsafe.service_lost_after_s``)."""
DRIVERS: tuple[str, ...] = ("pymavlink", "mavsdk")
"""What flies the vehicle: ``pymavlink`` (``drivers/mavlink.py``) or ``mavsdk`` (``drivers/px4_mavsdk.py``)."""


class UnavailableError(RuntimeError):
    """No PX4 SITL here, or no loopback-only namespace."""


def _px4_dir(tmp: Path) -> Path:
    own = os.environ.get("GS_PX4_SITL_DIR")
    if own:
        if not (Path(own) / "run.sh").is_file():
            raise UnavailableError(f"GS_PX4_SITL_DIR={own}: no run.sh there")
        return Path(own)
    if not TARBALL.is_file():
        raise UnavailableError(f"no PX4 SITL: set GS_PX4_SITL_DIR, or put the build at {TARBALL}")
    with tarfile.open(TARBALL) as tf:
        tf.extractall(tmp, filter="tar")
    return tmp / "px4-sitl"


def px4_kill9(tmp: Path, seed: int = 0, driver: str = "pymavlink", fault: str = "kill9") -> Result:
    """The service killed -9 (``fault = "kill9"``) or stopped for :data:`SIGSTOP_S` and continued (``"sigstop"``)
    mid-flight, the vehicle a real PX4 flown by ``driver``; measured inside the namespace (module docstring)."""
    from faults.harness import Result

    if driver not in DRIVERS:
        raise ValueError(f"driver {driver!r}: expected one of {', '.join(DRIVERS)}")
    if fault not in FAULTS:
        raise ValueError(f"fault {fault!r}: expected one of {', '.join(FAULTS)}")
    if driver == "mavsdk":
        from groundstation.app.emulated import px4_unavailable

        why = px4_unavailable()
        if why is not None:
            raise UnavailableError(f"the MAVSDK driver cannot load here: {why}")
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        raise UnavailableError("needs unshare and ip (a loopback-only network namespace)")
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        raise UnavailableError(f"unshare -n not allowed here: {probe.stderr.strip()}")
    d = _px4_dir(tmp)
    work = tmp / "w"
    script = (f"ip link set lo up\n"
              f"PX4_PARAM_SDLOG_BACKEND=0 {d / 'run.sh'} {INSTANCE} {work} > {tmp / 'px4.log'} 2>&1 & p0=$!\n"
              f"sleep 1\n"
              f"timeout 120 {sys.executable} {Path(__file__).resolve()} {tmp} {driver} {fault}; rc=$?\n"
              f"kill -INT $p0; wait $p0\n"
              f"exit $rc\n")
    res = subprocess.run(["unshare", "-n", "bash", "-c", script], capture_output=True, text=True, timeout=180,
                         cwd=ROOT)
    what = "service kill -9" if fault == "kill9" else f"service SIGSTOP {SIGSTOP_S:g} s, then SIGCONT"
    r = Result(f"{what}, real PX4 SITL ({'MAVSDK' if driver == 'mavsdk' else 'pymavlink'} driver)")
    line = next((ln for ln in res.stdout.splitlines() if ln.startswith("PX4RESULT ")), None)
    if line is None:
        r.check(False, f"no result (status {res.returncode}): {res.stdout[-1500:]} {res.stderr[-1500:]}")
        return r
    out = json.loads(line.split(" ", 1)[1])
    r.hold_s, r.land_s, r.bad = out["hold_s"], out["land_s"], out["flown_after_hold"]
    r.extra = {k: v for k, v in out.items() if k not in ("hold_s", "land_s", "flown_after_hold")}
    for note in out["notes"]:
        r.check(False, note)
    return r


# --------------------------------------------------------------------------- the client, inside the namespace


def _client(tmp: Path, driver: str, fault: str = "kill9") -> dict[str, object]:
    sys.path.insert(0, str(ROOT / "tests"))
    from faults import harness as h
    from groundstation.app.launcher import Stack
    from groundstation.config import AgentConfig, LinkConfig, TargetConfig, ZenohSettings, paper_scenario
    from groundstation.core.frames import FrameParams
    from groundstation.drivers.base import LandedState

    notes: list[str] = []
    key = h.keygen(tmp)
    base = paper_scenario()
    motion = dataclasses.replace(base.targets[0].motion, jumps_enabled=False, initial_m=(0.0, 0.0))
    cfg = base.replace(
        links=(LinkConfig("px4", f"px4+mavsdk://udpin://127.0.0.1:{14540 + INSTANCE}" if driver == "mavsdk"
                          else f"mavlink+udpin://127.0.0.1:{14540 + INSTANCE}"),),
        agents=(AgentConfig("p1", link="px4", vehicle={"system_id": INSTANCE + 1},
                            frame=FrameParams(origin_m=(0.0, 0.0, 0.0), convention="ned"),
                            initial_position_m=(0.0, 0.0)),),
        targets=(TargetConfig("target", ("p1",), (0.5, 0.5), motion, virtual=True),))
    cfg = h.tune(cfg, key, ZenohSettings(listen=("tcp/127.0.0.1:7447",)))
    # one vehicle has one range: without this the team would hold position after 3 s (fewer than two ranges)
    cfg = cfg.replace(service=dataclasses.replace(cfg.service, ranges_lost_hold_s=0.0))
    svc = h.start_service(h.write(cfg, tmp / "service.toml"))
    stack = Stack(cfg, speed=1.0, record=False, role="drivers")
    t: dict[str, float | None] = {"hold": None, "land": None}
    flown = 0
    try:
        stack.open(takeoff=False, wait_service_s=15.0)
        assert stack.fleet is not None
        stack.fleet.open(15.0)
        host = stack.host
        for phase, res in (("connect", host.connect_all(30.0)),
                           ("takeoff", host.takeoff_all(cfg.limits.altitude_m, 60.0))):
            bad = [f"{r.agent_id}: {r.detail}" for r in res.values() if not r.ok]
            if bad:
                raise RuntimeError(f"{phase} failed: {bad}")
        stack.start_host()
        v = host.vehicle("p1")

        def moving() -> bool:
            if driver == "mavsdk":  # the set-point libmavsdk re-sends at 20 Hz (None: its stream stopped)
                sp = v._sent  # type: ignore[attr-defined]
                return sp is not None and (sp[0], sp[1]) != (0.0, 0.0)
            c = v._cmd  # type: ignore[attr-defined]  # the set-point the driver streams (None: zero)
            return c is not None and (c.vx_mps, c.vy_mps) != (0.0, 0.0) and time.monotonic() < c.valid_until_s

        def streaming() -> bool:
            return driver != "mavsdk" or v._sent is not None  # type: ignore[attr-defined]

        speeds: list[tuple[float, float]] = []

        def on_odom(kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:  # the host's odom [world]
            speeds.append((time.monotonic(), math.hypot(float(msg["vx"]), float(msg["vy"]))))

        assert stack.drv_bus is not None
        stack.drv_bus.subscribe(stack.drv_bus.keys.odom("p1"), on_odom)

        end = time.monotonic() + 20.0
        while not moving() and time.monotonic() < end:
            time.sleep(0.02)
        if not moving():
            last = host.gate("p1").command
            notes.append(f"the service never flew the vehicle (last command {last}; gate {host.gate('p1').lost}; "
                         f"service said: {svc.text[-600:]!r})")
        time.sleep(1.0)
        t0 = time.monotonic()
        svc.signal(signal.SIGKILL if fault == "kill9" else signal.SIGSTOP)
        resumed = fault == "kill9"  # a SIGSTOPped service is continued SIGSTOP_S later: its commands must not fly
        end = t0 + h.LAND_AFTER_S + 10.0
        stream_stop: float | None = None
        t_cmd: float | None = None  # the driver's landing (its status says LANDING as soon as it commands it)
        streamed_landing = 0  # samples in which MAVSDK's stream was still on after PX4 was seen landing
        changes: list[tuple[float, str]] = []  # (s after the fault, what the driver and PX4 said), when it changed

        def px4_landing() -> bool:  # PX4's own word: EXTENDED_SYS_STATE's landed state, or AUTO_LAND in the heartbeat
            return (v._landed in (LandedState.LANDING, LandedState.ON_GROUND)  # type: ignore[attr-defined]
                    or v.mode == "auto.land")  # type: ignore[attr-defined]

        def note_state(now: float) -> None:
            st = (f"{getattr(v, '_state', '')} streaming={streaming()} px4 "
                  f"{v._landed.name} {v.mode}")  # type: ignore[attr-defined]
            if not changes or changes[-1][1] != st:
                changes.append((round(now - t0, 3), st))

        while time.monotonic() < end:
            now = time.monotonic()
            if not resumed and now - t0 >= SIGSTOP_S:
                svc.signal(signal.SIGCONT)
                resumed = True
            if t["hold"] is None and not moving():
                t["hold"] = now - t0
            elif t["hold"] is not None and moving():
                flown += 1
            if t_cmd is None and v.status().landed_state in (LandedState.LANDING, LandedState.ON_GROUND):
                t_cmd = now - t0
            landing = px4_landing()
            on = streaming()  # read after PX4's state: on now means on after PX4 was seen landing
            if stream_stop is None and not on:
                stream_stop = now - t0
            note_state(now)
            if landing:
                t["land"] = now - t0
                streamed_landing += on
                break
            time.sleep(0.005)
        more: dict[str, object] = {"land_commanded_s": None if t_cmd is None else round(t_cmd, 3)}
        if t["land"] is None:
            notes.append("PX4 never reported landing")
        down = time.monotonic() + 30.0
        while v._landed is not LandedState.ON_GROUND and time.monotonic() < down:  # type: ignore[attr-defined]
            streamed_landing += streaming()
            note_state(time.monotonic())
            time.sleep(0.02)
        note_state(time.monotonic())
        if driver == "mavsdk":
            more["stream_stopped_s"] = None if stream_stop is None else round(stream_stop, 3)
            more["streamed_while_landing"] = streamed_landing
            if stream_stop is None or streamed_landing:
                notes.append(f"MAVSDK's stream not stopped before PX4 reported landing (stopped {stream_stop} s; "
                             f"{streamed_landing} samples streaming while landing): {changes[:30]}")
        more["changes"] = changes[:30]
        touchdown = time.monotonic() - t0
        if t["hold"] is not None and t["hold"] > h.TTL_S + h.SLACK_S:
            notes.append(f"hold after {t['hold']:.3f} s")
        if t["land"] is not None and t["land"] > h.LAND_AFTER_S + h.TTL_S + 1.0:  # landed state 5 Hz, mode 1 Hz
            notes.append(f"PX4 reported landing after {t['land']:.3f} s")
        if flown:
            notes.append(f"{flown} samples flew after the hold")
        after = [sp for at, sp in speeds if at >= t0 + 1.0]
        more["speed_1s_after_mps"] = round(after[0], 3) if after else None
        before = [sp for at, sp in speeds if t0 - 0.5 <= at < t0]
        more["speed_at_fault_mps"] = round(before[-1], 3) if before else None
        return {"hold_s": t["hold"], "land_s": t["land"], "touchdown_s": round(touchdown, 2),
                "flown_after_hold": flown, "notes": notes, **more}
    finally:
        stack.close("px4 fault scenario over")
        svc.kill()


if __name__ == "__main__":
    print("PX4RESULT " + json.dumps(_client(Path(sys.argv[1]), sys.argv[2] if len(sys.argv) > 2 else "pymavlink",
                                             sys.argv[3] if len(sys.argv) > 3 else "kill9")), flush=True)
