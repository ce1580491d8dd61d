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
- Both at once through ``groundstation fly`` (a subprocess in the namespace): instances 0 and 1, agent a1 by
  pymavlink and a2 by MAVSDK around a virtual target for 15 s; PX4's own mode and landed state read from its GCS
  link (127.0.0.1:14550) by a passive listener; the encirclement judged from the run folder over PX4's
  OFFBOARD-to-LAND span.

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

# one worker for every real PX4 (pytest-xdist): PX4 locks /tmp/px4_lock-<instance> across network namespaces
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("px4")]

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


def require_loopback_namespace() -> None:
    """Skip unless this machine lets us run PX4 in a loopback-only network namespace (``unshare -n``, ``ip``)."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs unshare and ip (a loopback-only network namespace)")
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"unshare -n not allowed here: {probe.stderr.strip()}")


def run_in_namespace(tmp_path: Path, client_src: str, instance: int, params: str = ""
                     ) -> subprocess.CompletedProcess[str]:
    """PX4 SITL instance ``instance`` (``params``: ``PX4_PARAM_<NAME>=<value>`` words) and ``client_src`` (Python) in
    one loopback-only namespace; the result."""
    require_loopback_namespace()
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


LAT0_DEG = 47.397742
"""SIH's default home latitude (SIH_LOC_LAT0): every instance starts there unless told otherwise."""
LON0_DEG = 8.545594
"""SIH's default home longitude (SIH_LOC_LON0)."""
A2_EAST_M = 5.0
"""Instance 1 starts this far east of instance 0 (its SIH home longitude moved by PX4_HOME_LON)."""

TWO_PX4_TOML = """\
# Two PX4 SITL (SIH) instances flown by `groundstation fly` around a virtual target
# (tests/integration/test_px4_sitl.py writes it; docs/drivers/px4.md). World: x east, y north, z up.
# a1: instance 0 (system id 1), pymavlink; a2: instance 1 (system id 2), MAVSDK, started {east:g} m east of
# instance 0 (PX4_HOME_LON): each local NED frame's origin is its own start, so a2's is at [{east:g}, 0, 0].
dt_s = 0.1

[service]
mode = "realtime"

[failsafe]
land_after_s = 3.0

[controller]
radius_m = 2.0
omega_rad_per_tick = 0.05   # 0.5 rad/s: 1 m/s on the circle (the default 1.3 rad/s saturates PX4's tracking)
alpha = -0.3                # the radial gain per tick: the default -0.85 (8.5 /s) oscillates with PX4's ~0.4 s response

[limits]
altitude_m = 2.0            # PX4's take-off is to MIS_TAKEOFF_ALT, which the drivers set to this
max_axis_speed_mps = 3.0

[flight]
on_failure = "abort"
connect_timeout_s = 30.0
preflight_timeout_s = 20.0  # the estimator's local position is ready 3-5 s after PX4 starts
takeoff_timeout_s = 45.0    # arm retries until PX4 allows it, take-off, the OFFBOARD entry
land_timeout_s = 40.0

[[links]]
id = "px4a"
uri = "mavlink+udpin://127.0.0.1:14540"

[[links]]
id = "px4b"
uri = "px4+mavsdk://udpin://127.0.0.1:14541"

[[agents]]
id = "a1"
link = "px4a"
initial_position_m = [0.0, 0.0]
frame = {{ origin_m = [0.0, 0.0, 0.0], yaw_rad = 0.0, convention = "ned" }}
vehicle = {{ system_id = 1 }}

[[agents]]
id = "a2"
link = "px4b"
initial_position_m = [{east:g}, 0.0]
frame = {{ origin_m = [{east:g}, 0.0, 0.0], yaw_rad = 0.0, convention = "ned" }}
vehicle = {{ system_id = 2 }}

[[targets]]
id = "target"
virtual = true
agents = ["a1", "a2"]
initial_estimate_m = [{half:g}, 1.0]

[targets.motion]
initial_m = [{half:g}, 2.0]
jumps_enabled = false       # drift only: the settled error is then the encirclement's, not a jump's recovery
"""


RADIUS_M = 2.0
"""controller.radius_m of the config: the circle's radius around the target [m]."""
RADIUS_ERR_BOUND_M = 1.0
"""The bound on the settled p95 of | distance to the target's truth - RADIUS_M | [m]."""


GROUND_OFFSET_MAX_M = 0.05
"""The largest NED z on the ground of instance 0's local frame (its origin that far above the ground) with which
the pymavlink driver's take-off completes (see the two-PX4 test below) [m]."""

GROUND_PROBE = r'''
import json, sys, time
from pymavlink import mavutil
# each instance's LOCAL_POSITION_NED z on the ground [m, NED] once settled (the mean of its last 1 s of 6 s read):
# > 0 where the local origin is above the ground. Exit 3 when instance 0's is over the bound (argv[1]).
ms = {i: mavutil.mavlink_connection(f"udpin:127.0.0.1:{14540 + i}") for i in (0, 1)}
zs = {i: [] for i in ms}
t0 = time.monotonic()
while time.monotonic() - t0 < 6.0:
    for i, m in ms.items():
        msg = m.recv_match(type="LOCAL_POSITION_NED", blocking=False)
        if msg is not None:
            zs[i].append((time.monotonic(), msg.z))
    time.sleep(0.002)
for m in ms.values():
    m.close()
end = time.monotonic()
last = {i: [v for t, v in s if t > end - 1.0] or [float("nan")] for i, s in zs.items()}
z = {i: round(sum(v) / len(v), 3) for i, v in last.items()}
print("GROUNDZ " + json.dumps(z), flush=True)
sys.exit(0 if z[0] <= float(sys.argv[1]) else 3)
'''


GCS_MONITOR = r'''
import json, sys, time
from pymavlink import mavutil
# PX4's own word, from its GCS link (every instance sends it to 127.0.0.1:14550): per system id, each change of
# (armed, main mode, sub mode, landed state), one JSON line each, until killed
m = mavutil.mavlink_connection("udpin:127.0.0.1:14550")
state, fixes = {}, {}
with open(sys.argv[1], "w") as fh:
    while True:
        msg = m.recv_match(type=["HEARTBEAT", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT"], blocking=True, timeout=1.0)
        if msg is None:
            continue
        sid = msg.get_srcSystem()
        if msg.get_type() == "GLOBAL_POSITION_INT":  # the first fix: where the vehicle stands [deg]
            if sid not in fixes and msg.lat != 0:
                fixes[sid] = (msg.lat * 1e-7, msg.lon * 1e-7)
                fh.write(json.dumps({"t": round(time.monotonic(), 3), "sysid": sid, "fix": fixes[sid]}) + "\n")
            continue
        s = dict(state.get(sid, {"armed": None, "main": None, "sub": None, "landed": None}))
        if msg.get_type() == "HEARTBEAT":
            if msg.get_srcComponent() != 1:
                continue
            s.update(armed=bool(msg.base_mode & 128), main=(msg.custom_mode >> 16) & 0xFF, sub=msg.custom_mode >> 24)
        else:
            s["landed"] = msg.landed_state
        if s != state.get(sid):
            state[sid] = s
            fh.write(json.dumps({"t": round(time.monotonic(), 3), "sysid": sid, **s}) + "\n")
            fh.flush()
'''
PX4_OFFBOARD = 6
"""PX4's main mode OFFBOARD (custom_mode >> 16)."""
PX4_AUTO, PX4_LAND = 4, 6
"""PX4's main mode AUTO and its sub mode LAND (custom_mode >> 24)."""


def _rows(path: Path) -> list[dict[str, str]]:
    import csv

    with path.open() as fh:
        return list(csv.DictReader(fh))


def _p95(xs: list[float]) -> float:
    xs = sorted(xs)
    return xs[int(0.95 * (len(xs) - 1))]


def encirclement(run: Path, radius_m: float, window_s: tuple[float, float]) -> dict[str, dict[str, float]]:
    """Per agent, from a run folder (``ticks.csv``, ``agents.csv``): the encirclement's figures.

    window_s: the encirclement (from both vehicles in OFFBOARD to the first landing, as PX4 reported them; host
    monotonic clock [s], that of the tables' ``t_s``); settled: its second half. ``encircle_s``: its length [s];
    ``swept_turns``: the angle the agent swept around the target's truth over it [turns]; ``radius_err_p95_m``,
    ``radius_err_max_m``: | horizontal distance to the target's truth - ``radius_m`` | over the settled half [m];
    ``as_err_p95_m``: ticks.csv's encirclement error over that half [m]; ``after_m``: the largest horizontal distance
    from the agent's position at the encirclement's end in the ticks after it (the landing) [m]."""
    import math

    trows = {}
    for r in _rows(run / "ticks.csv"):
        if r["target_x_m"] not in ("", "nan"):
            trows[int(r["tick"])] = r
    pos: dict[str, dict[int, tuple[float, float, float]]] = {}
    for r in _rows(run / "agents.csv"):
        if r["x_m"] not in ("", "nan"):
            pos.setdefault(r["agent"], {})[int(r["tick"])] = (float(r["x_m"]), float(r["y_m"]), float(r["z_m"]))
    ids = sorted(pos)
    best = sorted(k for k in trows if window_s[0] <= float(trows[k]["t_s"]) <= window_s[1]
                  and all(k in pos[a] for a in ids))
    assert len(best) > 20, f"no encirclement in {window_s} in {run}"
    dt_s = float(trows[best[-1]]["t_s"]) - float(trows[best[0]]["t_s"])
    settled = best[len(best) // 2:]
    out: dict[str, dict[str, float]] = {}
    for a in ids:
        def rel(k: int, a: str = a) -> tuple[float, float]:
            return (pos[a][k][0] - float(trows[k]["target_x_m"]), pos[a][k][1] - float(trows[k]["target_y_m"]))

        ang = [math.atan2(y, x) for x, y in map(rel, best)]
        swept = abs(sum(math.remainder(b - c, math.tau) for b, c in zip(ang[1:], ang[:-1], strict=False)))
        err = [abs(math.hypot(*rel(k)) - radius_m) for k in settled]
        end = pos[a][best[-1]]
        after = [math.hypot(p[0] - end[0], p[1] - end[1]) for k, p in pos[a].items() if k > best[-1]]
        out[a] = {"encircle_s": round(dt_s, 1), "swept_turns": round(swept / math.tau, 2),
                  "radius_err_p95_m": round(_p95(err), 3), "radius_err_max_m": round(max(err), 3),
                  "after_m": round(max(after, default=0.0), 2)}
    as_err = [float(trows[k]["as_err_m"]) for k in settled if trows[k]["as_err_m"] not in ("", "nan")]
    for f in out.values():
        f["as_err_p95_m"] = round(_p95(as_err), 3) if as_err else math.nan
    return out


def test_groundstation_fly_encircles_a_virtual_target_with_two_real_px4s(tmp_path: Path) -> None:
    """Instances 0 and 1 at once, one agent each: a1 by pymavlink, a2 by MAVSDK, through ``groundstation fly``.

    Frames: SIH starts every instance at SIH_LOC_LAT0/LON0; instance 1 starts :data:`A2_EAST_M` east of it
    (``PX4_HOME_LON``), and each local NED origin is where its instance starts, so a2's ``origin_m`` is there.
    Instance 0 is re-booted until its local origin is at most :data:`GROUND_OFFSET_MAX_M` above the ground: the
    pymavlink driver's take-off waits for the *local* altitude within 0.1 m, while PX4 climbs to MIS_TAKEOFF_ALT
    above home, and SIH's ground z differs by up to about 0.66 m from boot to boot (docs/drivers/px4.md)."""
    import json
    import math

    pytest.importorskip("mavsdk")
    pytest.importorskip("pymavlink")
    require_loopback_namespace()
    d = px4_dir(tmp_path)
    cfg = tmp_path / "px4-two-sitl.toml"
    cfg.write_text(TWO_PX4_TOML.format(east=A2_EAST_M, half=A2_EAST_M / 2))
    lon1 = LON0_DEG + math.degrees(A2_EAST_M / (6378137.0 * math.cos(math.radians(LAT0_DEG))))
    out = tmp_path / "run"
    probe = tmp_path / "ground_probe.py"
    probe.write_text(GROUND_PROBE)
    monitor = tmp_path / "gcs_monitor.py"
    monitor.write_text(GCS_MONITOR)
    # COM_OBL_RC_ACT 5 (Hold) on both: without RC the default (RTL) lands at once this close to home
    params = "PX4_PARAM_SDLOG_BACKEND=0 PX4_PARAM_COM_OBL_RC_ACT=5"
    script = (f"ip link set lo up\n"
              f"{params} PX4_HOME_LON={lon1:.7f} {d / 'run.sh'} 1 {tmp_path / 'w1'} > {tmp_path / 'px4-1.log'} 2>&1 "
              f"& p1=$!\n"
              f"for boot in 1 2 3 4; do\n"
              f"  {params} {d / 'run.sh'} 0 {tmp_path / 'w0'} > {tmp_path / 'px4-0.log'} 2>&1 & p0=$!\n"
              f"  timeout 20 {sys.executable} {probe} {GROUND_OFFSET_MAX_M} && break\n"
              f"  [ $boot = 4 ] && {{ kill -INT $p0 $p1; wait; exit 7; }}\n"
              f"  kill -INT $p0; wait $p0; rm -rf {tmp_path / 'w0'}\n"
              f"done\n"
              f"{sys.executable} {monitor} {tmp_path / 'px4-states.jsonl'} & pm=$!\n"
              f"timeout 170 {sys.executable} -m groundstation fly --config {cfg} --duration 15 --headless "
              f"--out {out} > {tmp_path / 'fly.log'} 2>&1; rc=$?\n"
              f"kill $pm; kill -INT $p0 $p1; wait $p0 $p1\n"
              f"exit $rc\n")
    res = subprocess.run(["unshare", "-n", "bash", "-c", script], capture_output=True, text=True, timeout=240,
                         cwd=ROOT)
    fly_log = tmp_path / "fly.log"
    text = re.sub(r"\x1b\[[0-9;]*m", "", (fly_log.read_text(errors="replace") if fly_log.exists() else "")
                  + res.stdout + res.stderr)
    boots = [json.loads(m) for m in re.findall(r"GROUNDZ (.*)", res.stdout)]
    print("ground z (local NED) [m] of instances 0 and 1 at each boot of instance 0:", boots)
    assert res.returncode != 7, f"instance 0's local origin over {GROUND_OFFSET_MAX_M} m above the ground: {boots}"
    lines = [json.loads(ln) for ln in (tmp_path / "px4-states.jsonl").read_text().splitlines()]
    states = [s for s in lines if "fix" not in s]
    fix = {s["sysid"]: s["fix"] for s in lines if "fix" in s}
    if len(fix) == 2:  # where instance 1 stands from instance 0, by their first GNSS fixes [m east, m north]
        r_m = 6378137.0
        east_m = math.radians(fix[2][1] - fix[1][1]) * r_m * math.cos(math.radians(fix[1][0]))
        north_m = math.radians(fix[2][0] - fix[1][0]) * r_m
        print(f"instance 1 from instance 0: {east_m:.2f} m east, {north_m:.2f} m north")
    print("PX4 states (sysid, armed, main, sub, landed):",
          [(s["sysid"], s["armed"], s["main"], s["sub"], s["landed"]) for s in states])
    assert res.returncode == 0, text[-5000:]
    assert len(fix) == 2 and abs(east_m - A2_EAST_M) < 1.0 and abs(north_m) < 1.0, fix  # the frames agree
    summary = json.loads((out / "summary.json").read_text())
    ok = {(p["agent_id"], p["phase"]) for p in summary["phases"] if p["ok"]}
    for a in ("a1", "a2"):  # each vehicle: connected, passed pre-flight, took off (the OFFBOARD entry included)
        for ph in ("connect", "preflight", "takeoff"):
            assert (a, ph) in ok, (a, ph, summary["phases"])
    assert summary["final_state"] == {"a1": "landed", "a2": "landed"}, summary["final_state"]
    for sid in (1, 2):  # PX4's own word: armed in OFFBOARD, then on the ground (landed state 1; the disarm by
        mine = [s for s in states if s["sysid"] == sid]  # landing may come after fly ends, ~2 s later)
        assert any(s["armed"] and s["main"] == PX4_OFFBOARD for s in mine), (sid, mine)
        assert mine and mine[-1]["landed"] == 1, (sid, mine)

    offboard = max(min(s["t"] for s in states if s["sysid"] == sid and s["main"] == PX4_OFFBOARD) for sid in (1, 2))
    landing = min(s["t"] for s in states if s["main"] == PX4_AUTO and s["sub"] == PX4_LAND and s["t"] > offboard)
    figures = encirclement(out, RADIUS_M, (offboard, landing))
    print("two PX4s:", figures, "wall_s", round(summary["wall_s"], 1))
    for a in ("a1", "a2"):
        f = figures[a]
        assert f["encircle_s"] > 10.0, (a, figures)  # 15 s asked: both in OFFBOARD that long
        assert f["swept_turns"] > 0.5, (a, figures)
        assert f["radius_err_p95_m"] < RADIUS_ERR_BOUND_M, (a, figures)
