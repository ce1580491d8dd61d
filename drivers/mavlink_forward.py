"""Forwarding of the vehicles' MAVLink to one more ground station (QGroundControl), read-only unless configured.

Users run QGroundControl beside this ground station to watch the vehicles (its map, modes, battery,
messages). With the link option ``forward_to = "<host>:<port>"`` (QGroundControl listens on UDP
14550: ``forward_to = "127.0.0.1:14550"`` on the same machine) the link copies every MAVLink frame it
accepts from its vehicles, byte for byte (a signed frame stays signed), to that address, from a UDP
socket of its own (an ephemeral port; bound on 127.0.0.1 when the endpoint is a loopback address).

**Read-only by default.** What comes back from the endpoint (QGroundControl's heartbeat, parameter
and mission requests, commands, a mode switch, an arm button) is **dropped**, counted by message
type (:attr:`MavlinkForwarder.uplink_dropped`) and logged once per type: nothing another ground
station sends can fight our commands. With ``forward_writable = true`` every message from the
endpoint is passed on to its target vehicle (``target_system``; 0 = every vehicle of the link),
re-packed as ours (our system id and sequence, signed when the link signs): the operator at
QGroundControl can then take a vehicle (a mode switch away from OFFBOARD / GUIDED makes the link
treat it as lost to a pilot: ``authority = pilot``, no silent return) or arm and command it.
Frames from any other address than the endpoint are dropped (:attr:`MavlinkForwarder.foreign_dropped`).
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import socket
import threading
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from groundstation.drivers.base import DriverError

log = logging.getLogger("groundstation.drivers.mavlink_forward")


def parse_endpoint(text: str) -> tuple[str, int]:
    """``"<host>:<port>"`` (``udp://`` in front is allowed) as (host, port). Raises ValueError saying the form."""
    t = text.removeprefix("udp://")
    host, sep, port_s = t.rpartition(":")
    if not sep or not host or not port_s.isdigit() or not 1 <= int(port_s) <= 65535:
        raise ValueError(f"forward_to must be '<host>:<port>' (like '127.0.0.1:14550'), got {text!r}")
    return host, int(port_s)


class MavlinkForwarder:
    """Copies frames to ``endpoint`` and, if ``writable``, hands back what it sends to ``deliver`` (a message).

    ``downlink`` is called by the link's reader thread; the forwarder's own thread reads the endpoint.
    """

    def __init__(self, endpoint: tuple[str, int], writable: bool,
                 deliver: Callable[[mavlink.MAVLink_message], None], name: str = "MAVLink link") -> None:
        self.endpoint = endpoint
        self.writable = writable
        self._deliver = deliver
        self.name = name
        self.sent_frames = 0
        self.uplink_forwarded = 0
        self.uplink_dropped: dict[str, int] = {}
        self.foreign_dropped = 0
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._sock: socket.socket | None = None
        self._peer: tuple[str, int] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def open(self) -> None:
        host, port = self.endpoint
        try:
            resolved = socket.gethostbyname(host)
        except OSError as exc:
            raise DriverError(f"{self.name}: forward_to {host}:{port}: cannot resolve {host!r} ({exc})") from None
        loopback = ipaddress.ip_address(resolved).is_loopback
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(("127.0.0.1" if loopback else "0.0.0.0", 0))
        except OSError as exc:
            sock.close()
            raise DriverError(f"{self.name}: forwarding socket: {exc}") from None
        sock.settimeout(0.1)
        self._sock, self._peer = sock, (resolved, port)
        self._stop.clear()
        self._thread = threading.Thread(target=self._read, name=f"mavlink-forward {self.name}", daemon=True)
        self._thread.start()
        log.info("%s: forwarding the vehicles' MAVLink to %s:%d (%s)", self.name, host, port,
                 "writable" if self.writable else "read-only")

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(1.0)
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
        self._thread = None

    @property
    def local_address(self) -> tuple[str, int] | None:
        """Where the forwarded frames come from (and what the endpoint answers to)."""
        return None if self._sock is None else self._sock.getsockname()

    def downlink(self, frames: list[bytes]) -> None:
        """Send the vehicles' frames (accepted by the link) to the endpoint, in one datagram."""
        sock, peer = self._sock, self._peer
        if sock is None or peer is None or not frames:
            return
        try:
            sock.sendto(b"".join(frames), peer)
        except OSError:
            return  # nobody listening there (QGroundControl not started): harmless
        self.sent_frames += len(frames)

    def _read(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            if addr != self._peer:
                self.foreign_dropped += 1
                continue
            try:
                msgs = self._parser.parse_buffer(data) or []
            except mavlink.MAVError:
                continue
            for msg in msgs:
                kind = msg.get_type()
                if kind == "BAD_DATA":
                    continue
                if not self.writable:
                    n = self.uplink_dropped.get(kind, 0) + 1
                    self.uplink_dropped[kind] = n
                    if n == 1:
                        log.info("%s: dropped %s from the forwarding endpoint %s:%d (read-only; "
                                 "forward_writable = true passes it on)", self.name, kind, *self.endpoint)
                    continue
                try:
                    self._deliver(msg)
                    self.uplink_forwarded += 1
                except DriverError as exc:
                    log.warning("%s: %s from the forwarding endpoint not passed on: %s", self.name, kind, exc)
