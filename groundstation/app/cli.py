"""The ``groundstation`` command line.

    groundstation --sitl                 dry run: the paper's scenario in the SITL world, lockstep, live view
    groundstation --sitl --driver tello  the same, in real time, through the real Tello driver (or mavlink, px4,
                                         ardupilot) against emulated vehicles on loopback
    groundstation fly [--config FILE]    fly the config's vehicles: connect, pre-flight, take off, encircle, land
    groundstation --config FILE          the same as ``fly --config FILE``
    groundstation service --config FILE  the service alone
    groundstation sim --config FILE      the SITL world alone (connects to the service)
    groundstation config                 print the built-in default config (the paper's example) as TOML
    groundstation bench                  benchmarks (accuracy, lockstep speed, loop latency)
    groundstation router --config FILE   a Zenoh router with the config's TLS, passwords and access control
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path

from groundstation.app.emulated import DRIVERS, RANGING
from groundstation.app.shards import parse_shard, with_shards
from groundstation.config import Config, ConfigError, check, load, owned_teams, paper_scenario
from groundstation.wire.protocol import CONTROL_ACTIONS

EPILOG = """examples:
  groundstation --sitl                                  30 s of the paper's scenario with a live view
  groundstation fly                                     the same scenario flown as hardware is (SITL links, real time)
  groundstation fly --config lab.toml --duration 60     the vehicles of lab.toml (see docs/drivers.md)
  groundstation --sitl --speed max --steps 1000 --headless --out runs/long
  groundstation --sitl --seed 7 --summary-json /tmp/s.json
  groundstation --sitl --driver tello                   the real Tello driver against emulated Tellos, real time
  groundstation --sitl --driver mavlink --duration 20   the pymavlink driver against PX4-like emulated vehicles
  groundstation --sitl --driver tello --driver-agents a1   a mixed team: a1 an emulated Tello, a2 a SITL agent
  groundstation --sitl --driver tello --ranging vision   ranges from each emulated Tello's camera (docs/ranging.md)
  groundstation config > my.toml && groundstation --sitl --config my.toml
  groundstation service --config my.toml                the service alone (agents attach over Zenoh)
  groundstation sim --config my.toml                    the SITL world alone, against that service
  groundstation router --config router.toml             a Zenoh router with TLS, passwords, access control
  groundstation tello setup --ip 192.168.10.1 --ssid lab --password ...   a Tello EDU joins the lab's router
  groundstation calibrate --images calib/ --out cam.json   camera intrinsics for vision ranging (docs/ranging.md)

Zenoh: peer mode, no router; the service listens on zenoh.listen (default tcp/127.0.0.1:7447),
everything else connects there; multicast and gossip scouting are off. See docs/protocol.md.
Beyond loopback: mutual TLS or passwords, and a router with access control (docs/security.md).
"""


SPEED_MIN = 0.01
"""The slowest --speed (a factor of real time): slower than that, a run looks stopped."""
SPEED_MAX = 1000.0
"""The fastest numeric --speed (``max``: lockstep as fast as it goes)."""

# The flags that override config keys, for error messages that name both.
FLAG_KEYS: dict[str, str] = {
    "sim.steps": "--steps", "sim.seed": "--seed", "sim.range_noise_m": "--range-noise",
    "sim.dropout_probability": "--dropout", "flight.duration_s": "--duration",
}


def _speed(text: str) -> float:
    if text.lower() == "max":
        return math.inf
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--speed must be a positive number or 'max', got {text!r}") from None
    if not (SPEED_MIN <= v <= SPEED_MAX):
        raise argparse.ArgumentTypeError(
            f"--speed must be a number in [{SPEED_MIN:g}, {SPEED_MAX:g}] or 'max', got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {v}")
    return v


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 1 <= v <= 1_000_000:
        raise argparse.ArgumentTypeError(f"expected a whole number in [1, 1000000], got {v}")
    return v


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="TOML config (default: the built-in paper scenario; see `groundstation config`)")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   help="log verbosity on stderr (default: WARNING)")


def _add_run_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=_positive_int, metavar="N", help="ticks to run (default: sim.steps, 300)")
    p.add_argument("--seed", type=int, metavar="N", help="random seed of the target and sensors (default: sim.seed)")
    p.add_argument("--speed", type=_speed, metavar="X|max",
                   help="factor of real time, or 'max' for lockstep as fast as possible (default: 1)")
    p.add_argument("--mode", choices=["lockstep", "realtime"],
                   help="service mode (default: service.mode, lockstep); --speed max implies lockstep")
    p.add_argument("--estimator", choices=["paper", "window", "track"],
                   help="target estimator (default: estimator.kind): the paper's RLS TPE, the window estimator, or "
                        "the tracking estimator (a turning-drift EKF with memory, docs/architecture.md)")
    p.add_argument("--range-noise", type=float, metavar="SIGMA_M",
                   help="SITL range noise standard deviation [m] (default: sim.range_noise_m)")
    p.add_argument("--dropout", type=float, metavar="P",
                   help="SITL probability that a range reading is lost (default: sim.dropout_probability)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="groundstation",
        description="Range-only encirclement of a moving target by a drone swarm, over Eclipse Zenoh.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sitl", action="store_true",
                   help="dry run: the SITL world replaces the hardware (no vehicle is contacted)")
    _add_common(p)
    _add_run_flags(p)
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="run folder for summary.json, plots and per-tick CSV (default: runs/sitl-<time>)")
    p.add_argument("--summary-json", type=Path, metavar="PATH", help="also write summary.json here")
    p.add_argument("--headless", action="store_true",
                   help="no live view: a status line every 5 s on stderr and the summary at the end")
    p.add_argument("--no-plots", action="store_true", help="skip errors.png and trajectory.png")
    p.add_argument("--duration", type=float, metavar="S",
                   help="with --config (a flight): seconds to encircle before landing (default: flight.duration_s); "
                        "with --driver: the same (default: --steps, else sim.steps, times dt_s: the plain dry "
                        "run's 30 s)")
    p.add_argument("--driver", choices=list(DRIVERS), default="sitl",
                   help="with --sitl: what flies the agents. sitl (default): the SITL link, lockstep. tello: the "
                        "real Tello driver (djitellopy) against emulated Tellos, each on its own 127.0.0.x; "
                        "mavlink: the real pymavlink driver against PX4-like emulated vehicles on 127.0.0.1 UDP "
                        "ports; px4: the MAVSDK driver (px4+mavsdk://) against the same emulator; ardupilot: the "
                        "pymavlink driver's ArduPilot (GUIDED) path against emulated ArduCopters. A real driver "
                        "runs in real time as `groundstation fly` does (connect, pre-flight, "
                        "take off, encircle for --duration, land), in the same SITL world (its target), with the "
                        "same live view, run folder and summary.json (see docs/drivers/tello.md, "
                        "docs/drivers/px4.md, docs/drivers/ardupilot.md)")
    p.add_argument("--driver-agents", metavar="IDS",
                   help="with --driver: only these comma-separated agents go through that driver; the others stay "
                        "on the SITL link (a mixed team; default: every agent)")
    p.add_argument("--mocap", action="store_true",
                   help="with --driver tello (its default position source): a motion-capture bridge publishes each "
                        "emulated drone's true pose on <prefix>/mocap/<agent>/odom at 50 Hz and the driver flies on it "
                        "(vehicle.position_source = 'external'), as in a lab with motion capture")
    p.add_argument("--dead-reckoning", action="store_true",
                   help="with --driver tello: the driver dead-reckons from the state's whole-dm/s velocities instead "
                        "(a Tello without motion capture or mission pads; its drift is its own figure, "
                        "docs/drivers/tello.md)")
    p.add_argument("--ranging", choices=list(RANGING), default="sensor",
                   help="with --driver tello: sensor (default): an external range source publishes the true "
                        "distances; vision: each emulated Tello streams its SITL camera view as H.264, djitellopy "
                        "decodes it and the marker pipeline publishes the ranges with the frames' capture times "
                        "(the [ranging] table, default the 0.28 m cube; docs/ranging.md)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    f = sub.add_parser("fly", help="fly the config's vehicles (default: SITL links, real time)",
                       description="Fly the vehicles the config's [[links]] and [[agents]] name: connect, pre-flight, "
                                   "take off, encircle, land. Without --config: the paper's scenario on SITL links in "
                                   "real time, through the same code as hardware. Ctrl-C or SIGTERM lands every "
                                   "vehicle and writes the run folder.",
                       epilog="examples:\n  groundstation fly --headless --duration 20\n"
                              "  groundstation fly --config lab.toml --out runs/lab1\n"
                              "  groundstation fly --operator --config lab.toml   (t: take off, s: start; or "
                              "groundstation control takeoff|start --config lab.toml)\n",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_common(f)
    f.add_argument("--duration", type=float, metavar="S",
                   help="seconds to encircle before landing, 0 until Ctrl-C (default: flight.duration_s, 30)")
    f.add_argument("--out", type=Path, metavar="DIR",
                   help="run folder for summary.json, plots and per-tick CSV (default: runs/fly-<time>)")
    f.add_argument("--summary-json", type=Path, metavar="PATH", help="also write summary.json here")
    f.add_argument("--headless", action="store_true",
                   help="no live view: a status line every 5 s on stderr and the summary at the end")
    f.add_argument("--no-plots", action="store_true", help="skip errors.png and trajectory.png")
    f.add_argument("--seed", type=int, metavar="N", help="random seed of the SITL target and sensors")
    f.add_argument("--operator", action="store_true",
                   help="operator-driven phases (also flight.operator): after pre-flight wait for take-off (key t, "
                        "or `groundstation control takeoff`), hover until start (key s, or `groundstation control "
                        "start`), then encircle for the duration")
    s = sub.add_parser("service", help="run the TPE/DASC service alone", description="Run the service alone.")
    _add_common(s)
    s.add_argument("--mode", choices=["lockstep", "realtime"], help="service mode (default: service.mode)")
    s.add_argument("--shard", type=parse_shard, metavar="I/N",
                   help="be shard I (0-based) of N service processes: own every N-th team of [[targets]] from "
                        "position I, ignore the others' (service.shard, service.shards; docs/scaling.md)")
    w = sub.add_parser("sim", help="run the SITL world alone (connects to the service)",
                       description="Run the SITL world and its loopback drivers alone.")
    _add_common(w)
    _add_run_flags(w)
    w.add_argument("--shards", type=_count, metavar="N",
                   help="the teams are answered by N service shards: wait for every team's tick_done, take "
                        "commands from up to N service sessions (default: service.shards)")
    c = sub.add_parser("config", help="print the default config as TOML", description="Print a config as TOML.")
    _add_common(c)
    b = sub.add_parser("bench", help="run the benchmarks and print their tables",
                       description="Benchmarks: accuracy over seeds, lockstep speed, real-time loop latency.")
    b.add_argument("which", nargs="*", metavar="WHICH",
                   help="any of: all (default: accuracy, speed, latency), accuracy, speed, latency, "
                        "estimators (paper TPE vs window estimator, ~10 min), wire (per-message encode/decode), "
                        "scale (real time at 10 Hz, 2 to 1000 agents, the world in its own process)")
    b.add_argument("--seeds", type=_count, default=None,
                   help="seeds (default: 50 for accuracy, 100 for estimators)")
    b.add_argument("--ticks", type=_count, default=1000,
                   help="ticks per run of the estimators benchmark (default 1000)")
    b.add_argument("--controller", choices=["paper", "predictive", "both"], default="paper",
                   help="estimators benchmark only: the paper's eq. (10) DASC (default: the whole table), the "
                        "predictive DASC with the window estimator, or both side by side")
    b.add_argument("--quick", action="store_true", help="fewer seeds and shorter runs (smoke test)")
    b.add_argument("--profile", action="store_true",
                   help="speed: one more run per size with the stage counters on, and the table of where a tick's "
                        "time goes (publish, decode, ingest, estimate, control, command, apply, rest)")
    b.add_argument("--batch", action="store_true",
                   help="speed, latency: with zenoh.batch = true (a telemetry and a command batch per host per tick)")
    b.add_argument("--teams", type=lambda v: tuple(int(x) for x in v.split(",")), default=None, dest="speed_teams",
                   metavar="N,N,...", help="speed: team counts, comma-separated (default 1,4,32: 2, 8 and 64 agents)")
    b.add_argument("--agents", type=lambda v: tuple(int(x) for x in v.split(",")), default=None, dest="scale_agents",
                   metavar="N,N,...", help="scale: agent counts, comma-separated, in two-agent teams (default "
                                           "2,64,256,1000)")
    b.add_argument("--rate", type=float, default=None, dest="scale_rate", metavar="HZ",
                   help="scale: the tick and service rate [Hz] (default 10)")
    b.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    o = sub.add_parser("control", help="an operator's request on the bus: hold, resume, land, emergency_stop, "
                                       "takeoff, start",
                       description="Send an operator's request on the config's bus and print the answers. Driver "
                                   "hosts answer: hold: hover, fly no command, do not land, until resume. resume: "
                                   "end a hold; after a loss of the service, fly the next service's commands (the "
                                   "only way motion resumes after a loss). land: land now. emergency_stop: cut the "
                                   "motors. An operator-driven `groundstation fly --operator` answers: takeoff: take "
                                   "off and hover; start: encircle. The service answers resume and start when "
                                   "service.on_agent_lost = 'hold'. Signed with zenoh.bus_key_file when the config "
                                   "names one.",
                       epilog="examples:\n  groundstation control hold --config lab.toml\n"
                              "  groundstation control resume --agents a1,a2 --config lab.toml\n"
                              "  groundstation control takeoff --config lab.toml\n",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    o.add_argument("action", choices=list(CONTROL_ACTIONS))
    _add_common(o)
    o.add_argument("--agents", metavar="IDS", help="comma-separated agent ids (default: every vehicle)")
    o.add_argument("--reason", default="", help="a note carried in the request and the hosts' events")
    o.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="wait this long for answers (default 5; takeoff: flight.takeoff_timeout_s + 5)")
    r = sub.add_parser("router", help="run a Zenoh router with the config's TLS, passwords and access control",
                       description="Run a Zenoh router (zenoh-python, mode router) on zenoh.listen with the config's "
                                   "zenoh.tls, zenoh.users_file and the access control of zenoh.access_control; "
                                   "scouting off. The service, drivers and observers connect to it in client mode. "
                                   "Ctrl-C stops it (docs/security.md).",
                       epilog="example:\n  groundstation router --config router.toml\n",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_common(r)
    k = sub.add_parser("keygen", help="write a new bus key file (for a service and drivers in separate processes)",
                       description="Write a new random bus key (32 bytes, hex, mode 0600) to FILE; refuses to "
                                   "overwrite. Point zenoh.bus_key_file at it in the service's and the drivers' "
                                   "configs: commands are then signed, and a driver host flies only signed ones "
                                   "(docs/security.md).",
                       epilog="example:\n  groundstation keygen ~/.config/groundstation/lab.key\n",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    k.add_argument("file", type=Path, metavar="FILE", help="where to write the key (must not exist)")
    k.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    from groundstation.app import calibrate, tello_setup

    for tool in (tello_setup.add_parser(sub), calibrate.add_parser(sub)):
        if not any(a.dest == "log_level" for a in tool._actions):
            tool.set_defaults(log_level="WARNING")
    return p


def _load(args: argparse.Namespace) -> Config:
    from groundstation.drivers.registry import check_links

    cfg = load(args.config) if args.config else paper_scenario()
    try:
        check_links(cfg)  # each link's scheme and typed options, each agent's vehicle options
    except ConfigError as exc:
        raise ConfigError(f"config error in {str(args.config)!r}: {exc}" if args.config else str(exc)) from None
    sim = cfg.sim
    if getattr(args, "steps", None) is not None:
        sim = dataclasses.replace(sim, steps=args.steps)
    if getattr(args, "seed", None) is not None:
        sim = dataclasses.replace(sim, seed=args.seed)
    if getattr(args, "range_noise", None) is not None:
        if not (args.range_noise >= 0 and math.isfinite(args.range_noise)):
            raise ConfigError(f"--range-noise must be a number of metres >= 0, got {args.range_noise}")
        sim = dataclasses.replace(sim, range_noise_m=args.range_noise)
    if getattr(args, "dropout", None) is not None:
        if not 0 <= args.dropout <= 1:
            raise ConfigError(f"--dropout must be a probability in [0, 1], got {args.dropout}")
        sim = dataclasses.replace(sim, dropout_probability=args.dropout)
    if getattr(args, "estimator", None):
        cfg = cfg.replace(estimator=dataclasses.replace(cfg.estimator, kind=args.estimator))
    cfg = cfg.replace(sim=sim)
    mode = getattr(args, "mode", None)
    if getattr(args, "speed", None) == math.inf:
        if mode == "realtime":
            raise ConfigError("--speed max runs in lockstep; use a number with --mode realtime")
        mode = "lockstep"
    if mode:
        cfg = cfg.replace(service=dataclasses.replace(cfg.service, mode=mode))
    if getattr(args, "duration", None) is not None:
        cfg = cfg.replace(flight=dataclasses.replace(cfg.flight, duration_s=args.duration))
    try:
        return check(cfg)  # the overridden keys get the config's own ranges
    except ConfigError as exc:
        msg = str(exc)
        key = msg.split(":", 1)[0]
        flag = FLAG_KEYS.get(key)
        if flag is not None and getattr(args, flag[2:].replace("-", "_"), None) is not None:
            raise ConfigError(f"{flag} {getattr(args, flag[2:].replace('-', '_'))}: {msg}") from None
        raise ConfigError(f"config error in {str(args.config)!r}: {msg}" if args.config else msg) from None


class Interrupts:
    """Ctrl-C and SIGTERM, counted together (docs/safety.md, "Exit paths").

    The first raises ``KeyboardInterrupt`` in the main thread: every command then lands its vehicles
    (or, for the service, commands hold and land) and writes what it writes. The second starts an
    emergency exit from a watcher thread, wherever the main thread is (even stuck in a call that
    never returns): :func:`groundstation.app.launcher.emergency_exit` cuts the motors of every
    vehicle the process drives, writes ``summary.json`` and exits with status 128 + the signal's
    number within :data:`EMERGENCY_BUDGET_S`. Later ones are ignored: a third is never needed.

    The watcher reads the signal numbers from :func:`signal.set_wakeup_fd`, which the interpreter
    writes from its C-level handler as each signal arrives, so it counts every one even when the
    main thread cannot run Python code.
    """

    EMERGENCY_BUDGET_S = 2.5

    def __init__(self) -> None:
        self.calls = 0
        self.seen = 0
        self._old: dict[int, object] = {}
        self._old_fd = -1
        self._pair: tuple[socket.socket, socket.socket] | None = None
        self._tty: list[object] | None = None

    def install(self) -> None:
        r, w = socket.socketpair()
        w.setblocking(False)
        self._pair = (r, w)
        self._old_fd = signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
        for sig in (signal.SIGINT, signal.SIGTERM):
            old = signal.getsignal(sig)
            if sig == signal.SIGINT and old is signal.SIG_IGN:
                continue  # started with Ctrl-C ignored (a background job): keep it so
            self._old[sig] = old
            signal.signal(sig, self._handler)
        try:  # the terminal's modes now (the live view's keys change them), to put back on an emergency exit
            import termios

            self._tty = termios.tcgetattr(sys.stdin.fileno()) if sys.stdin.isatty() else None
        except (ImportError, OSError, ValueError):
            self._tty = None
        threading.Thread(target=self._watch, args=(r,), name="signal-watch", daemon=True).start()

    def restore_terminal(self) -> None:
        """Put the terminal back as it was (echo, line mode, the cursor shown): os._exit runs no clean-up."""
        if self._tty is not None:
            try:
                import termios

                termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._tty)
            except (ImportError, OSError, ValueError):
                pass
        try:
            if sys.stdout.isatty():
                sys.stdout.write("\x1b[?25h\n")  # the live view hides the cursor
                sys.stdout.flush()
        except (OSError, ValueError):
            pass

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)  # type: ignore[arg-type]
        self._old = {}
        signal.set_wakeup_fd(self._old_fd)
        if self._pair is not None:
            for sk in self._pair:
                sk.close()
            self._pair = None

    def _handler(self, signum: int, frame: object) -> None:
        self.calls += 1
        if self.calls == 1:
            raise KeyboardInterrupt

    def _watch(self, r: socket.socket) -> None:
        while True:
            try:
                data = r.recv(64)
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum not in (signal.SIGINT, signal.SIGTERM):
                    continue
                self.seen += 1
                name = "Ctrl-C" if signum == signal.SIGINT else "SIGTERM"
                if self.seen == 1:
                    print(f"groundstation: {name}: stopping (vehicles hold, then land); Ctrl-C again for an "
                          "emergency stop (motors cut)", file=sys.stderr, flush=True)
                elif self.seen == 2:
                    code = 128 + signum
                    launcher = sys.modules.get("groundstation.app.launcher")
                    if launcher is None:  # nothing was started
                        self.restore_terminal()
                        os._exit(code)
                    launcher.emergency_exit(f"second {name}", code, self.EMERGENCY_BUDGET_S, self.restore_terminal)


def main(argv: list[str] | None = None) -> int:
    """The command line. Ctrl-C and SIGTERM: see :class:`Interrupts`."""
    interrupts = Interrupts() if threading.current_thread() is threading.main_thread() else None
    if interrupts is not None:
        interrupts.install()
    emergency = False
    try:
        return _main(argv)
    except KeyboardInterrupt:  # one that got past a command's own handling (its clean-up, say)
        print("groundstation: interrupted", file=sys.stderr, flush=True)
        return 130
    finally:
        launcher = sys.modules.get("groundstation.app.launcher")
        if launcher is not None:
            emergency = launcher.EMERGENCY.is_set()
            if not emergency:
                launcher.close_all("interrupted")  # an open Zenoh session would keep the process from exiting
        if emergency:  # the watcher ends the process (status 128 + signal) once the summary is written
            time.sleep(Interrupts.EMERGENCY_BUDGET_S + 0.5)
            os._exit(130)
        if interrupts is not None:
            interrupts.restore()


def _main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if args.command == "tello":
            from groundstation.app import tello_setup

            return tello_setup.main(args)
        if args.command == "calibrate":
            from groundstation.app import calibrate

            return calibrate.main(args)
        if args.command == "keygen":
            from groundstation.wire.auth import write_key_file

            try:
                write_key_file(args.file)
            except FileExistsError:
                print(f"groundstation keygen: {args.file} exists; not overwriting it", file=sys.stderr)
                return 2
            except OSError as exc:
                print(f"groundstation keygen: {args.file}: {exc.strerror or exc}", file=sys.stderr)
                return 2
            print(f"wrote a new bus key to {args.file} (mode 600); set zenoh.bus_key_file = \"{args.file}\" in the "
                  "service's and the drivers' configs")
            return 0
        if args.command == "bench":
            from groundstation.app.bench import main as bench_main

            bad = [w for w in args.which
                   if w not in ("all", "accuracy", "speed", "latency", "estimators", "wire", "scale")]
            if bad:
                parser.error(f"bench: unknown benchmark {bad[0]!r} "
                             "(choose from all, accuracy, speed, latency, estimators, wire, scale)")
            if "estimators" in args.which:
                from groundstation.app.bench_estimators import main as est_main

                seeds = args.seeds or (10 if args.quick else 100)
                code = est_main(seeds, 300 if args.quick else args.ticks, args.controller)
                args.which = [w for w in args.which if w != "estimators"]
                if not args.which:
                    return code
            if args.seeds is None:
                args.seeds = 50
            return bench_main(args)
        cfg = _load(args)
        if args.command in ("service", "fly") or (args.command is None and args.sitl):
            from groundstation.app.warmup import warm_kernels

            warm_kernels(estimator=cfg.estimator.kind in ("window", "track"))  # (those run the window's)
        if args.command == "control":
            from groundstation.app.control import default_timeout_s, send_control

            agents = [a.strip() for a in args.agents.split(",") if a.strip()] if args.agents else None
            timeout_s = args.timeout if args.timeout is not None else default_timeout_s(cfg, args.action)
            code, _ = send_control(cfg, args.action, agents, args.reason, timeout_s)
            return code
        if args.command == "router":
            from groundstation.app.router import run_router

            return run_router(cfg)
        if args.command == "config":
            from groundstation.app.config_toml import dump

            sys.stdout.write(dump(cfg, str(args.config) if args.config else None))
            return 0
        if args.command == "service":
            return _run_service(with_shards(cfg, shard=args.shard))
        if args.command == "sim":
            return _run_sim(with_shards(cfg, shards=args.shards), args)
        if args.command is None and (args.driver != "sitl" or args.driver_agents or args.mocap or args.dead_reckoning
                                     or args.ranging != "sensor") and not args.sitl:
            parser.error("--driver, --driver-agents and --mocap go with --sitl, as do --dead-reckoning and --ranging "
                         "(a dry run: "
                         "groundstation --sitl --driver tello)")
        if args.command == "fly" or (not args.sitl and args.config is not None):
            return _run_fly(cfg, args)
        if not args.sitl:
            parser.print_help()
            return 0
        return _run_dry(cfg, args)
    except ConfigError as exc:
        print(f"groundstation: {exc}", file=sys.stderr)
        return 2


def _run_dry(cfg: Config, args: argparse.Namespace) -> int:
    from rich.console import Console

    from groundstation.app.liveview import print_summary
    from groundstation.app.run import RunOptions, default_run_dir, resolve_dry_run_endpoint, run_sitl

    if not cfg.agents_on("sitl"):
        print("groundstation: --sitl runs the config's sitl:// agents, and this config has none "
              "(fly real vehicles with `groundstation fly --config FILE`)", file=sys.stderr)
        return 2
    cfg = resolve_dry_run_endpoint(cfg)
    if args.driver != "sitl" or args.driver_agents or args.mocap or args.dead_reckoning or args.ranging != "sensor":
        return _run_driver_dry(cfg, args)
    out = args.out or default_run_dir()
    opts = RunOptions(steps=cfg.sim.steps, speed=args.speed or 1.0, out_dir=out, summary_json=args.summary_json,
                      headless=args.headless or not sys.stdout.isatty(), plots=not args.no_plots)
    console = Console(stderr=False)
    if not args.headless:
        console.print(f"[bold]groundstation[/] dry run: {len(cfg.agents)} agents, {len(cfg.targets)} target(s), "
                      f"{cfg.sim.steps} ticks of {cfg.dt_s} s, seed {cfg.sim.seed}, {cfg.service.mode}, "
                      f"Zenoh {cfg.zenoh.mode} on {', '.join(cfg.zenoh.listen)}")
    summary = run_sitl(cfg, opts, console)
    if not summary:
        return 1
    print_summary(summary, console)
    console.print(f"run folder: {out}")
    return 0


def _run_driver_dry(cfg: Config, args: argparse.Namespace) -> int:
    """``--sitl --driver tello|mavlink|px4|ardupilot``: the scenario flown through a real driver against emulated
    vehicles (:mod:`groundstation.app.emulated`), in real time, as ``groundstation fly`` flies (phases, landing)."""
    from rich.console import Console

    from groundstation.app.emulated import prepare
    from groundstation.app.fly import FlyOptions, run_fly
    from groundstation.app.liveview import print_summary

    if args.driver == "sitl":
        raise ConfigError("--driver-agents, --mocap and --ranging need a real driver: "
                          "--driver tello, mavlink, px4 or ardupilot")
    if args.mode == "lockstep" or (args.speed is not None and args.speed != 1.0):
        raise ConfigError(f"--driver {args.driver} runs in real time at speed 1 (the emulated vehicles fly on the wall "
                          "clock): drop --mode lockstep and --speed")
    agents = [a.strip() for a in args.driver_agents.split(",") if a.strip()] if args.driver_agents else None
    if args.duration is not None:
        duration = args.duration
    elif args.steps is not None:
        duration = args.steps * cfg.dt_s
    else:
        duration = cfg.sim.steps * cfg.dt_s
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError(f"--duration must be a number of seconds > 0 with --driver, got {duration}")
    if args.dead_reckoning and (args.mocap or args.driver != "tello"):
        raise ConfigError("--dead-reckoning: only for --driver tello, and not with --mocap (one position source)")
    mocap = args.mocap or (args.driver == "tello" and not args.dead_reckoning)  # a dry run's world knows the poses
    cfg, emulation = prepare(cfg, args.driver, agents, mocap=mocap, ranging=args.ranging)
    out = args.out or Path("runs") / time.strftime(f"sitl-{args.driver}-%Y%m%d-%H%M%S")
    console = Console(stderr=False)
    # (headless too: it says what answers on loopback)
    via = ", ".join(f"{a} {emulation.ips.get(a) or 'system ' + str(emulation.system_ids.get(a))}"
                    for a in emulation.starts)
    console.print(f"[bold]groundstation[/] dry run through the {args.driver} driver: {via} emulated on loopback; "
                  f"{len(cfg.agents)} agents, {duration:g} s, seed {cfg.sim.seed}, realtime, "
                  f"Zenoh {cfg.zenoh.mode} on {', '.join(cfg.zenoh.listen)}")
    opts = FlyOptions(duration_s=duration, out_dir=out, summary_json=args.summary_json,
                      headless=args.headless or not sys.stdout.isatty(), plots=not args.no_plots)
    summary, code = run_fly(cfg, opts, console, emulation=emulation)
    if summary:
        print_summary(summary, console)
        console.print(f"run folder: {out}")
    return code


def _run_fly(cfg: Config, args: argparse.Namespace) -> int:
    from rich.console import Console

    from groundstation.app.fly import FlyOptions, duration_or_default, run_fly
    from groundstation.app.liveview import print_summary
    from groundstation.app.run import resolve_dry_run_endpoint

    try:
        duration = duration_or_default(cfg, getattr(args, "duration", None))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if cfg.agents_on("sitl"):
        cfg = resolve_dry_run_endpoint(cfg)
    out = args.out or Path("runs") / time.strftime("fly-%Y%m%d-%H%M%S")
    console = Console(stderr=False)
    opts = FlyOptions(duration_s=duration, out_dir=out, summary_json=args.summary_json,
                      headless=args.headless or not sys.stdout.isatty(), plots=not args.no_plots,
                      operator=bool(getattr(args, "operator", False)))
    summary, code = run_fly(cfg, opts, console)
    if summary:
        print_summary(summary, console)
        console.print(f"run folder: {out}")
    return code


def format_event(msg: dict) -> str:
    """One terminal line for an ``event`` message: wall-clock time, source, level (unless info), text."""
    level = "" if msg.get("level") == "info" else f"{str(msg.get('level', '')).upper()} "
    return f"{time.strftime('%H:%M:%S')} {msg.get('source', '?')}: {level}{msg.get('text', '')}"


def _run_service(cfg: Config) -> int:
    """``groundstation service``: the service alone, every event on ``<prefix>/event`` printed on stderr."""
    from groundstation.app.launcher import Stack

    stack = Stack(cfg, record=False, role="service")

    def on_emergency() -> None:  # a second Ctrl-C: no vehicle of ours to stop; make sure hold and land went out
        if stack.service is not None:
            stack.service.shutdown("service stopped by the user (emergency exit)")
            print(f"service: emergency exit after {stack.service.ticks_done} steps", file=sys.stderr, flush=True)

    stack.on_emergency.append(on_emergency)
    try:
        stack.open()
        assert stack.svc_bus is not None
        # every event on the bus (the service's own, published on this session, and anyone else's)
        stack.svc_bus.subscribe(stack.svc_bus.keys.event(),
                                lambda kind, ids, msg: print(format_event(msg), file=sys.stderr, flush=True))
        hint = "" if cfg.service.mode == "realtime" else (
            "; lockstep: agents are answered on the SITL clock (`groundstation sim`), outside agents need"
            " --mode realtime")
        owned = set(owned_teams(cfg))
        mine = [t for t in cfg.targets if t.id in owned]
        shard = (f" (shard {cfg.service.shard}/{cfg.service.shards}: {len(mine)} of {len(cfg.targets)} teams)"
                 if cfg.service.shards > 1 else "")
        print(f"service: {cfg.service.mode} on {', '.join(cfg.zenoh.listen)}{shard}, "
              f"{sum(len(t.agents) for t in mine)} configured agent(s), targets "
              f"{', '.join(t.id + (' (virtual)' if t.virtual else '') for t in mine)}{hint} "
              "(Ctrl-C to stop: agents hold, then land)", file=sys.stderr, flush=True)
        th = stack.start_service()
        while th.is_alive():  # not th.join(): a Ctrl-C inside Thread.join() can leave the thread marked stopped
            time.sleep(0.2)   # (CPython < 3.13), and the clean-up's join would then not wait for it
    except KeyboardInterrupt:
        pass
    finally:
        stack.close("service stopped by the user")
        if stack.service is not None:
            svc = stack.service
            joined = sorted(a for a, tr in svc.agents.items() if tr.ever_seen)
            print(f"service: stopped after {svc.ticks_done} steps; agents heard from: "
                  f"{', '.join(joined) if joined else 'none'}", file=sys.stderr, flush=True)
    return 0


def _run_sim(cfg: Config, args: argparse.Namespace) -> int:
    from groundstation.app.launcher import Stack, peer_settings

    speed = args.speed or 1.0
    print(f"sim: waiting for the service on {', '.join(peer_settings(cfg.zenoh).connect)}", file=sys.stderr)
    stack = Stack(cfg, speed=speed, record=False, role="drivers")
    t0 = time.monotonic()
    interrupted = False
    states: dict[str, str] = {}

    def on_emergency() -> None:  # a second Ctrl-C: the motors are cut; say where everything is
        now = stack.runner.host.final_states() if stack.runner is not None else {}
        if states and any(st == "unknown" for st in now.values()):
            now = states  # the orderly end had closed the links: what they reported before
        print(sim_summary_line(stack, time.monotonic() - t0, now, True) + " (emergency stop)", file=sys.stderr,
              flush=True)

    stack.on_emergency.append(on_emergency)
    try:
        stack.open(takeoff=True, wait_service_s=30.0)
        print(f"sim: {len(cfg.agents)} agent(s), {len(cfg.targets)} target(s), {cfg.sim.steps} ticks of "
              f"{cfg.dt_s} s, seed {cfg.sim.seed}, {cfg.service.mode}", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        done = threading.Event()  # (the world lands its vehicles when its loop ends)
        stack.start_world(cfg.sim.steps, speed, on_done=done.set)
        while not done.wait(0.2):  # not Thread.join(): see _run_service
            pass
    except RuntimeError as exc:
        print(f"sim: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        interrupted = True
    finally:
        wall = time.monotonic() - t0
        if stack.runner is not None:
            stack.stop_world()
            states = stack.runner.host.final_states()  # before close() closes the links
        stack.close("simulation stopped")
    print(sim_summary_line(stack, wall, states, interrupted), file=sys.stderr, flush=True)
    return 0


def sim_summary_line(stack: object, wall_s: float, states: dict[str, str], interrupted: bool = False) -> str:
    """The line ``groundstation sim`` ends with: ticks run, wall time, lockstep timeouts, vehicles' final states."""
    runner = getattr(stack, "runner", None)
    if runner is None:
        return "sim: no world ran"
    ticks = runner.ticks_run
    dt = runner.cfg.dt_s
    vehicles = ", ".join(f"{a} {st}" for a, st in sorted(states.items())) or "unknown"
    rtf = f", {ticks * dt / wall_s:.2f}x real time" if wall_s > 0 else ""
    return (f"sim: {'interrupted after' if interrupted else 'done:'} {ticks} ticks ({ticks * dt:.1f} s simulated) "
            f"in {wall_s:.1f} s{rtf}; lockstep timeouts {runner.timeouts}; vehicles: {vehicles}")
