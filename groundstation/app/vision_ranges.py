"""Camera ranges for emulated Tellos (``groundstation --sitl --driver tello --ranging vision``, issue 13 part 6).

A :class:`VisionRangeSource` per Tello agent stands where :class:`groundstation.app.emulated.TelloRangeSource`
stands with ``--ranging sensor``: beside the driver, on the bus, publishing
``<prefix>/agent/<id>/range/<target>`` (the same key and ``range`` message), but from the drone's own video:

1. :meth:`VisionRangeSource.start_stream` sends the drone, from a UDP socket of its own on 127.0.0.1, ``command``,
   ``port <state> <video>`` (SDK 3.0: its video to a port of its own, so that several drones stream at once;
   the state port stays the driver's), ``setfps`` (the ``[ranging]`` table's ``video_fps``) and ``streamon``.
   The Tello driver (``drivers/tello.py``) never asks for video; every one of these is answered at once, and
   it is done before the driver's link opens (so no reply of the driver's can go astray: a Tello answers the
   address the last command came from).
2. :meth:`VisionRangeSource.open_video` opens djitellopy's own decoder (``BackgroundFrameRead``, PyAV) on
   ``udp://@127.0.0.1:<video port>``; its ``av.open`` probes the stream for a second or more, so it runs on a
   thread of its own (:meth:`start`).
3. A :class:`~groundstation.vision.sources.TelloVideoSource` turns its RGB frames into BGR and stamps each one
   on the host clock (the clock the driver stamps odometry on) less ``video_latency_s``; a
   :func:`~groundstation.vision.worker.start_ranging` worker (its own thread, the newest frame only) ranges
   it with a :class:`~groundstation.vision.ranging.MarkerRanger` and the jump gate, and each range to the
   agent's team target is published with ``t`` = the frame's capture time and the pipeline's ``sigma_m``.
   No marker seen: nothing is published.

Loopback only: the video address is 127.0.0.1, the drone's address must be a loopback one.
"""

from __future__ import annotations

import collections
import ipaddress
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from groundstation.vision.ranging import MarkerRanger, TargetRange
from groundstation.vision.settings import RangingSettings, load_intrinsics

log = logging.getLogger("groundstation.app.vision_ranges")

SETFPS = {5: "low", 15: "middle", 30: "high"}
"""The Tello SDK's ``setfps`` argument for each frame rate [frames/s]."""
LOG_RANGES = 30 * 3600
"""Published ranges remembered per source (an hour at 30 fps), for scoring them."""
VIDEO_IP = "127.0.0.1"
"""Where the video is received (loopback)."""


class VisionRangeError(RuntimeError):
    """A drone that refused or did not answer a video command; the message names the drone and the command."""


@dataclass
class VisionStats:
    """What one source did: ranges published, frames ranged and dropped, why the video did not open (if so)."""

    published: int = 0
    frames: int = 0
    dropped: int = 0
    error: str | None = None


@dataclass
class VisionRangeSource:
    """One Tello agent's camera ranges on the bus (see the module docstring).

    bus: the drivers' bus (``publish(kind, key, msg)``, ``keys.range``). agent_id / target_id: the agent and its
    team's target (only ranges to it are published). drone: the drone's ``(ip, command port)``. state_port: the
    driver's state port (``port`` keeps the state there). video_port: this drone's video port on 127.0.0.1.
    settings: the validated ``[ranging]`` table. clock: the host clock [s] (the stamps' clock).
    """

    bus: Any
    agent_id: str
    target_id: str
    drone: tuple[str, int]
    state_port: int
    video_port: int
    settings: RangingSettings
    clock: Callable[[], float] = time.monotonic
    stats: VisionStats = field(default_factory=VisionStats)
    reader: Any = None
    worker: Any = None
    source: Any = None
    published_log: collections.deque[tuple[float, float, float]] = field(
        default_factory=lambda: collections.deque(maxlen=LOG_RANGES))
    """(t [s, the frame's capture], range_m, sigma_m) of the ranges published, the newest ``LOG_RANGES``."""
    _seq: int = 0
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        if not ipaddress.ip_address(self.drone[0]).is_loopback:
            raise ValueError(f"{self.agent_id}: camera ranges are for emulated Tellos on loopback, "
                             f"got {self.drone[0]!r}")

    # ------------------------------------------------------------------ the drone's video commands
    def _ask(self, sock: socket.socket, command: str, timeout_s: float) -> str:
        sock.sendto(command.encode("ascii"), self.drone)
        end = time.monotonic() + timeout_s
        while True:
            sock.settimeout(max(0.01, end - time.monotonic()))
            try:
                data, addr = sock.recvfrom(2048)
            except TimeoutError:
                raise VisionRangeError(f"{self.agent_id}: the Tello at {self.drone[0]} did not answer "
                                       f"{command!r} within {timeout_s:g} s") from None
            if addr[0] == self.drone[0]:
                return data.decode("ascii", "replace").strip()

    def start_stream(self, timeout_s: float = 2.0) -> None:
        """``command``, ``port <state> <video>``, ``setfps``, ``streamon``; VisionRangeError naming what failed."""
        fps = self.settings.video_fps
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind((VIDEO_IP, 0))
            for cmd in ("command", f"port {self.state_port} {self.video_port}", f"setfps {SETFPS[fps]}", "streamon"):
                reply = self._ask(sock, cmd, timeout_s)
                if reply.lower() != "ok":
                    hint = " (the `port` command needs SDK 3.0, a Tello EDU)" if cmd.startswith("port") else ""
                    raise VisionRangeError(f"{self.agent_id}: the Tello at {self.drone[0]} answered {reply!r} to "
                                           f"{cmd!r}{hint}")

    def stop_stream(self, timeout_s: float = 1.0) -> None:
        """``streamoff`` (a drone that does not answer any more: nothing to stop)."""
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                sock.bind((VIDEO_IP, 0))
                self._ask(sock, "streamoff", timeout_s)
        except (OSError, VisionRangeError) as exc:
            log.debug("%s: streamoff: %s", self.agent_id, exc)

    # ------------------------------------------------------------------ decoding and ranging
    def open_video(self) -> None:
        """djitellopy's decoder on this drone's video port, the source and the ranging worker (blocks while PyAV
        probes the stream: a second or more)."""
        from djitellopy.tello import BackgroundFrameRead

        from groundstation.vision.sources import TelloVideoSource
        from groundstation.vision.worker import start_ranging

        reader = BackgroundFrameRead(None, f"udp://@{VIDEO_IP}:{self.video_port}")
        reader.start()
        with self._lock:
            if self._stop.is_set():  # closed while PyAV probed
                reader.stop()
                return
            self.reader = reader
            s = self.settings
            self.source = TelloVideoSource(reader, clock=self.clock, latency_s=s.video_latency_s, name=self.agent_id)
            ranger = MarkerRanger(s.layout, load_intrinsics(s), s.options)
            self.worker = start_ranging(self.source, ranger, self._on_range, gate=s.gate(),
                                        name=f"ranging-{self.agent_id}")

    def _on_range(self, t_capture_s: float, r: TargetRange) -> None:
        """On the worker's thread: publish a range to the team's target, stamped with the frame's capture time."""
        if r.target_id != self.target_id:
            return
        key = self.bus.keys.range(self.agent_id, self.target_id)
        try:
            self.bus.publish("range", key, {"v": 1, "t": float(t_capture_s), "seq": self._seq,
                                            "range_m": float(r.range_m), "sigma_m": float(r.sigma_m)})
            self._seq += 1
            self.stats.published += 1
            self.published_log.append((float(t_capture_s), float(r.range_m), float(r.sigma_m)))
        except Exception:  # a lost reading, never a stopped pipeline
            log.exception("publishing the camera range of %s failed", self.agent_id)

    def start(self) -> None:
        """Open the video and start ranging on a thread of its own (returns at once)."""

        def run() -> None:
            try:
                self.open_video()
            except Exception as exc:  # noqa: BLE001 - no video: said once, and no range is ever published
                self.stats.error = f"{type(exc).__name__}: {exc}"
                log.error("%s: no camera ranges: the video did not open: %s", self.agent_id, self.stats.error)

        self._thread = threading.Thread(target=run, name=f"vision-open-{self.agent_id}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop ranging and decoding, then ``streamoff``. Idempotent."""
        with self._lock:
            self._stop.set()
            worker, reader, source = self.worker, self.reader, self.source
            self.worker = self.reader = self.source = None
        if source is not None:
            source.close()
        if worker is not None:
            worker.stop()
            self.stats.frames = worker.stats.processed
            self.stats.dropped = worker.stats.dropped
        if reader is not None:
            reader.stop()
        self.stop_stream()
        if self._thread is not None:
            self._thread.join(0.5)

    def report(self) -> dict[str, Any]:
        w = self.worker
        frames = w.stats.processed if w is not None else self.stats.frames
        dropped = w.stats.dropped if w is not None else self.stats.dropped
        return {"ranges": self.stats.published, "frames": frames, "dropped": dropped,
                "video_port": self.video_port, **({"error": self.stats.error} if self.stats.error else {})}
