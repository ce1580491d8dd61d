"""The "Real log lines" excerpts of docs/protocol.md and docs/safety.md, made by the code.

Each line is what the service session's bus logs (``Bus.reject``) for one input, produced here by
the real decoder (``groundstation.wire.protocol.decode``) or by the real service's callbacks (on a
recording stand-in for its bus and a fake clock, so every value is the same on every run).
``docs/regen_outputs.py`` writes them into the docs and ``--check`` fails when they drift.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from typing import Any

from groundstation.config import Config, paper_scenario
from groundstation.service.service import Service
from groundstation.wire.protocol import Keys, ProtocolError, decode

K = Keys("gs")
ODOM: dict[str, Any] = {"v": 1, "t": 0.0, "seq": 0, "x": 0.0, "y": 1.2, "z": 1.0, "yaw": 0.0, "vx": 0.0, "vy": 0.0,
                        "vz": 0.0}
RANGE: dict[str, Any] = {"v": 1, "t": 0.0, "seq": 0, "range_m": 2.0, "sigma_m": 0.0}


def line(key: str, detail: str) -> str:
    return (f"WARNING groundstation.bus: service: rejected a message on {key}: {detail} "
            "(further ones like it are counted, not logged)")


def _decoded(kind: str, key: str, payload: bytes) -> str:
    try:
        decode(kind, payload)
    except ProtocolError as exc:
        return line(key, str(exc))
    raise AssertionError(f"{payload[:60]!r} was accepted")


class _Bus:
    """What the service uses of a Bus; records each rejection as the bus would log it."""

    def __init__(self) -> None:
        self.keys = K
        self.lines: list[str] = []

    def reject(self, key: str, reason: str, detail: str) -> None:
        self.lines.append(line(key, detail))

    def publish(self, kind: str, key: str, msg: dict[str, Any]) -> None:
        pass


def _service(cfg: Config, scenario: Callable[[Service, list[float]], None]) -> list[str]:
    bus = _Bus()
    now = [50.0]
    svc = Service(cfg.replace(service=dataclasses.replace(cfg.service, mode="realtime")), bus,  # type: ignore[arg-type]
                  clock=lambda: now[0])
    for a in ("a1", "a2"):
        svc._on_presence(f"gs/alive/agent/{a}", True)
    scenario(svc, now)
    return bus.lines


def _odom(svc: Service, aid: str, t: float, x: float, y: float) -> None:
    svc._on_agent_msg("odom", {"agent": aid}, {**ODOM, "t": t, "x": x, "y": y})


def _history(svc: Service, now: list[float], aid: str, y_m: float) -> None:
    for k in range(10):
        now[0] = 50.0 + 0.02 * k
        _odom(svc, aid, 0.02 * k, 0.0, y_m)


def _unknown(name: str) -> Callable[[Service, list[float]], None]:
    return lambda svc, now: _odom(svc, name, 0.0, 0.0, 0.0)


def _future(svc: Service, now: list[float]) -> None:
    _history(svc, now, "a1", 1.2)
    _odom(svc, "a1", 1e12, 0.0, 1.2)


def _teleport(svc: Service, now: list[float]) -> None:
    _history(svc, now, "a2", 2.4)
    now[0] += 0.02
    _odom(svc, "a2", 0.2, 50.0, 2.4)


def _zero_range(svc: Service, now: list[float]) -> None:
    _history(svc, now, "a1", 1.2)
    svc._on_agent_msg("range", {"agent": "a1", "target": "target"}, {**RANGE, "t": 0.18, "range_m": 0.0})


def _virtual_range(svc: Service, now: list[float]) -> None:
    svc._on_agent_msg("range", {"agent": "ext9", "target": "target"}, RANGE)


def protocol_lines() -> list[str]:
    """docs/protocol.md, "Validation and rejection"."""
    odom_key, range_key = K.odom("a1"), K.range("a1", "target")
    nan = json.dumps(ODOM).replace('"x": 0.0', '"x": NaN').encode()
    big = json.dumps({**ODOM, "pad": "x" * 17_400}).encode()[:17_408]
    cfg = paper_scenario()
    virtual = cfg.replace(targets=tuple(dataclasses.replace(t, virtual=True) for t in cfg.targets),
                          service=dataclasses.replace(cfg.service, accept_new_agents=True))
    return [
        _decoded("odom", odom_key, nan),
        _decoded("odom", odom_key, json.dumps({**ODOM, "v": 2}).encode()),
        _decoded("odom", odom_key, json.dumps({k: v for k, v in ODOM.items() if k != "vz"}).encode()),
        _decoded("range", range_key, json.dumps({**RANGE, "range_m": -1.0}).encode()),
        _decoded("odom", odom_key, big),
        *_service(cfg, _unknown("zz")),
        *_service(virtual, _virtual_range),
        *_service(cfg, _future),
        *_service(cfg, _teleport),
    ]


def safety_lines() -> list[str]:
    """docs/safety.md, "Inputs that are valid but wrong"."""
    cfg = paper_scenario()
    return [*_service(cfg, _future), *_service(cfg, _unknown("ghost")), *_service(cfg, _teleport),
            *_service(cfg, _zero_range)]


