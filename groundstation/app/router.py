"""``groundstation router --config FILE``: a Zenoh router run by zenoh-python (a session in mode
``router``), the node that enforces the bus's security in a lab set-up (docs/security.md).

It listens on ``zenoh.listen`` (and connects to ``zenoh.connect``, other routers), with the
config's TLS (``zenoh.tls``), user/password dictionary (``zenoh.users_file``) and the access control
generated from ``zenoh.access_control`` (:func:`groundstation.bus.acl_config`); scouting stays off
(the config refuses it on with any of these). Every other session (service, drivers, observers)
connects to it in ``mode = "client"``: a Zenoh 1.10 router does not route between *peers* that
are connected only to it (measured: docs/security.md).

Ctrl-C (or SIGTERM) closes the session and returns 0.
"""

from __future__ import annotations

import sys
import threading
from typing import TextIO

from groundstation.config import Config, ConfigError, ZenohSettings


def describe(z: ZenohSettings) -> str:
    """One line: what the router listens on and what protects it."""
    guards: list[str] = []
    if z.tls.enabled:
        guards.append("mutual TLS" if z.tls.mutual else "TLS (server side only: clients are not authenticated)")
    if z.users_file:
        guards.append("user/password")
    if z.access_control.enabled:
        a = z.access_control
        n = len(set((*a.service, *a.agents.values(), *a.sim, *a.operators, *a.observers)))
        guards.append(f"access control ({n} identities, default deny)")
    if not guards:
        guards.append("NO authentication (loopback only, or zenoh.allow_insecure_network)")
    to = f"; connects to {', '.join(z.connect)}" if z.connect else ""
    return f"router: listening on {', '.join(z.listen)}{to}; {', '.join(guards)}; scouting off"


def run_router(cfg: Config, out: TextIO | None = None, stop: threading.Event | None = None) -> int:
    """Run the router until Ctrl-C (or ``stop`` is set). Raises ConfigError for a config it cannot use."""
    from groundstation.bus import Router

    out = out or sys.stderr
    z = cfg.zenoh
    if not z.listen:
        raise ConfigError("zenoh.listen: the router needs at least one endpoint to listen on")
    if z.multicast_scouting or z.gossip_scouting:
        raise ConfigError("zenoh.multicast_scouting: the router runs with scouting off (it would let sessions "
                          "find each other around it)")
    router = Router(z).open()
    stop = stop or threading.Event()
    try:
        print(describe(z) + " (Ctrl-C to stop)", file=out, flush=True)
        while not stop.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        router.close()
        print("router: stopped", file=out, flush=True)
    return 0
