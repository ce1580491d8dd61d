"""The pymavlink driver against a real PX4 SITL (SIH), inside a loopback-only network namespace (slow tier).

One PX4 instance (system id 1, offboard link to 127.0.0.1:14540) and the driver run in the same
``unshare -n`` namespace with only ``lo`` up, as ``../shared/px4-sitl/README.md`` requires (PX4 binds
0.0.0.0). Checked: connect with the requested rate arriving, pre-flight parameters read, arm, take-off
and OFFBOARD entry, velocity tracking, a stall of the link's threads detected as a loss with PX4's
fallback *not* undone by further commands, ``resume_offboard``, land.

Where it comes from: ``GS_PX4_SITL_DIR`` (a folder with ``run.sh`` as in the shared build, e.g. a
user's own), else the shared tarball ``../shared/px4-sitl/px4-sitl-sih.tar.xz`` unpacked into a
temporary folder. Skips with the reason when neither exists, or when ``unshare -n`` is not allowed.
"""

from __future__ import annotations

import os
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


def test_the_driver_flies_a_real_px4_and_never_silently_retakes_offboard(tmp_path: Path) -> None:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs unshare and ip (a loopback-only network namespace)")
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"unshare -n not allowed here: {probe.stderr.strip()}")
    d = px4_dir(tmp_path)
    client = tmp_path / "client.py"
    client.write_text(CLIENT)
    work = tmp_path / "w0"
    script = (f"ip link set lo up\n"
              f"PX4_PARAM_SDLOG_BACKEND=0 {d / 'run.sh'} 0 {work} > {tmp_path / 'px4.log'} 2>&1 & p0=$!\n"
              f"sleep 2\n"
              f"timeout 150 {sys.executable} {client}; rc=$?\n"
              f"kill -INT $p0; wait $p0\n"
              f"exit $rc\n")
    res = subprocess.run(["unshare", "-n", "bash", "-c", script], capture_output=True, text=True, timeout=200,
                         cwd=ROOT)
    assert res.returncode == 0, f"{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    assert "PX4 SITL OK" in res.stdout
