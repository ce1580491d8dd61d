"""The Zenoh edge: the one module that imports ``zenoh``.

A :class:`Bus` is one Zenoh session plus the contract of :mod:`groundstation.wire.protocol`:
every publication is encoded (and so validated) by the protocol, every received
sample is decoded and validated before a handler sees it. A rejected sample is
counted, logged once per (key, reason), and dropped; the handler is not called and
nothing else is disturbed. A handler that raises is logged and counted, never
propagated into Zenoh's threads.

Signing (:mod:`groundstation.wire.auth`): a bus made with the swarm's key signs everything it
publishes (a Zenoh attachment; the payload is unchanged), and a subscription made with
``require_signed=True`` drops every sample not signed with that key (``unsigned``,
``bad_signature``) and hands the handler the signer's session id as ``ids["sid"]``.

Scouting: multicast and gossip scouting are off unless explicitly enabled, and
endpoints are explicit, so tests and dry runs stay on the endpoints they name
(loopback by default) and parallel runs never cross-talk.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from groundstation.config import ZenohSettings
from groundstation.wire.auth import Signer, Verifier
from groundstation.wire.protocol import Keys, ProtocolError, classify_kind_cached, decode, encode

log = logging.getLogger("groundstation.bus")

Handler = Callable[[str, dict[str, str], dict[str, Any]], None]
"""``handler(kind, ids, msg)``: ``kind`` as in :meth:`Keys.classify`, ``ids`` the ids in the key."""


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """The Zenoh configuration of :class:`ZenohSettings` (scouting off unless asked for)."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(settings.mode))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    cfg.insert_json5("scouting/gossip/enabled", json.dumps(settings.gossip_scouting))
    cfg.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    return cfg


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now (for tests and dry runs)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_pair(port: int | None = None) -> tuple[ZenohSettings, ZenohSettings]:
    """Settings for a listening session and one that connects to it, on 127.0.0.1."""
    port = port or free_loopback_port()
    ep = f"tcp/127.0.0.1:{port}"
    return ZenohSettings(listen=(ep,)), ZenohSettings(connect=(ep,))


@dataclass
class BusStats:
    """Message counters of one session."""

    published: int = 0
    received: int = 0
    rejected: int = 0
    handler_errors: int = 0
    rejected_by_reason: Counter[str] = field(default_factory=Counter)

    def as_dict(self) -> dict[str, Any]:
        return {
            "published": self.published,
            "received": self.received,
            "rejected": self.rejected,
            "handler_errors": self.handler_errors,
            "rejected_by_reason": dict(self.rejected_by_reason),
        }


class Bus:
    """One Zenoh session speaking the v1 contract. Thread-safe for publishing."""

    def __init__(self, settings: ZenohSettings, keys: Keys | None = None, name: str = "bus",
                 bus_key: bytes | None = None) -> None:
        self.settings = settings
        self.signer: Signer | None = Signer(bus_key) if bus_key is not None else None
        self.verifier: Verifier | None = Verifier(bus_key) if bus_key is not None else None
        self.keys = keys or Keys()
        self.name = name
        self.stats = BusStats()
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._entities: list[Any] = []
        self._lock = threading.Lock()
        self._logged: set[tuple[str, str]] = set()
        self.last_rejection: str | None = None
        self._memo: dict[tuple[str, bytes], dict[str, Any]] = {}

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> Bus:
        if self._session is None:
            self._session = zenoh.open(zenoh_config(self.settings))
        return self

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call twice."""
        with self._lock:
            session, self._session = self._session, None
            entities, self._entities = self._entities, []
            publishers, self._publishers = self._publishers, {}
        if session is None:
            return
        for ent in entities + list(publishers.values()):
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001 - best effort on shutdown
                pass
        try:
            session.close()
        except Exception as exc:  # noqa: BLE001
            log.debug("%s: closing session: %s", self.name, exc)

    def __enter__(self) -> Bus:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError(f"bus {self.name!r} is not open")
        return self._session

    # ------------------------------------------------------------------ publishing
    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            with self._lock:
                pub = self._publishers.get(key)
                if pub is None:
                    pub = self.session.declare_publisher(
                        key, congestion_control=zenoh.CongestionControl.BLOCK, express=True
                    )
                    self._publishers[key] = pub
        return pub

    @property
    def sid(self) -> str | None:
        """This session's signing id (None without a bus key)."""
        return self.signer.sid if self.signer is not None else None

    def publish(self, kind: str, key: str, msg: dict[str, Any]) -> None:
        """Encode ``msg`` as ``kind`` (validating it) and put it on ``key`` (signed with a bus key)."""
        data = encode(kind, msg)
        if self.signer is not None:
            self._publisher(key).put(data, attachment=self.signer.attachment(key, data))
        else:
            self._publisher(key).put(data)
        self.stats.published += 1

    def put_raw(self, key: str, data: bytes, attachment: bytes | None = None) -> None:
        """Put bytes without any validation or signing (tests use it to inject garbage)."""
        self.session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK, attachment=attachment)

    # ------------------------------------------------------------------ receiving
    def reject(self, key: str, reason: str, detail: str) -> None:
        """Count a rejected message and log it once per (key, reason)."""
        self.stats.rejected += 1
        self.stats.rejected_by_reason[reason] += 1
        self.last_rejection = f"{key}: {detail}"
        tag = (key, reason)
        if tag not in self._logged and len(self._logged) < 10_000:  # beyond that: counted only
            self._logged.add(tag)
            log.warning("%s: rejected a message on %s: %s (further ones like it are counted, not logged)",
                        self.name, key, detail)

    def _decode(self, kind: str, key: str, data: bytes) -> dict[str, Any]:
        """Decode with a small per-session memo: several subscribers of one session often get
        the same sample (the service and the recorder, say), and it need be validated once."""
        memo_key = (key, data)
        hit = self._memo.get(memo_key)
        if hit is not None:
            return hit
        msg = decode(kind, data)
        if len(self._memo) >= 256:
            self._memo.clear()
        self._memo[memo_key] = msg
        return msg

    def subscribe(self, key_expr: str, handler: Handler, kinds: frozenset[str] | None = None,
                  require_signed: bool = False) -> None:
        """Deliver every valid sample under ``key_expr`` to ``handler(kind, ids, msg)``.

        kinds: if given, samples of other kinds are skipped unread (neither received nor rejected);
        keys outside the contract are still rejected. Handlers must not mutate ``msg``.
        require_signed: accept only samples signed with this bus's key (the bus must have one);
        the handler gets the signer's session id as ``ids["sid"]``.
        """
        verifier = self.verifier
        if require_signed and verifier is None:
            raise ValueError(f"{self.name}: require_signed needs a bus made with a bus key")

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                kind, ids = classify_kind_cached(self.keys, key)
            except ProtocolError as exc:
                self.stats.received += 1
                self.reject(key, exc.reason, str(exc))
                return
            if kinds is not None and kind not in kinds:
                return
            self.stats.received += 1
            payload = sample.payload.to_bytes()
            if require_signed:
                assert verifier is not None
                att = sample.attachment
                try:
                    sid = verifier.verify(key, payload, att.to_bytes() if att is not None else None)
                except ProtocolError as exc:
                    self.reject(key, exc.reason, str(exc))
                    return
                ids = {**ids, "sid": sid}
            try:
                msg = self._decode(kind, key, payload)
            except ProtocolError as exc:
                self.reject(key, exc.reason, str(exc))
                return
            try:
                handler(kind, ids, msg)
            except Exception:  # a handler bug must not kill Zenoh's thread
                self.stats.handler_errors += 1
                log.exception("%s: handler for %s failed", self.name, key)

        self._entities.append(self.session.declare_subscriber(key_expr, on_sample))

    # ------------------------------------------------------------------ presence
    def declare_token(self, key: str) -> Any:
        """A liveliness token: present while this session holds it."""
        tok = self.session.liveliness().declare_token(key)
        self._entities.append(tok)
        return tok

    def watch_presence(self, key_expr: str, on_change: Callable[[str, bool], None]) -> None:
        """``on_change(key, alive)`` for every liveliness token under ``key_expr`` (with history)."""

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                on_change(key, sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self.stats.handler_errors += 1
                log.exception("%s: presence handler for %s failed", self.name, key)

        self._entities.append(self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True))

    def wait_for_presence(self, key_expr: str, timeout_s: float) -> bool:
        """Block until a liveliness token under ``key_expr`` is seen (True) or ``timeout_s`` passes."""
        seen = threading.Event()
        sub = self.session.liveliness().declare_subscriber(
            key_expr, lambda s: seen.set() if s.kind == zenoh.SampleKind.PUT else None, history=True)
        try:
            return seen.wait(timeout_s)
        finally:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001
                pass
