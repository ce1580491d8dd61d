"""A firmware-faithful Tello emulator on loopback: the real SDK over UDP, backed by SITL-world vehicles.

Each emulated drone answers from its own loopback address (``127.0.0.2``, ``127.0.0.3``, ...: on Linux
every 127.0.0.0/8 address works without set-up), on its command port (8889 like a real Tello, or
another for tests), so several coexist in one process and a client tells them apart by source IP
exactly as djitellopy does. Once a client has sent ``command``, the drone sends SDK 2.0 state strings
(:func:`groundstation.wire.tello.format_state`, mission-pad placeholders ``mid:-1``) at about 10 Hz
from that address to the client's state port (8890 by default).

Firmware behaviour emulated (issue 7, part 4):

* nothing is answered before ``command`` (and no state is sent); ``command`` -> ``ok``;
* replies in the firmware's own formats: ``height?`` -> ``15dm``, ``tof?`` -> ``875mm``,
  ``temp?`` -> ``85~88C``, ``time?`` -> ``11s``, ``battery?`` -> ``87``; ``unknown command: <cmd>``;
* ``rc a b c d`` is never answered; it stays in force until the next one;
* ``takeoff`` climbs to :attr:`TelloEmulatorOptions.takeoff_height_m` in ``takeoff_s`` (about 4 s on a
  real Tello) and answers ``ok`` once the climb is done; ``land`` answers ``ok`` once on the ground;
* a move (``forward 50``, ``cw 90``, ``up 20``, ...) on the ground -> ``error Motor stop``; in the air
  it is flown at ``move_speed_mps`` and answered ``ok`` when done;
* the 15 s auto-land: airborne with no command received for ``auto_land_s`` -> it lands by itself;
* ``emergency`` cuts the motors at once (the vehicle drops to the ground), with no reply;
* ``ap <ssid> <password>`` -> ``OK,drone will reboot in 3s``, then a reboot (deaf for ``reboot_s``, out of SDK
  mode after); ``port <state> <video>`` -> ``ok`` on SDK 30 (state and video go to those ports from then on),
  ``unknown command: port ...`` on SDK 20; ``mon``/``moff`` switch mission-pad detection (``mission_pads``);
* on demand (:meth:`EmulatedTello.set_faults`): packet loss in both directions, a reply delay, and a
  drone that stops answering (no replies, no state; it keeps flying its last ``rc`` until auto-land).

Physics: each drone is a :class:`groundstation.sitl.world.SimVehicle` flown by body-frame set-points
(``command_body``), with a first-order response lag (``response_lag_s``) and a speed limit
(``max_speed_mps``); rc units are turned into m/s and rad/s with the emulator's ``RcScale``. The
emulator integrates its vehicles in real time (wall clock, ``physics_hz``); it never steps targets.
The drone's yaw reference (``yaw:0``) is its heading when the emulator started (power-on); its
reported velocities are in that start-up frame; ``h`` is its height above its start point.

Use it only on loopback: :class:`TelloEmulator` refuses a non-loopback address.
"""

from __future__ import annotations

import fractions
import heapq
import ipaddress
import itertools
import logging
import math
import random
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from groundstation.core.frames import body_to_world
from groundstation.sitl.world import SimVehicle
from groundstation.wire.tello import (
    READ_COMMANDS,
    MissionPad,
    PadPose,
    RcScale,
    TelloProtocolError,
    body_from_rc,
    command_name,
    format_state,
    parse_rc,
    world_to_pad_fix,
)

log = logging.getLogger("groundstation.sitl.tello_emulator")

VIDEO_SIZE: tuple[int, int] = (720, 960)
"""A Tello's video frame: (height, width) [pixels]."""
VIDEO_FPS_CHOICES: tuple[int, ...] = (5, 15, 30)
VIDEO_DATAGRAM_BYTES = 1460
"""A Tello cuts its H.264 stream into UDP datagrams of this size (the last of a frame shorter)."""
FrameSource = Callable[[float], "np.ndarray | None"]
"""``(now_s) -> BGR uint8 image of VIDEO_SIZE + (3,)``, or None for no frame now; ``now_s`` is the emulator's
clock (``time.monotonic()``). Called on the drone's video thread, never on its command thread."""

MOVE_AXES: dict[str, tuple[float, float, float]] = {
    "forward": (1.0, 0.0, 0.0), "back": (-1.0, 0.0, 0.0), "left": (0.0, 1.0, 0.0), "right": (0.0, -1.0, 0.0),
    "up": (0.0, 0.0, 1.0), "down": (0.0, 0.0, -1.0),
}
"""Move commands -> unit (forward, left, up) directions; the argument is a distance [cm]."""

AIR_ONLY = frozenset({*MOVE_AXES, "cw", "ccw", "flip", "go", "curve", "jump", "stop"})
"""Commands that need the motors running: ``error Motor stop`` on the ground."""


@dataclass(frozen=True)
class TelloEmulatorOptions:
    """How the emulated drones behave (all drones of one emulator).

    command_port: the drone's SDK port on its own address [UDP port] (8889 on a real Tello).
    state_port: the client's port state strings go to (8890 on a real Tello).
    state_hz: state strings per second [Hz]. physics_hz: integration rate [Hz].
    takeoff_s: how long ``takeoff`` climbs before its ``ok`` [s]. takeoff_height_m: where it climbs to [m].
    auto_land_s: airborne with no command for this long -> it lands by itself [s] (15 on a real Tello).
    response_lag_s: first-order time constant of the velocity response [s].
    max_speed_mps: the airframe's speed limit per axis [m/s]. rc_scale: m/s and rad/s per rc unit.
    move_speed_mps: speed of ``forward 50``-style moves [m/s]. battery_pct: at power-on [%].
    battery_drain_pct_s: while flying [%/s]. sdk: ``sdk?`` reply (``20`` or ``30``; ``port`` needs ``30``).
    """

    command_port: int = 8889
    state_port: int = 8890
    state_hz: float = 10.0
    physics_hz: float = 100.0
    takeoff_s: float = 4.0
    takeoff_height_m: float = 0.8
    auto_land_s: float = 15.0
    response_lag_s: float = 0.15
    max_speed_mps: float = 1.0
    rc_scale: RcScale = field(default_factory=RcScale)
    move_speed_mps: float = 0.5
    battery_pct: float = 87.0
    battery_drain_pct_s: float = 0.12
    sdk: str = "20"
    video_port: int = 11111
    """Where a drone's video goes on its client's address until ``port`` changes it (11111 on a real Tello)."""
    reboot_s: float = 3.0
    """How long ``ap`` makes a drone reboot (deaf, no state) [s]."""
    video_fps: int = 30
    """Video frames per second after ``streamon`` (a Tello's choices: 5, 15, 30; ``setfps`` changes it)."""
    video_bitrate_bps: int = 2_000_000
    """The H.264 encoder's target bit rate [bit/s]."""

    def __post_init__(self) -> None:
        if self.video_fps not in VIDEO_FPS_CHOICES:
            raise ValueError(f"video_fps must be one of {VIDEO_FPS_CHOICES} (a Tello's), got {self.video_fps!r}")
    range_targets: tuple[tuple[str, float, float], ...] = ()
    """Not a Tello's: (target id, world x, world y [m]) of fixed targets whose horizontal distance each drone
    reports in its state string as ``rng_<id>:<cm>`` (standing for a range sensor riding on the drone)."""
    mission_pads: tuple[PadPose, ...] = ()
    """Mission pads lying in the world (Tello EDU): after ``mon``, a drone whose downward camera sees one (within
    ``pad_detect_radius_m`` horizontally, ``pad_detect_heights_m`` above it) reports ``mid x y z mpry``
    relative to it (:func:`groundstation.wire.tello.world_to_pad_fix`); else the ``mid:-1`` placeholders."""
    pad_detect_radius_m: float = 0.4
    pad_detect_heights_m: tuple[float, float] = (0.3, 1.2)


@dataclass
class Faults:
    """Faults injected on demand. loss: probability a datagram (either way) is dropped.
    delay_s: added before every reply and state string [s]. silent: answers nothing, sends no state.
    grounded_takeoff: see below."""

    loss: float = 0.0
    delay_s: float = 0.0
    silent: bool = False
    grounded_takeoff: bool = False
    """``takeoff`` is answered ``ok`` but the drone stays on the ground (a motor that would not spin up)."""


class EmulatedTello:
    """One emulated drone: its address, its socket, its firmware state and its SimVehicle.

    All firmware state is changed under the emulator's lock.
    """

    def __init__(self, emu: TelloEmulator, name: str, ip: str, vehicle: SimVehicle) -> None:
        self.emu = emu
        self.name = name
        self.ip = ip
        self.vehicle = vehicle
        self.faults = Faults()
        self.sdk_mode = False
        self.client: tuple[str, int] | None = None
        self.last_rx_s = time.monotonic()
        self.motor_time_s = 0.0
        self.battery_pct = emu.options.battery_pct
        self.yaw0_rad = vehicle.yaw_rad
        self.ground_z_m = float(vehicle.position_m[2])
        self.pending: list[tuple[Callable[[], bool], bytes]] = []
        """Replies waiting for a condition (take-off done, landed, move done)."""
        self.move_until_s: float | None = None
        self.auto_landed = False
        self.sdk = emu.options.sdk
        """What ``sdk?`` answers (``20``, ``30``); ``port`` needs 30."""
        self.state_port = emu.options.state_port
        """Where state strings go on the client's address (``port`` changes it)."""
        self.video_port = emu.options.video_port
        """Where video datagrams go on the client's address (``port`` changes it)."""
        self.station: tuple[str, str] | None = None
        """The (ssid, password) of the last ``ap``: station mode."""
        self.rebooting_until_s: float | None = None
        self.frame_source: FrameSource | None = None
        """Video frames for ``streamon`` (see :data:`FrameSource`), or None: no video."""
        self.video_fps = emu.options.video_fps
        """Frames per second of the stream (``setfps low|middle|high``: 5, 15, 30)."""
        self._video: VideoStream | None = None
        self.video_frames_sent = 0
        """Frames encoded and sent (tests, benchmarks)."""
        self.wifi_snr = 90.0
        """What ``wifi?`` answers (the SNR; tests change it)."""
        self.mission_pads_on = False
        """``mon`` received (``moff`` clears it): pad detection is on."""
        self.received: list[str] = []
        """Every command received (after loss), newest last (tests read it)."""
        self.received_t: list[float] = []
        """When each of :attr:`received` arrived [s, time.monotonic()] (benchmarks)."""
        self.state_sent_t: list[float] = []
        """When each state string was handed to the socket [s, time.monotonic()] (benchmarks)."""
        self.rng = random.Random(sum(ip.encode()))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((ip, emu.options.command_port))
        self.sock.settimeout(0.05)

    @property
    def address(self) -> tuple[str, int]:
        return self.ip, self.emu.options.command_port

    def set_faults(self, loss: float | None = None, delay_s: float | None = None, silent: bool | None = None,
                   grounded_takeoff: bool | None = None) -> None:
        """Inject faults: loss probability [0..1], reply delay [s], silent (answers nothing), grounded_takeoff
        (``takeoff`` answered ``ok``, no climb)."""
        with self.emu.lock:
            if grounded_takeoff is not None:
                self.faults.grounded_takeoff = grounded_takeoff
            if loss is not None:
                self.faults.loss = loss
            if delay_s is not None:
                self.faults.delay_s = delay_s
            if silent is not None:
                self.faults.silent = silent

    @property
    def flying(self) -> bool:
        return self.vehicle.flying

    def height_m(self) -> float:
        return float(self.vehicle.position_m[2]) - self.ground_z_m

    def yaw_tello_rad(self) -> float:
        """The yaw it reports [rad, counter-clockwise, from its power-on heading] (wire: clockwise degrees)."""
        return math.remainder(self.vehicle.yaw_rad - self.yaw0_rad, math.tau)

    # ----------------------------------------------------------------- firmware
    def _reply(self, text: str) -> None:
        if self.client is not None:
            self.emu.send(self, text.encode("ascii"), self.client)

    def handle(self, data: bytes, addr: tuple[str, int], now_s: float) -> None:
        """One datagram from a client (the emulator's lock is held)."""
        if self.faults.silent or (self.faults.loss > 0 and self.rng.random() < self.faults.loss):
            return
        if self.rebooting_until_s is not None:
            if now_s < self.rebooting_until_s:
                return  # rebooting: deaf
            self._rebooted()
        try:
            text = data.decode("ascii").strip()
        except UnicodeDecodeError:
            return  # a real Tello ignores garbage
        if not text:
            return
        name = command_name(text)
        if not self.sdk_mode and name != "command":
            return
        self.received.append(text)
        self.received_t.append(now_s)
        self.client = addr
        self.last_rx_s = now_s
        v = self.vehicle
        if name == "command":
            self.sdk_mode = True
            self._reply("ok")
        elif name == "rc":
            try:
                rc = parse_rc(text)
            except TelloProtocolError:
                return  # malformed rc: ignored, like the firmware
            if v.flying and not v.landing and not v.taking_off and self.move_until_s is None:
                f, left, up, rate = body_from_rc(rc, self.emu.options.rc_scale)
                v.command_body(f, left, up, rate)
        elif name == "takeoff":
            if v.flying and not v.landing:
                self._reply("error")  # already flying
                return
            if self.battery_pct < 10:
                self._reply("error No valid imu")  # the firmware refuses on a flat battery with an error
                return
            if self.faults.grounded_takeoff:
                self._reply("ok")
                return
            self._start_takeoff()
            self.pending.append((lambda: not self.vehicle.taking_off and self.vehicle.flying, b"ok"))
        elif name == "land":
            if not v.flying:
                self._reply("error Motor stop")
                return
            self._land()
            self.pending.append((lambda: not self.vehicle.flying, b"ok"))
        elif name == "emergency":
            v.flying = v.landing = v.armed = False
            v.climb_to_m = None
            v.position_m[2] = self.ground_z_m
            v.velocity_mps = np.zeros(3)
            self.pending.clear()
            self.move_until_s = None  # no reply: the motors are off
        elif name in AIR_ONLY:
            if not v.flying or v.landing:
                self._reply("error Motor stop")
                return
            self._move(name, text)
        elif name in ("mon", "moff"):
            self.mission_pads_on = name == "mon"
            self._reply("ok")
        elif name == "ap":
            self._ap(text, now_s)
        elif name == "port":
            self._port(text)
        elif name in ("streamon", "streamoff"):
            self._reply("ok")
            if name == "streamon":
                self._start_video()
            else:
                self._stop_video()
        elif name == "setfps":
            fps = {"low": 5, "middle": 15, "high": 30}.get(text.split()[1] if len(text.split()) == 2 else "")
            if fps is None:
                self._reply("error")
            else:
                self.video_fps = fps
                self._reply("ok")
        elif name in ("keepalive", "speed", "mdirection",
                      "setbitrate", "setresolution", "downvision", "wifi", "motoron", "motoroff"):
            self._reply("ok")
        elif name in READ_COMMANDS:
            self._reply(self._read(name))
        else:
            self._reply(f"unknown command: {text}")

    def _ap(self, text: str, now_s: float) -> None:
        """``ap <ssid> <password>``: ``OK,drone will reboot in 3s``, then it reboots (silent for ``reboot_s``, out
        of SDK mode after) into station mode. The emulator keeps its address: it stands for the one the router
        gives. On the ground only (a flying Tello answers ``error``)."""
        args = text.split()[1:]
        if len(args) != 2:
            self._reply("error")
            return
        if self.vehicle.flying:
            self._reply("error")
            return
        self._reply("OK,drone will reboot in 3s")
        self.station = (args[0], args[1])
        self.rebooting_until_s = now_s + self.emu.options.reboot_s

    def _port(self, text: str) -> None:
        """``port <state> <video>`` (SDK 3.0): ``ok``, and state and video go to those ports from now on; an older
        firmware does not know it."""
        if int(self.sdk) < 30:
            self._reply(f"unknown command: {text}")
            return
        try:
            sp, vp = (int(a) for a in text.split()[1:])
        except ValueError:
            self._reply("error")
            return
        if not (1025 <= sp <= 65535 and 1025 <= vp <= 65535):
            self._reply("error")
            return
        self.state_port, self.video_port = sp, vp
        self._reply("ok")

    # ----------------------------------------------------------------- video
    def _start_video(self) -> None:
        """``streamon``: start the video thread (if this drone has a frame source and no stream runs)."""
        if self.frame_source is None or self.client is None:
            return
        if self._video is not None and self._video.is_alive():
            return
        self._video = VideoStream(self)
        self._video.start()

    def _stop_video(self) -> None:
        if self._video is not None:
            self._video.stop()
            self._video = None

    def video_destination(self) -> tuple[str, int] | None:
        """Where video goes now: the video port on the address the commands came from (None: no client)."""
        with self.emu.lock:
            return None if self.client is None else (self.client[0], self.video_port)

    def _rebooted(self) -> None:
        self._stop_video()
        self.rebooting_until_s = None
        self.sdk_mode = False
        self.client = None
        self.mission_pads_on = False

    def _start_takeoff(self) -> None:
        o, v = self.emu.options, self.vehicle
        v.armed = v.flying = True
        v.landing = False
        v.command_body(0.0, 0.0, 0.0, 0.0)
        target = self.ground_z_m + o.takeoff_height_m
        v.climb_to_m, v.climb_mps = target, max(target - float(v.position_m[2]), 0.05) / max(o.takeoff_s, 1e-3)
        self.auto_landed = False

    def _land(self) -> None:
        v = self.vehicle
        v.landing = True
        v.climb_to_m = None
        self.move_until_s = None
        v.command_body(0.0, 0.0, 0.0, 0.0)

    def _move(self, name: str, text: str) -> None:
        o, v = self.emu.options, self.vehicle
        args = text.split()[1:]
        if name == "stop":
            v.command_body(0.0, 0.0, 0.0, 0.0)
            self._reply("ok")
            return
        try:
            x = float(args[0])
        except (IndexError, ValueError):
            self._reply("error")
            return
        if name in MOVE_AXES and 20 <= x <= 500:
            d = MOVE_AXES[name]
            sp = o.move_speed_mps
            v.command_body(d[0] * sp, d[1] * sp, d[2] * sp, 0.0)
            dur = x / 100.0 / sp
        elif name in ("cw", "ccw") and 1 <= x <= 360:
            rate = math.radians(90.0) * (-1.0 if name == "cw" else 1.0)
            v.command_body(0.0, 0.0, 0.0, rate)
            dur = math.radians(x) / abs(rate)
        elif name in MOVE_AXES or name in ("cw", "ccw"):
            self._reply("error")
            return
        else:
            self._reply(f"error {name} not emulated")
            return
        self.move_until_s = time.monotonic() + dur
        self.pending.append((lambda: self.move_until_s is None, b"ok"))

    def _read(self, name: str) -> str:
        v = self.vehicle
        if name == "battery?":
            return str(round(self.battery_pct))
        if name == "height?":
            return f"{max(0, round(self.height_m() * 10.0))}dm"
        if name == "tof?":
            return f"{round((self.height_m() + 0.1) * 1000.0)}mm"
        if name == "temp?":
            return "85~88C"
        if name == "time?":
            return f"{round(self.motor_time_s)}s"
        if name == "speed?":
            return f"{self.emu.options.move_speed_mps * 100.0:.1f}"
        if name == "wifi?":
            return str(round(self.wifi_snr))
        if name == "sdk?":
            return self.sdk
        if name == "sn?":
            return f"0TQZEMU{self.ip.rsplit('.', 1)[1]:0>6}"
        if name == "baro?":
            return f"{float(v.position_m[2]):.6f}"
        if name == "attitude?":
            return f"pitch:0;roll:0;yaw:{round(-math.degrees(self.yaw_tello_rad()))};"
        if name == "acceleration?":
            return "agx:0.00;agy:0.00;agz:-1000.00;"
        return "ok"

    def state_datagram(self) -> bytes:
        """The SDK 2.0 state string of this instant."""
        v = self.vehicle
        vw = v.velocity_mps
        # velocities in the start-up frame (x forward at power-on, y left, z up), as the wire module speaks
        c, s = math.cos(self.yaw0_rad), math.sin(self.yaw0_rad)
        vf, vl = c * float(vw[0]) + s * float(vw[1]), -s * float(vw[0]) + c * float(vw[1])
        h = self.height_m()
        return format_state(yaw_rad=self.yaw_tello_rad(), velocity_mps=(vf, vl, float(vw[2])),
                            height_m=h if v.flying else 0.0, tof_m=h + 0.1, baro_m=float(v.position_m[2]),
                            battery_pct=self.battery_pct, temp_low_c=85.0, temp_high_c=88.0,
                            motor_time_s=self.motor_time_s, mission_pad=self.pad_seen(),
                            extra=self._range_fields())

    def pad_seen(self) -> MissionPad | None:
        """The fix on the nearest configured pad the downward camera sees now (after ``mon``), or None."""
        o = self.emu.options
        if not self.mission_pads_on or not o.mission_pads:
            return None
        p = self.vehicle.position_m
        pos = (float(p[0]), float(p[1]), float(p[2]))
        lo, hi = o.pad_detect_heights_m
        best: tuple[float, PadPose] | None = None
        for pad in o.mission_pads:
            d = math.hypot(pos[0] - pad.position_m[0], pos[1] - pad.position_m[1])
            if d <= o.pad_detect_radius_m and lo <= pos[2] - pad.position_m[2] <= hi and (best is None or d < best[0]):
                best = (d, pad)
        return None if best is None else world_to_pad_fix(best[1], pos, float(self.vehicle.yaw_rad))

    def _range_fields(self) -> dict[str, str]:
        p = self.vehicle.position_m
        return {f"rng_{tid}": f"{math.hypot(float(p[0]) - x, float(p[1]) - y) * 100.0:.1f}"
                for tid, x, y in self.emu.options.range_targets}

    def step(self, now_s: float, dt_s: float) -> None:
        """Firmware timers and physics for ``dt_s`` [s] (the emulator's lock is held)."""
        o, v = self.emu.options, self.vehicle
        if self.move_until_s is not None and now_s >= self.move_until_s:
            self.move_until_s = None
            v.command_body(0.0, 0.0, 0.0, 0.0)
        if v.flying and not v.landing and now_s - self.last_rx_s >= o.auto_land_s:
            log.info("%s: no command for %.1f s: auto-land", self.name, now_s - self.last_rx_s)
            self.auto_landed = True
            self._land()
        v.integrate(dt_s)
        if v.flying:
            self.motor_time_s += dt_s
            self.battery_pct = max(0.0, self.battery_pct - o.battery_drain_pct_s * dt_s)
        if not v.flying:
            v.position_m[2] = max(float(v.position_m[2]), self.ground_z_m)
        done = [p for p in self.pending if p[0]()]
        for p in done:
            self.pending.remove(p)
            self._reply(p[1].decode())

    def close(self) -> None:
        self._stop_video()
        try:
            self.sock.close()
        except OSError:
            pass


class VideoStream(threading.Thread):
    """One drone's video after ``streamon``: frames from its :data:`FrameSource` at its ``video_fps``, encoded with
    PyAV (libx264, ultrafast, zero latency, a key frame every second, SPS/PPS in band: a decoder may join at any
    key frame), cut into :data:`VIDEO_DATAGRAM_BYTES` datagrams and sent from the drone's address to its
    :meth:`EmulatedTello.video_destination`. Its own thread: encoding never runs on the command thread."""

    def __init__(self, drone: EmulatedTello) -> None:
        super().__init__(name=f"tello-emu-video-{drone.name}", daemon=True)
        self.drone = drone
        self._stop_ev = threading.Event()
        self.error: str | None = None

    def stop(self) -> None:
        self._stop_ev.set()

    def run(self) -> None:
        import av  # the tello extra's; only a stream needs it

        d = self.drone
        src = d.frame_source
        if src is None:
            return
        h, w = VIDEO_SIZE
        fps = d.video_fps
        enc = av.CodecContext.create("libx264", "w")
        enc.width, enc.height, enc.pix_fmt = w, h, "yuv420p"
        enc.framerate = fps
        enc.time_base = fractions.Fraction(1, fps)
        enc.bit_rate = d.emu.options.video_bitrate_bps
        enc.gop_size = fps
        enc.options = {"preset": "ultrafast", "tune": "zerolatency"}
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((d.ip, 0))
        n = 0
        next_t = time.monotonic()
        try:
            while not self._stop_ev.is_set():
                next_t += 1.0 / fps
                now = time.monotonic()
                img = src(now)
                dest = d.video_destination()
                if img is not None and dest is not None:
                    if img.shape != (h, w, 3) or img.dtype != np.uint8:
                        self.error = f"frame source gave {img.dtype} {img.shape}, not uint8 {(h, w, 3)}"
                        log.error("%s: video stopped: %s", d.name, self.error)
                        return
                    frame = av.VideoFrame.from_ndarray(img, format="bgr24").reformat(format="yuv420p")
                    frame.pts = n
                    n += 1
                    for pkt in enc.encode(frame):
                        data = bytes(pkt)
                        for i in range(0, len(data), VIDEO_DATAGRAM_BYTES):
                            try:
                                sock.sendto(data[i:i + VIDEO_DATAGRAM_BYTES], dest)
                            except OSError as exc:
                                log.debug("%s: video datagram not sent: %s", d.name, exc)
                    d.video_frames_sent += 1
                if self._stop_ev.wait(max(0.0, next_t - time.monotonic())):
                    break
                if time.monotonic() - next_t > 1.0:
                    next_t = time.monotonic()  # far behind (a loaded machine): skip, do not burst
        finally:
            sock.close()


def _loopback(ip: str) -> str:
    try:
        ok = ipaddress.ip_address(ip).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"the Tello emulator serves loopback addresses only, got {ip!r}")
    return ip


class TelloEmulator:
    """Several emulated Tellos, each on its own loopback address, in real time.

    ``drones`` maps a name to ``(ip, vehicle)``: the loopback address it answers from and the SITL
    vehicle that flies it (world frame, z up; it must start on the ground). Use :meth:`start` /
    :meth:`close` (or ``with``). The emulator's threads: one receiver per drone, one physics and
    state thread.
    """

    def __init__(self, drones: dict[str, tuple[str, SimVehicle]],
                 options: TelloEmulatorOptions | None = None,
                 frame_sources: dict[str, FrameSource] | None = None) -> None:
        self.options = options or TelloEmulatorOptions()
        self._frame_sources = dict(frame_sources or {})
        unknown = set(self._frame_sources) - set(drones)
        if unknown:
            raise ValueError(f"frame_sources for drones that do not exist: {sorted(unknown)}")
        self.lock = threading.RLock()
        self._drones_spec = {name: (_loopback(ip), veh) for name, (ip, veh) in drones.items()}
        self.drones: dict[str, EmulatedTello] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._outbox: list[tuple[float, int, EmulatedTello, bytes, tuple[str, int]]] = []
        self._seq = itertools.count()

    def __enter__(self) -> TelloEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Bind every drone's socket and start the threads. Raises OSError if an address is taken."""
        for name, (ip, veh) in self._drones_spec.items():
            veh.max_axis_speed_mps = self.options.max_speed_mps
            veh.response_lag_s = self.options.response_lag_s
            self.drones[name] = EmulatedTello(self, name, ip, veh)
            self.drones[name].frame_source = self._frame_sources.get(name)
        for d in self.drones.values():
            th = threading.Thread(target=self._receive, args=(d,), name=f"tello-emu-rx-{d.name}", daemon=True)
            th.start()
            self._threads.append(th)
        th = threading.Thread(target=self._run, name="tello-emu-physics", daemon=True)
        th.start()
        self._threads.append(th)

    def close(self) -> None:
        """Stop the threads and close the sockets. Idempotent."""
        self._stop.set()
        for th in self._threads:
            th.join(1.0)
        self._threads.clear()
        for d in self.drones.values():
            d.close()

    def send(self, d: EmulatedTello, data: bytes, addr: tuple[str, int]) -> None:
        """Queue a datagram from drone ``d`` (its loss and delay apply; the lock is held)."""
        if d.faults.silent or (d.faults.loss > 0 and d.rng.random() < d.faults.loss):
            return
        heapq.heappush(self._outbox, (time.monotonic() + d.faults.delay_s, next(self._seq), d, data, addr))

    def _flush(self, now_s: float) -> None:
        while self._outbox and self._outbox[0][0] <= now_s:
            _, _, d, data, addr = heapq.heappop(self._outbox)
            try:
                d.sock.sendto(data, addr)
            except OSError:
                pass

    def _receive(self, d: EmulatedTello) -> None:
        while not self._stop.is_set():
            try:
                data, addr = d.sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            t_rx = time.monotonic()
            with self.lock:
                d.handle(data, addr, t_rx)
                self._flush(time.monotonic())

    def _run(self) -> None:
        o = self.options
        dt = 1.0 / o.physics_hz
        state_every = 1.0 / o.state_hz
        last = time.monotonic()
        next_state = last
        while not self._stop.is_set():
            time.sleep(max(0.0, dt - (time.monotonic() - last)))
            now = time.monotonic()
            step, last = now - last, now
            with self.lock:
                for d in self.drones.values():
                    d.step(now, min(step, 0.1))
                if now >= next_state:
                    next_state = max(next_state + state_every, now - state_every)
                    for d in self.drones.values():
                        if d.rebooting_until_s is not None and now >= d.rebooting_until_s:
                            d._rebooted()
                        if d.sdk_mode and d.client is not None and d.rebooting_until_s is None:
                            self.send(d, d.state_datagram(), (d.client[0], d.state_port))
                            d.state_sent_t.append(time.monotonic())
                self._flush(now)

    # ----------------------------------------------------------------- test helpers
    def truth(self, name: str) -> tuple[float, float, float, float]:
        """Where drone ``name`` really is: (x, y, z) [m, world] and yaw [rad, world, counter-clockwise]."""
        with self.lock:
            v = self.drones[name].vehicle
            return float(v.position_m[0]), float(v.position_m[1]), float(v.position_m[2]), float(v.yaw_rad)


def body_velocity_world(d: EmulatedTello) -> tuple[float, float]:
    """The horizontal world velocity its current body set-point flies [m/s] (tests)."""
    v = d.vehicle
    if v.body_mps is None:
        return 0.0, 0.0
    return body_to_world(float(v.body_mps[0]), float(v.body_mps[1]), v.yaw_rad)


def free_udp_port(ip: str = "127.0.0.1") -> int:
    """A UDP port free on ``ip`` right now (tests pick the emulator's and the client's ports with it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((_loopback(ip), 0))
        return int(s.getsockname()[1])
