"""``groundstation control ACTION``: an operator's request on the bus, and the answers.

The request goes to ``<prefix>/control/request`` (signed with ``zenoh.bus_key_file`` when the
config names one: a receiver with a bus key obeys only signed requests); whoever it concerns
answers on ``<prefix>/control/ack`` with what it did. Actions
(:data:`groundstation.wire.protocol.CONTROL_ACTIONS`), and who answers:

- ``hold``: hover, fly no command from the service, do not land, until ``resume`` (each driver
  host serving a named vehicle);
- ``resume``: end an operator hold; after a loss of the service, fly the commands of the service
  that signs next (the only way motion resumes after a loss) (the hosts; and the service with
  ``service.on_agent_lost = "hold"``: a team held for a lost agent flies again, re-spaced);
- ``land``: land now (the hosts);
- ``emergency_stop``: cut the motors (the vehicles fall) (the hosts);
- ``takeoff``: take off and hover (an operator-driven ``groundstation fly --operator``, once its
  take-off has ended: ok when some vehicle flies);
- ``start``: the hovering vehicles encircle (the same ``fly``; and the service as for ``resume``).
"""

from __future__ import annotations

import dataclasses
import secrets
import sys
import threading
import time
from typing import Any

from groundstation.app.launcher import bus_key_for, peer_settings
from groundstation.bus import Bus
from groundstation.config import Config
from groundstation.wire.protocol import Keys


def default_timeout_s(cfg: Config, action: str) -> float:
    """How long to wait for answers [s]: 5, or for ``takeoff`` (answered once the vehicles are up) the
    take-off's own timeout plus 5."""
    return cfg.flight.takeoff_timeout_s + 5.0 if action == "takeoff" else 5.0


def send_control(cfg: Config, action: str, agents: list[str] | None = None, reason: str = "",
                 timeout_s: float = 5.0, out: Any = None) -> tuple[int, list[dict[str, Any]]]:
    """Send one request and collect the acknowledgements for ``timeout_s`` (or until every named
    agent is answered for). Returns (exit status, acks): 0 when some host did it, 1 otherwise."""
    key = bus_key_for(cfg, "drivers")  # the key file if configured, else unsigned
    keys = Keys(cfg.zenoh.prefix)
    request_id = secrets.token_hex(4)
    acks: list[dict[str, Any]] = []
    got = threading.Condition()

    def on_ack(kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        if msg["id"] == request_id:
            with got:
                acks.append(msg)
                got.notify_all()

    # client mode: the session it connects to (the service's, or a router) routes the hosts' tokens and
    # acks to it; a second peer would see only that session's own declarations
    settings = dataclasses.replace(peer_settings(cfg.zenoh), mode="client")
    bus = Bus(settings, keys, name="control", bus_key=key)
    try:
        bus.open()
    except Exception as exc:  # noqa: BLE001 - zenoh's ZError: nobody listens there
        _say(out, f"control {action}: cannot reach the bus on {', '.join(settings.connect)}: {exc}")
        return 1, acks
    with bus:
        bus.subscribe(keys.control_ack(), on_ack)
        want = set(agents or ())
        targets = [keys.alive_agent(a) for a in want] if want else [keys.all_alive_agents()]
        deadline = time.monotonic() + timeout_s
        if not all(bus.wait_for_presence(k, max(0.0, deadline - time.monotonic())) for k in targets):
            _say(out, f"control {action}: no driver host serving {', '.join(sorted(want)) or 'any vehicle'} "
                      f"answered within {timeout_s:g} s")
            return 1, acks
        time.sleep(0.2)  # let the hosts' subscriptions reach this session before the one put
        msg: dict[str, Any] = {"v": 1, "t": time.time(), "seq": time.time_ns() // 1000, "id": request_id,
                               "action": action}
        if agents:
            msg["agents"] = list(agents)
        if reason:
            msg["reason"] = reason[:256]
        bus.publish("control", keys.control(), msg)
        with got:
            while time.monotonic() < deadline:
                done = {a for m in acks for a in m["agents"]}
                if want and want <= done:
                    break
                got.wait(max(0.0, min(0.5, deadline - time.monotonic())))
                if not want and acks:  # all hosts: give the others a moment, then stop
                    got.wait(0.5)
                    break
        for m in acks:
            _say(out, f"{m['source']}: {'ok' if m['ok'] else 'not done'}: {m['detail']}")
        if not acks:
            _say(out, f"control {action}: no acknowledgement within {timeout_s:g} s (is the bus key the hosts'?)")
        return (0 if any(m["ok"] for m in acks) else 1), acks


def _say(out: Any, text: str) -> None:
    print(text, file=out or sys.stdout, flush=True)
