"""The pymavlink and the MAVSDK drivers against a real PX4 SITL (SIH), inside a loopback-only network namespace
(slow tier).

One PX4 instance and the driver run in the same ``unshare -n`` namespace with only ``lo`` up, as
``../shared/px4-sitl/README.md`` requires (PX4 binds 0.0.0.0).

- pymavlink (``mavlink+udpin``; instance 0: system id 1, offboard link to 127.0.0.1:14540): connect with
  the requested rate arriving, pre-flight parameters read, arm, take-off and OFFBOARD entry, velocity
  tracking, a stall of the link's threads detected as a loss with PX4's fallback *not* undone by further
  commands, ``resume_offboard``, land.
- MAVSDK (``px4+mavsdk``; instance 1: system id 2, 127.0.0.1:14541): connect, pre-flight, OFFBOARD entry,
  velocity tracking; the whole process stopped (SIGSTOP) for longer than COM_OF_LOSS_T, so that PX4 falls
  back, then continued: MAVSDK resumes re-sending by itself, the driver detects the gap and stops the
  stream, and PX4 must end out of OFFBOARD and stay there while the service keeps commanding;
  ``resume_offboard``; then the dead-man: commands stop while MAVSDK keeps re-sending, the vehicle slows to a
  hover after the deadline and lands ``land_after_s`` later.

Where it comes from: ``GS_PX4_SITL_DIR`` (a folder with ``run.sh`` as in the shared build, e.g. a
user's own), else the shared tarball ``../shared/px4-sitl/px4-sitl-sih.tar.xz`` unpacked into a
temporary folder. Skips with the reason when neither exists, or when ``unshare -n`` is not allowed.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
TARBALL = ROOT.parent / "shared" / "px4-sitl" / "px4-sitl-sih.tar.xz"

CLIENT = r'''
import time
from groundstation.drivers.base import Authority, LandedState, LinkContext, VehicleLimits, VelocityCommand
from groundstation.drivers.mavlink import MavlinkLink, MavlinkLinkOptions, MavlinkVehicleOptions

class Sink:
    last = None
    def odometry(self, a, od): Sink.last = od
    def ranges(self, a, r): pass
    def status(self, a, s): pass

link = MavlinkLink("mavlink+udpin://127.0.0.1:14540", MavlinkLinkOptions(), LinkContext(time.monotonic, Sink(), 3.0))
v = link.add_vehicle("a1", MavlinkVehicleOptions(system_id=1), VehicleLimits())
link.open(2.0)
v.connect(20.0)
assert link.measured_rates_hz["a1"] >= 25.0, link.measured_rates_hz
checks = {c.name: c for c in v.preflight(5.0)}
assert checks["param COM_OF_LOSS_T"].ok, checks
# the real PX4's defaults are all judged safe (drivers/px4_params.py), and its id is unique here
assert all(c.ok for n, c in checks.items() if n.startswith("param ") or n == "unique system id"), checks
v.arm(30.0)
v.takeoff(2.0, 40.0)
st = v.status()
assert st.landed_state is LandedState.IN_AIR and st.mode.startswith("offboard"), st
p0 = Sink.last.position_m
for _ in range(30):
    v.command(VelocityCommand(1.0, 0.0, 0.0, None, time.monotonic() + 0.3))
    time.sleep(0.1)
north = Sink.last.position_m[0] - p0[0]
assert north > 1.0, north
with link.lock:  # the link's threads stall for longer than COM_OF_LOSS_T
    time.sleep(1.5)
time.sleep(0.3)
assert v.status().authority is Authority.PILOT, v.status()
for _ in range(30):  # the service keeps commanding: PX4 must stay in its fallback
    v.command(VelocityCommand(1.0, 0.0, 0.0, None, time.monotonic() + 0.3))
    time.sleep(0.1)
st = v.status()
assert not st.mode.startswith("offboard") and st.authority is Authority.PILOT, st
v.resume_offboard(10.0)
assert v.status().mode.startswith("offboard"), v.status()
v.land()
t = time.monotonic()
while time.monotonic() - t < 30 and v.status().landed_state is not LandedState.ON_GROUND:
    time.sleep(0.2)
assert v.status().landed_state is LandedState.ON_GROUND, v.status()
link.close()
print("PX4 SITL OK", round(north, 2))
'''


MAVSDK_CLIENT = r'''
import math, os, signal, subprocess, time
from groundstation.drivers.base import Authority, LandedState, LinkContext, VehicleLimits, VelocityCommand
from groundstation.drivers.px4_mavsdk import Px4MavsdkLink, Px4MavsdkLinkOptions, Px4MavsdkVehicleOptions

class Sink:
    last = None
    def odometry(self, a, od): Sink.last = od
    def ranges(self, a, r): pass
    def status(self, a, s): pass

def speed():
    return math.hypot(*Sink.last.velocity_mps[:2])

LAND_AFTER_S = 3.0
link = Px4MavsdkLink("px4+mavsdk://udpin://127.0.0.1:14541", Px4MavsdkLinkOptions(),
                     LinkContext(time.monotonic, Sink(), LAND_AFTER_S))
v = link.add_vehicle("a2", Px4MavsdkVehicleOptions(system_id=2), VehicleLimits())
link.open(5.0)
t = time.monotonic()
v.connect(30.0)
print("connect_s", round(time.monotonic() - t, 2), "rate_hz", round(link.measured_rates_hz["a2"], 1))
assert link.measured_rates_hz["a2"] >= 25.0, link.measured_rates_hz
t = time.monotonic()
while time.monotonic() - t < 20:  # the estimator's local position takes a few s after boot
    checks = {c.name: c for c in v.preflight(5.0)}
    if checks["local position"].ok:
        break
    time.sleep(0.5)
print("preflight", {n: c.detail for n, c in checks.items()})
assert all(c.ok for c in checks.values()), checks
t = time.monotonic()
v.arm(30.0)
v.takeoff(2.0, 40.0)
st = v.status()
print("takeoff_and_offboard_s", round(time.monotonic() - t, 2), st.mode)
assert st.landed_state is LandedState.IN_AIR and st.mode.startswith("offboard"), st
p0 = Sink.last.position_m
for _ in range(30):
    v.command(VelocityCommand(1.0, 0.0, 0.0, None, time.monotonic() + 0.3))
    time.sleep(0.1)
north = Sink.last.position_m[0] - p0[0]
print("north_m", round(north, 2))
assert north > 1.0, north

# the whole process stops (the service and MAVSDK with it) for longer than COM_OF_LOSS_T
subprocess.Popen(["sh", "-c", f"sleep 1.6; kill -CONT {os.getpid()}"])
os.kill(os.getpid(), signal.SIGSTOP)
t_cont = time.monotonic()
seen, offboard_s, top = [], 0.0, 0.0
while time.monotonic() - t_cont < 3.0:  # the service goes on commanding, as a live one would
    v.command(VelocityCommand(1.0, 0.0, 0.0, None, time.monotonic() + 0.3))
    m = v.status().mode
    if not seen or seen[-1][1] != m:
        seen.append((round(time.monotonic() - t_cont, 3), m))
    if m.startswith("offboard"):
        offboard_s = time.monotonic() - t_cont
    top = max(top, speed())
    time.sleep(0.02)
st = v.status()
print("after_stop modes", seen, "last_offboard_s", round(offboard_s, 2), "max_speed", round(top, 2), st.detail)
assert st.authority is Authority.PILOT and "stalled" in st.detail, st
assert not st.mode.startswith("offboard"), st
for _ in range(20):  # still commanding: PX4 stays in its fallback
    v.command(VelocityCommand(1.0, 0.0, 0.0, None, time.monotonic() + 0.3))
    time.sleep(0.1)
st = v.status()
assert not st.mode.startswith("offboard") and st.authority is Authority.PILOT, st
t = time.monotonic()
v.resume_offboard(15.0)
print("resume_s", round(time.monotonic() - t, 2), v.status().mode)
assert v.status().mode.startswith("offboard"), v.status()

# the dead-man: commands stop, the process lives, MAVSDK re-sends the last set-point by itself
for _ in range(15):
    v.command(VelocityCommand(0.0, 1.0, 0.0, None, time.monotonic() + 0.3))
    time.sleep(0.1)
deadline = time.monotonic() + 0.2  # the last command's deadline, at most
t_slow = t_land = None
while time.monotonic() - deadline < LAND_AFTER_S + 2.0:
    if t_slow is None and speed() < 0.2:
        t_slow = time.monotonic() - deadline
    if t_land is None and v.status().mode.startswith("auto.land"):
        t_land = time.monotonic() - deadline
        break
    time.sleep(0.01)
print("expiry: under_0.2_mps_after_s", t_slow and round(t_slow, 2), "land_after_s", t_land and round(t_land, 2))
assert t_slow is not None and t_slow < 2.5, t_slow  # PX4 decelerates from 1 m/s in about 1.6 s (SIH)
assert t_land is not None and LAND_AFTER_S - 0.1 < t_land < LAND_AFTER_S + 1.2, t_land  # + the 1 Hz heartbeat
t = time.monotonic()
while time.monotonic() - t < 40 and v.status().landed_state is not LandedState.ON_GROUND:
    time.sleep(0.2)
assert v.status().landed_state is LandedState.ON_GROUND, v.status()
print("landed_s", round(time.monotonic() - t, 1))
link.close()
print("PX4 SITL MAVSDK OK")
'''


def px4_dir(tmp: Path) -> Path:
    own = os.environ.get("GS_PX4_SITL_DIR")
    if own:
        d = Path(own)
        if not (d / "run.sh").is_file():
            pytest.skip(f"GS_PX4_SITL_DIR={own}: no run.sh there")
        return d
    if not TARBALL.is_file():
        pytest.skip(f"no PX4 SITL: set GS_PX4_SITL_DIR, or put the build at {TARBALL}")
    with tarfile.open(TARBALL) as tf:
        tf.extractall(tmp, filter="tar")
    return tmp / "px4-sitl"


def run_in_namespace(tmp_path: Path, client_src: str, instance: int, params: str = ""
                     ) -> subprocess.CompletedProcess[str]:
    """PX4 SITL instance ``instance`` (``params``: ``PX4_PARAM_<NAME>=<value>`` words) and ``client_src`` (Python) in
    one loopback-only namespace; the result."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs unshare and ip (a loopback-only network namespace)")
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"unshare -n not allowed here: {probe.stderr.strip()}")
    d = px4_dir(tmp_path)
    client = tmp_path / "client.py"
    client.write_text(client_src)
    work = tmp_path / f"w{instance}"
    script = (f"ip link set lo up\n"
              f"PX4_PARAM_SDLOG_BACKEND=0 {params} {d / 'run.sh'} {instance} {work} > {tmp_path / 'px4.log'} 2>&1 "
              f"& p0=$!\n"
              f"sleep 2\n"
              f"timeout 150 {sys.executable} {client}; rc=$?\n"
              f"kill -INT $p0; wait $p0\n"
              f"exit $rc\n")
    return subprocess.run(["unshare", "-n", "bash", "-c", script], capture_output=True, text=True, timeout=200,
                          cwd=ROOT)


def test_the_driver_flies_a_real_px4_and_never_silently_retakes_offboard(tmp_path: Path) -> None:
    res = run_in_namespace(tmp_path, CLIENT, 0)
    assert res.returncode == 0, f"{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    assert "PX4 SITL OK" in res.stdout


def test_the_mavsdk_driver_holds_and_lands_a_real_px4_while_mavsdk_resends(tmp_path: Path) -> None:
    pytest.importorskip("mavsdk")
    # the offboard-loss action Hold (5): RTL (the default without RC) may land at once this close to home,
    # leaving nothing to resume
    res = run_in_namespace(tmp_path, MAVSDK_CLIENT, 1, "PX4_PARAM_COM_OBL_RC_ACT=5")
    out = re.sub(r"\x1b\[[0-9;]*m", "", res.stdout)
    assert res.returncode == 0, f"{out[-4000:]}\n{res.stderr[-3000:]}"
    assert "PX4 SITL MAVSDK OK" in out
    px4_log = (tmp_path / "px4.log").read_text(errors="replace")
    # PX4's own log: one activation during the stop, and one more each time it took OFFBOARD back when MAVSDK's
    # re-sending resumed with the process and then lost it again when the driver stopped that stream
    print(out, "PX4 failsafe activations:", px4_log.count("Failsafe activated"))  # the figures (pytest -s)
