"""A userspace lossy UDP proxy for fault injection on loopback (the kernel here has no ``sch_netem``).

Independent of groundstation: it forwards datagrams between clients that send to its listening
address and one upstream address, one upstream socket per client (so the upstream sees one source
per client and answers it there, as a NAT would). While ``active``, every datagram in a faulted
direction is, with a seeded random generator:

- dropped with probability ``loss``;
- delayed by ``delay_s`` plus a uniform ``[0, jitter_s]``;
- with probability ``reorder`` (or always, when ``late(datagram)`` is true), held back ``reorder_s`` more
  (so later ones overtake it);
- with probability ``duplicate``, sent a second time ``duplicate_after_s`` later.

``cut()`` drops everything until ``restore()`` (a link outage); ``stall()`` holds everything and
``restore()`` releases the backlog at once (a link that freezes, then returns). Counters say what
was done. Only 127.0.0.0/8 addresses are accepted.
"""

from __future__ import annotations

import heapq
import itertools
import random
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field


def _loopback(host: str) -> str:
    if not host.startswith("127."):
        raise ValueError(f"the fault proxy works on loopback only, not {host!r}")
    return host


@dataclass
class Faults:
    """What the proxy does to each datagram of a faulted direction while active."""

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    reorder: float = 0.0
    reorder_s: float = 0.08
    duplicate: float = 0.0
    duplicate_after_s: float = 0.03
    late: Callable[[bytes], bool] | None = None
    """Datagrams for which this is true are always held back ``reorder_s`` (a targeted late delivery)."""


@dataclass
class Counts:
    forwarded: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    held: int = 0
    by_direction: dict[str, int] = field(default_factory=dict)


class UdpProxy:
    """``UdpProxy(upstream=("127.0.0.1", port))``; ``start()``; clients send to :attr:`address`.

    ``directions``: which way the faults apply, ``"up"`` (client to upstream), ``"down"`` or both.
    ``bind_ip``: the source address of the upstream sockets (what the upstream sees as the client's address).
    """

    def __init__(self, upstream: tuple[str, int], faults: Faults | None = None, seed: int = 0,
                 listen: tuple[str, int] = ("127.0.0.1", 0), directions: tuple[str, ...] = ("up", "down"),
                 active: bool = False, bind_ip: str = "127.0.0.1") -> None:
        self.bind_ip = _loopback(bind_ip)
        self.upstream = (_loopback(upstream[0]), upstream[1])
        self.faults = faults or Faults()
        self.rng = random.Random(seed)
        self.directions = directions
        self.active = active
        self.counts = Counts()
        self._mode = "pass"  # pass | cut | stall
        self._lsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._lsock.bind((_loopback(listen[0]), listen[1]))
        self._clients: dict[tuple[str, int], socket.socket] = {}
        self._owner: dict[socket.socket, tuple[str, int]] = {}
        self._queue: list[tuple[float, int, socket.socket, bytes, tuple[str, int]]] = []
        self._held: list[tuple[socket.socket, bytes, tuple[str, int]]] = []
        self._n = itertools.count()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="udp-proxy", daemon=True)

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._lsock.getsockname()
        return str(host), int(port)

    @property
    def port(self) -> int:
        return self.address[1]

    def start(self) -> UdpProxy:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        for s in [self._lsock, *self._clients.values()]:
            s.close()

    def __enter__(self) -> UdpProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ outages
    def cut(self) -> None:
        """Drop every datagram, both ways, until :meth:`restore`."""
        with self._lock:
            self._mode = "cut"

    def stall(self) -> None:
        """Hold every datagram, both ways, until :meth:`restore` releases them all at once."""
        with self._lock:
            self._mode = "stall"

    def restore(self) -> None:
        with self._lock:
            self._mode = "pass"
            held, self._held = self._held, []
            now = time.monotonic()
            for sock, data, addr in held:
                heapq.heappush(self._queue, (now, next(self._n), sock, data, addr))

    # ------------------------------------------------------------------ forwarding
    def _schedule(self, direction: str, sock: socket.socket, data: bytes, addr: tuple[str, int]) -> None:
        now = time.monotonic()
        c = self.counts
        c.by_direction[direction] = c.by_direction.get(direction, 0) + 1
        if self._mode == "cut":
            c.dropped += 1
            return
        if self._mode == "stall":
            c.held += 1
            self._held.append((sock, data, addr))
            return
        f = self.faults
        at = now
        if self.active and direction in self.directions:
            if self.rng.random() < f.loss:
                c.dropped += 1
                return
            at += f.delay_s + self.rng.uniform(0.0, f.jitter_s)
            if self.rng.random() < f.reorder or (f.late is not None and f.late(data)):
                at += f.reorder_s
                c.reordered += 1
            if self.rng.random() < f.duplicate:
                c.duplicated += 1
                heapq.heappush(self._queue, (at + f.duplicate_after_s, next(self._n), sock, data, addr))
        heapq.heappush(self._queue, (at, next(self._n), sock, data, addr))

    def _client_sock(self, client: tuple[str, int]) -> socket.socket:
        s = self._clients.get(client)
        if s is None:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((self.bind_ip, 0))
            self._clients[client] = s
            self._owner[s] = client
        return s

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                timeout = 0.01
                if self._queue:
                    timeout = max(0.0, min(timeout, self._queue[0][0] - time.monotonic()))
                socks = [self._lsock, *self._clients.values()]
            try:
                ready, _, _ = select.select(socks, [], [], timeout)
            except (OSError, ValueError):
                return
            with self._lock:
                for s in ready:
                    try:
                        data, addr = s.recvfrom(65536)
                    except OSError:
                        continue
                    if s is self._lsock:
                        self._schedule("up", self._client_sock(addr), data, self.upstream)
                    else:
                        self._schedule("down", self._lsock, data, self._owner[s])
                now = time.monotonic()
                while self._queue and self._queue[0][0] <= now:
                    _, _, sock, data, addr = heapq.heappop(self._queue)
                    try:
                        sock.sendto(data, addr)
                        self.counts.forwarded += 1
                    except OSError:
                        pass
