"""kill -9 of the service mid-flight against a real PX4 SITL (SIH) flown by the pymavlink driver (issue 9, part 5).

Everything runs inside one ``unshare -n`` namespace with only ``lo`` up (PX4 binds 0.0.0.0): PX4 instance
:data:`INSTANCE` (system id INSTANCE + 1, offboard link to 127.0.0.1:14540 + INSTANCE), ``groundstation
service`` as a subprocess (real time, signed with a key from ``groundstation keygen``) and, in the client process
(this file run as a script), the drivers: a ``mavlink+udpin://`` link, connect, arm, take off, then the host's own
loop. The team is one agent around a virtual target (the service computes its range). Once the service flies the
vehicle, it is killed -9; measured on the host clock: the time to the first zero set-point (the driver's
stream) and to PX4's own report of landing (EXTENDED_SYS_STATE), and whether any command was flown after.

:func:`px4_kill9` (the runner's ``px4`` fault) unpacks ``../shared/px4-sitl/px4-sitl-sih.tar.xz`` (or uses
``GS_PX4_SITL_DIR``) and runs it; it raises :class:`UnavailableError` when there is no PX4 or no ``unshare -n``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from faults.harness import Result

ROOT = Path(__file__).resolve().parents[2]
TARBALL = ROOT.parent / "shared" / "px4-sitl" / "px4-sitl-sih.tar.xz"
INSTANCE = 2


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


def px4_kill9(tmp: Path, seed: int = 0) -> Result:
    from faults.harness import Result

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
              f"timeout 120 {sys.executable} {Path(__file__).resolve()} {tmp}; rc=$?\n"
              f"kill -INT $p0; wait $p0\n"
              f"exit $rc\n")
    res = subprocess.run(["unshare", "-n", "bash", "-c", script], capture_output=True, text=True, timeout=180,
                         cwd=ROOT)
    r = Result("service kill -9, real PX4 SITL (pymavlink driver)")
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


def _client(tmp: Path) -> dict[str, object]:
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
        links=(LinkConfig("px4", f"mavlink+udpin://127.0.0.1:{14540 + INSTANCE}"),),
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
            c = v._cmd  # type: ignore[attr-defined]  # the set-point the driver streams (None: zero)
            return c is not None and (c.vx_mps, c.vy_mps) != (0.0, 0.0) and time.monotonic() < c.valid_until_s

        end = time.monotonic() + 20.0
        while not moving() and time.monotonic() < end:
            time.sleep(0.02)
        if not moving():
            last = host.gate("p1").command
            notes.append(f"the service never flew the vehicle (last command {last}; gate {host.gate('p1').lost}; "
                         f"service said: {svc.text[-600:]!r})")
        time.sleep(1.0)
        t0 = time.monotonic()
        svc.signal(signal.SIGKILL)
        end = t0 + h.LAND_AFTER_S + 10.0
        while time.monotonic() < end:
            now = time.monotonic()
            if t["hold"] is None and not moving():
                t["hold"] = now - t0
            elif t["hold"] is not None and moving():
                flown += 1
            if v.status().landed_state in (LandedState.LANDING, LandedState.ON_GROUND):
                t["land"] = now - t0
                break
            time.sleep(0.005)
        if t["land"] is None:
            notes.append("PX4 never reported landing")
        down = time.monotonic() + 30.0
        while v.status().landed_state is not LandedState.ON_GROUND and time.monotonic() < down:
            time.sleep(0.1)
        touchdown = time.monotonic() - t0
        if t["hold"] is not None and t["hold"] > h.TTL_S + h.SLACK_S:
            notes.append(f"hold after {t['hold']:.3f} s")
        if t["land"] is not None and t["land"] > h.LAND_AFTER_S + h.TTL_S + 1.0:  # PX4's landed state: 5 Hz
            notes.append(f"PX4 reported landing after {t['land']:.3f} s")
        if flown:
            notes.append(f"{flown} samples flew after the hold")
        return {"hold_s": t["hold"], "land_s": t["land"], "touchdown_s": round(touchdown, 2),
                "flown_after_hold": flown, "notes": notes}
    finally:
        stack.close("px4 fault scenario over")
        svc.kill()


if __name__ == "__main__":
    print("PX4RESULT " + json.dumps(_client(Path(sys.argv[1]))), flush=True)
