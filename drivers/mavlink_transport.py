"""The other MAVLink link URIs (``mavlink+udpout``, ``mavlink+tcp``, ``mavlink+serial``) over pymavlink's mavutil.

The pymavlink link (``drivers/mavlink.py``) was built on one UDP socket bound at a port
(``mavlink+udpin://<host>:<port>``: the vehicles send to us, each answered at its own address).
The other forms talk to **one** peer, through pymavlink's own connection classes (``mavutil``):

- ``mavlink+udpout://<host>:<port>``: we send to the vehicle's UDP port first (``mavutil.mavudp``
  with ``input=False``; the GCS heartbeat goes out from open, so the vehicle learns our address);
  e.g. ArduPilot SITL's or a companion computer's UDP server;
- ``mavlink+tcp://<host>:<port>``: a TCP client (``mavutil.mavtcp``), e.g. ArduPilot SITL's ``tcp:5760``
  or a telemetry bridge (mavlink-router's TCP server); a lost connection is reconnected by the reader
  thread, never by a send (which the link makes with its lock held);
- ``mavlink+serial://<device>?baud=<baud>`` (``mavlink+serial:///dev/ttyUSB0?baud=57600``): a serial
  port (``mavutil.mavserial``, needs pyserial, in the ``mavlink`` extra): a telemetry radio or a
  flight controller's USB port.

:class:`PeerConnection` makes such a connection look like the udpin socket to the link (``recvfrom``
with a timeout, ``sendto``, ``close``): every frame arrives "from" :attr:`PeerConnection.fixed_peer`
and every frame sent goes to the peer, so the link's reader, demultiplexing by system id, signing
and forwarding are the same for every form. Several vehicles behind one peer (a radio serving a
swarm, mavlink-router) are still told apart by system id; what such a link cannot tell is two
vehicles with one system id (they come from the same peer).
"""

from __future__ import annotations

import contextlib
import logging
import select
import time
from dataclasses import dataclass
from urllib.parse import parse_qs, urlsplit

from groundstation.drivers.base import DriverError

log = logging.getLogger("groundstation.drivers.mavlink_transport")

SCHEMES = ("mavlink+udpin", "mavlink+udpout", "mavlink+tcp", "mavlink+serial")
DEFAULT_BAUD = 57600
"""SiK telemetry radios' and ArduPilot's SERIALn_BAUD default (57 = 57600)."""
_FORMS = {"mavlink+udpin": "mavlink+udpin://<host>:<port>", "mavlink+udpout": "mavlink+udpout://<host>:<port>",
          "mavlink+tcp": "mavlink+tcp://<host>:<port>", "mavlink+serial": "mavlink+serial://<device>?baud=<baud>"}


@dataclass(frozen=True)
class Endpoint:
    """A parsed link URI: host and port (udpin: where we bind; udpout, tcp: the peer), or a serial device."""

    scheme: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    @property
    def label(self) -> str:
        return f"{self.device}@{self.baud}" if self.scheme == "mavlink+serial" else f"{self.host}:{self.port}"


def parse_uri(uri: str) -> Endpoint:
    """The endpoint of a ``mavlink+...`` URI. Raises DriverError showing the expected form."""
    parts = urlsplit(uri)
    scheme = parts.scheme
    if scheme not in _FORMS:
        raise DriverError(f"{uri}: unknown MAVLink scheme {scheme!r} (one of {', '.join(SCHEMES)})")
    if scheme == "mavlink+serial":
        device = (parts.netloc + parts.path) if parts.netloc else parts.path
        query = parse_qs(parts.query)
        unknown = set(query) - {"baud"}
        if not device or unknown:
            raise DriverError(f"{uri}: expected {_FORMS[scheme]}"
                              + (f" (unknown parameter {sorted(unknown)[0]!r})" if unknown else ""))
        baud_s = query.get("baud", [str(DEFAULT_BAUD)])[-1]
        if not baud_s.isdigit() or not 50 <= int(baud_s) <= 20_000_000:
            raise DriverError(f"{uri}: baud must be a whole number of bit/s (like 57600), got {baud_s!r}")
        return Endpoint(scheme, device=device, baud=int(baud_s))
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None or parts.path not in ("", "/") or parts.query:
        raise DriverError(f"{uri}: expected {_FORMS[scheme]}")
    return Endpoint(scheme, host=parts.hostname, port=port)


class PeerConnection:
    """A mavutil connection to one peer, shaped like the link's UDP socket (the link's reader and sender).

    ``fixed_peer`` is the address every frame is said to come from, and the only one it sends to.
    """

    def __init__(self, endpoint: Endpoint, timeout_s: float) -> None:
        from pymavlink import mavutil

        self.endpoint = endpoint
        self.fixed_peer: tuple[str, int] = (endpoint.device, endpoint.baud) if endpoint.scheme == "mavlink+serial" \
            else (endpoint.host, endpoint.port)
        self._timeout_s = 0.05
        try:
            if endpoint.scheme == "mavlink+udpout":
                self.conn = mavutil.mavudp(f"{endpoint.host}:{endpoint.port}", input=False)
            elif endpoint.scheme == "mavlink+tcp":
                delay = 0.2  # mavutil prints each failed attempt ("... sleeping") on stdout
                self.conn = mavutil.mavtcp(f"{endpoint.host}:{endpoint.port}", autoreconnect=True,
                                           retries=max(1, int(timeout_s / delay)), reconnect_delay=delay)
                self.conn.retries = 1  # later reconnections (in the reader thread) try briefly, then again later
            elif endpoint.scheme == "mavlink+serial":
                try:
                    import serial  # noqa: F401 - mavutil.mavserial imports it; say so clearly if missing
                except ImportError:
                    raise DriverError(f"{endpoint.label}: a serial link needs pyserial (pip install "
                                      "-e '.[mavlink]')") from None
                self.conn = mavutil.mavserial(endpoint.device, baud=endpoint.baud, autoreconnect=True)
            else:
                raise DriverError(f"{endpoint.scheme}: not a one-peer MAVLink connection")
        except DriverError:
            raise
        except Exception as exc:  # noqa: BLE001 - socket, serial and mavutil errors alike become one DriverError
            raise DriverError(f"{endpoint.scheme}://{endpoint.label}: cannot connect ({exc})") from None

    def settimeout(self, timeout_s: float) -> None:
        self._timeout_s = timeout_s

    def _fileno(self) -> int | None:
        port = getattr(self.conn, "port", None)
        if port is None:
            return None
        try:
            return int(port.fileno())
        except (OSError, ValueError, AttributeError):
            return None

    def recvfrom(self, n: int) -> tuple[bytes, tuple[str, int]]:
        """Bytes from the peer (TCP and serial: whatever has arrived, not one datagram); TimeoutError if none."""
        fd = self._fileno()
        if fd is None:  # a TCP peer that went away: mavutil reconnects on the next recv
            time.sleep(self._timeout_s)
        else:
            try:
                readable, _, _ = select.select([fd], [], [], self._timeout_s)
            except (OSError, ValueError):
                readable = []
            if not readable:
                raise TimeoutError
        try:
            data = self.conn.recv(n)
        except Exception as exc:  # noqa: BLE001 - a dead peer (reset, EOF, unplugged radio): try again later
            log.debug("%s: receive failed (%s)", self.endpoint.label, exc)
            time.sleep(self._timeout_s)
            raise TimeoutError from None
        if not data:
            raise TimeoutError
        return bytes(data) if not isinstance(data, str) else data.encode("latin-1"), self.fixed_peer

    def sendto(self, data: bytes, addr: object) -> int:
        """Send ``data`` to the peer (``addr`` is always :attr:`fixed_peer`); dropped while the peer is gone.

        Never blocks on a reconnection: the link sends with its lock held (the stream thread), so a TCP peer
        that went away is only closed here and reconnected by :meth:`recvfrom` (the reader thread)."""
        if self.endpoint.scheme != "mavlink+tcp":
            self.conn.write(data)
            return len(data)
        port = self.conn.port
        if port is None:
            return 0
        try:
            return int(port.send(data))  # a non-blocking socket (mavtcp's): a full buffer drops the frame
        except BlockingIOError:
            return 0
        except OSError as exc:
            log.warning("%s: TCP send failed (%s): reconnecting", self.endpoint.label, exc)
            with contextlib.suppress(OSError):
                port.close()
            self.conn.port = None
            return 0

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.conn.close()
