#!/usr/bin/env python3
"""An external agent for the groundstation bus contract v1, with plain ``zenoh`` + ``json`` + ``math``.

It imports nothing of the groundstation project. It simulates its own
point-mass vehicle (velocity control, instant response), measures its range to
a simulated *static* target whose position it is told (a demo), publishes
``odom``, ``range`` and ``status``, holds the liveliness token
``<prefix>/alive/agent/<id>`` and obeys ``cmd``. With ``--virtual`` it measures
nothing: the target is a virtual one the service runs (``[[targets]] virtual = true``),
it joins that target's team through ``status.target``, and the service computes
its ranges from its odometry (it listens to them on ``<prefix>/agent/<id>/vrange/<target>``
and to the target's true position on ``<prefix>/target/<target>/truth``, for its report).
The commands it obeys:

- ``velocity``: fly it while it is fresh, i.e. for ``ttl_s`` seconds after *this
  process received it* (its own clock, no clock sync needed);
- ``hold``, an expired command, no command yet, or the service's liveliness token
  gone: zero velocity;
- ``land``, or no fresh command for ``--land-after`` seconds: descend and stay landed.

Run it next to a real-time service whose target agrees with its own static one (at the
origin), for example::

    groundstation --sitl --config docs/examples/realtime-static.toml
    python docs/examples/plain_agent.py --connect tcp/127.0.0.1:7447 --id ext1 --seconds 20

(not next to ``groundstation --sitl --mode realtime``: there the world's target escapes while
this demo's stays put, so its ranges disagree with the other agents'; and not next to a lockstep
service, which flies only agents that carry the SITL tick: this one would get only ``hold``)

or, two of them around the service's virtual escaping target::

    groundstation service --config docs/examples/virtual-target.toml
    python docs/examples/plain_agent.py --virtual --id ext1 --start 0 1.2 --rate 10 --seconds 30
    python docs/examples/plain_agent.py --virtual --id ext2 --start 0 2.4 --rate 10 --seconds 30

It prints one JSON line with what it did when it ends (after ``--seconds``, or Ctrl-C).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time

import zenoh

MAX_PAYLOAD_BYTES = 16 * 1024
MODES = ("velocity", "hold", "land")
LANDING_SPEED_MPS = 0.5


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="A plain-zenoh external agent (bus contract v1).")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint of the service (repeatable; default tcp/127.0.0.1:7447)")
    p.add_argument("--id", default="ext1", help="agent id, [A-Za-z0-9_-]{1,64} (default ext1)")
    p.add_argument("--prefix", default="gs", help="key prefix (zenoh.prefix, default gs)")
    p.add_argument("--target", default="target", help="id of the target it ranges to (default target)")
    p.add_argument("--target-pos", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"),
                   help="position of the simulated static target [m, world] (default 0 0)")
    p.add_argument("--start", type=float, nargs=2, default=(3.0, 0.0), metavar=("X", "Y"),
                   help="start position [m, world] (default 3 0)")
    p.add_argument("--altitude", type=float, default=1.0, help="start altitude [m] (default 1)")
    p.add_argument("--rate", type=float, default=20.0, help="telemetry and physics rate [Hz] (default 20)")
    p.add_argument("--max-speed", type=float, default=5.0, help="own per-axis speed clamp [m/s] (default 5)")
    p.add_argument("--land-after", type=float, default=3.0,
                   help="land after this long without a fresh command [s] (default 3)")
    p.add_argument("--seconds", type=float, default=10.0, help="how long to run [s] (default 10)")
    p.add_argument("--virtual", action="store_true",
                   help="the target is the service's virtual target: publish no range (the service computes "
                        "it from our odometry); --target-pos is then unused")
    return p.parse_args(argv)


def zenoh_config(endpoints: list[str]) -> zenoh.Config:
    """Peer mode, explicit endpoints, no multicast or gossip scouting, no listening socket."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    conf.insert_json5("listen/endpoints", json.dumps([]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def _reject_constant(token: str) -> float:
    raise ValueError(f"JSON constant {token} is not allowed")


def parse_cmd(payload: bytes) -> dict:
    """Decode and check a ``cmd`` payload (the v1 schema); raises ValueError."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ValueError("payload too large")
    msg = json.loads(payload.decode("utf-8"), parse_constant=_reject_constant)
    if not isinstance(msg, dict) or msg.get("v") != 1 or isinstance(msg.get("v"), bool):
        raise ValueError("not a v1 object")
    if msg.get("mode") not in MODES:
        raise ValueError(f"bad mode {msg.get('mode')!r}")
    for name, lo, hi in (("vx", -1e3, 1e3), ("vy", -1e3, 1e3), ("vz", -1e3, 1e3), ("ttl_s", 1e-3, 10.0)):
        v = msg.get(name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
            raise ValueError(f"bad {name} {v!r}")
    yaw = msg.get("yaw", "missing")
    if yaw is not None and (isinstance(yaw, bool) or not isinstance(yaw, (int, float)) or not math.isfinite(yaw)):
        raise ValueError(f"bad yaw {yaw!r}")
    return msg


class Agent:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.lock = threading.Lock()
        self.x, self.y, self.z = args.start[0], args.start[1], args.altitude
        self.vx = self.vy = self.vz = 0.0
        self.yaw = 0.0
        self.cmd: dict | None = None
        self.cmd_rx_s = -math.inf  # receipt time of self.cmd on our clock
        self.fresh_until_s = time.monotonic()  # the land-after timer starts now
        self.service_present = True
        self.landed = False
        self.flying = True
        self.received = {m: 0 for m in MODES}
        self.rejected = 0
        self.seq: dict[str, int] = {}
        self.vranges = 0  # --virtual: ranges the service computed for us, and the last one
        self.vrange: dict | None = None
        self.truth: dict | None = None  # --virtual: the virtual target's last true position

    # ---------------------------------------------------------------- bus callbacks (Zenoh's threads)
    def on_cmd(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            msg = parse_cmd(sample.payload.to_bytes())
        except (ValueError, UnicodeDecodeError):
            with self.lock:
                self.rejected += 1
            return
        with self.lock:
            self.received[msg["mode"]] += 1
            self.cmd, self.cmd_rx_s = msg, now
            self.fresh_until_s = max(self.fresh_until_s, now + msg["ttl_s"])
            if msg["mode"] == "land":
                self.landed = True

    def on_vrange(self, sample: zenoh.Sample) -> None:
        """Our range to the virtual target, as the service computed it (``virtual`` is true)."""
        try:
            msg = json.loads(sample.payload.to_bytes().decode("utf-8"), parse_constant=_reject_constant)
            if not (isinstance(msg, dict) and msg.get("v") == 1 and msg.get("virtual") is True):
                raise ValueError("not a v1 virtual range")
        except (ValueError, UnicodeDecodeError):
            return
        with self.lock:
            self.vranges += 1
            self.vrange = msg

    def on_truth(self, sample: zenoh.Sample) -> None:
        """The virtual target's true position (to report how close we flew; not used to fly)."""
        try:
            msg = json.loads(sample.payload.to_bytes().decode("utf-8"), parse_constant=_reject_constant)
            if not (isinstance(msg, dict) and msg.get("v") == 1):
                raise ValueError("not v1")
        except (ValueError, UnicodeDecodeError):
            return
        with self.lock:
            self.truth = msg

    def on_service_presence(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            self.service_present = alive
            if not alive:  # the current command is void: hold now
                now = time.monotonic()
                self.cmd = None
                self.fresh_until_s = min(self.fresh_until_s, now)
        print(f"{self.args.id}: service {'present' if alive else 'gone: holding'}", file=sys.stderr)

    # ---------------------------------------------------------------- the vehicle
    def decide(self, now: float) -> tuple[str, float, float, float]:
        """What to fly now: (action, vx, vy, vz) [m/s, world]."""
        with self.lock:
            if not self.landed and now - self.fresh_until_s >= self.args.land_after:
                self.landed = True  # no fresh command for --land-after seconds
            if self.landed:
                return "land", 0.0, 0.0, -LANDING_SPEED_MPS
            cmd = self.cmd
            fresh = cmd is not None and self.service_present and now < self.cmd_rx_s + cmd["ttl_s"]
            if fresh and cmd["mode"] == "velocity":
                lim = self.args.max_speed
                if cmd["yaw"] is not None:
                    self.yaw = float(cmd["yaw"])
                return ("velocity", *(max(-lim, min(lim, float(cmd[a]))) for a in ("vx", "vy", "vz")))
            return "hold", 0.0, 0.0, 0.0  # a hold command, expired, none yet, or the service gone

    def integrate(self, action: str, v: tuple[float, float, float], dt: float) -> None:
        if not self.flying:
            self.vx = self.vy = self.vz = 0.0
            return
        self.vx, self.vy, self.vz = v
        self.x += self.vx * dt
        self.y += self.vy * dt
        self.z += self.vz * dt
        if action == "land" and self.z <= 0.0:
            self.z, self.vx, self.vy, self.vz, self.flying = 0.0, 0.0, 0.0, 0.0, False

    def next_seq(self, key: str) -> int:
        n = self.seq.get(key, 0)
        self.seq[key] = n + 1
        return n


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    endpoints = args.connect or ["tcp/127.0.0.1:7447"]
    pre, aid = args.prefix, args.id
    agent = Agent(args)
    session = zenoh.open(zenoh_config(endpoints))
    entities: list = []
    try:
        entities.append(session.liveliness().declare_token(f"{pre}/alive/agent/{aid}"))
        entities.append(session.declare_subscriber(f"{pre}/agent/{aid}/cmd", agent.on_cmd))
        entities.append(session.liveliness().declare_subscriber(f"{pre}/alive/service", agent.on_service_presence,
                                                                history=True))
        kinds = [("odom", f"{pre}/agent/{aid}/odom"), ("status", f"{pre}/agent/{aid}/status")]
        if args.virtual:  # no range sensor: the service computes our range to its virtual target
            entities.append(session.declare_subscriber(f"{pre}/agent/{aid}/vrange/{args.target}", agent.on_vrange))
            entities.append(session.declare_subscriber(f"{pre}/target/{args.target}/truth", agent.on_truth))
        else:
            kinds.append(("range", f"{pre}/agent/{aid}/range/{args.target}"))
        pubs = {kind: session.declare_publisher(key) for kind, key in kinds}
        entities.extend(pubs.values())

        def put(kind: str, msg: dict) -> None:
            pubs[kind].put(json.dumps({"v": 1, "seq": agent.next_seq(kind), **msg}, allow_nan=False).encode())

        t0 = time.monotonic()
        period = 1.0 / args.rate
        next_t, last_status, last_action = t0, -math.inf, None
        try:
            while (now := time.monotonic()) - t0 < args.seconds:
                action, *v = agent.decide(now)
                if action != last_action:
                    print(f"{aid}: {action}", file=sys.stderr)
                    last_action = action
                agent.integrate(action, tuple(v), period)
                t = now - t0  # timestamps: seconds on this process's clock
                put("odom", {"t": t, "x": agent.x, "y": agent.y, "z": agent.z, "yaw": agent.yaw,
                             "vx": agent.vx, "vy": agent.vy, "vz": agent.vz, "frame": "world"})
                if not args.virtual:
                    d = math.hypot(agent.x - args.target_pos[0], agent.y - args.target_pos[1])
                    put("range", {"t": t, "range_m": d, "sigma_m": 0.0})
                if now - last_status >= 0.5:
                    last_status = now
                    put("status", {"t": t, "armed": agent.flying, "flying": agent.flying, "battery_pct": None,
                                   "mode": action, "link_ok": True, "holding": action != "velocity",
                                   "target": args.target})
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
        except KeyboardInterrupt:
            pass
    finally:
        for ent in entities:
            try:
                ent.undeclare()
            except Exception as exc:  # noqa: BLE001 - best effort on the way out
                print(f"{aid}: undeclare: {exc}", file=sys.stderr)
        session.close()
    with agent.lock:
        tx, ty = args.target_pos
        if args.virtual and agent.truth is not None:
            tx, ty = agent.truth["x"], agent.truth["y"]
        report = {"agent": aid, "commands": agent.received, "rejected": agent.rejected, "landed": agent.landed,
                  "final_m": [round(agent.x, 3), round(agent.y, 3), round(agent.z, 3)],
                  "range_m": round(math.hypot(agent.x - tx, agent.y - ty), 3)}
        if args.virtual:
            report.update(vranges=agent.vranges, last_vrange=agent.vrange,
                          target_m=None if agent.truth is None else [round(tx, 3), round(ty, 3)])
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
