"""The Zenoh edge: the one module that imports ``zenoh``.

A :class:`Bus` is one Zenoh session plus the contract of :mod:`groundstation.wire.protocol`:
every publication is encoded (and so validated, once) by the protocol, every received
sample is decoded and validated before a handler sees it; a sample this session published
itself is not validated again when its own subscribers get it (:meth:`Bus.publish` keeps it). A rejected sample is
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

Transport security (:func:`zenoh_config`, docs/security.md): a Zenoh config file
(``zenoh.config_file`` or ``$ZENOH_CONFIG``) is applied first and our keys on top; TLS
(``zenoh.tls``), user/password (``zenoh.user``/``password_file``, ``zenoh.users_file``) and, in
``groundstation router``, access control generated from our roles (:func:`acl_config`).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import socket
import stat
import threading
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from groundstation.config import ConfigError, ZenohSettings
from groundstation.profiling import PROFILE, TELEMETRY_KINDS, perf_ns
from groundstation.wire.auth import Signer, Verifier
from groundstation.wire.protocol import (
    BATCH_KINDS,
    BatchEntry,
    EncodedBatch,
    Keys,
    ProtocolError,
    classify_kind_cached,
    clean_of,
    decode,
    decode_batch,
    encode_message,
    to_dict,
)

log = logging.getLogger("groundstation.bus")

Handler = Callable[[str, dict[str, str], dict[str, Any]], None]
"""``handler(kind, ids, msg)``: ``kind`` as in :meth:`Keys.classify`, ``ids`` the ids in the key."""
BatchHandler = Callable[[list[tuple[str, dict[str, str], dict[str, Any]]]], None]
"""Gets a batch's valid items at once, each ``(kind, ids, msg)`` as :data:`Handler` would get it alone."""

_MEMO_SIZE = 2048
_MEMO_BATCHES = 8
"""The memo keeps only this many of the last batches and large messages (see ``Bus._memo_batches``)."""
_MEMO_LARGE_BYTES = 2048
"""A message beyond this [bytes] (a large world's ``truth`` or ``clock`` part) counts as large for the memo."""
_published = threading.local()


def published_clean(kind: str, msg: Any) -> dict[str, Any] | None:
    """The validated dict of ``msg`` when it is the message this thread's last :meth:`Bus.publish` (on any bus)
    sent, else None: an in-process observer of a publication (the recorder, through the launcher's ``TapBus``)
    need not validate it a second time."""
    last = getattr(_published, "last", None)
    if last is None or last[0] is not msg or last[1] != kind:
        return None
    return clean_of(last[2])


ZENOH_CONFIG_ENV = "ZENOH_CONFIG"
"""The environment variable naming a Zenoh config file, used when ``zenoh.config_file`` is empty."""

ACL_MESSAGES_READ = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                     "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
"""Every message kind Zenoh 1.10's access control knows; all may flow *to* an identity of ours (it reads)."""
ACL_MESSAGES_LISTEN = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
"""What any identity of ours may send: subscribe, watch liveliness tokens (with history)."""


def read_secret_file(path: str, key: str) -> str:
    """The first line of a secret file (a password); refuses a file others can read or write.
    Raises ConfigError naming ``key``."""
    p = Path(path)
    try:
        st = p.stat()
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{key}: cannot read {str(p)!r}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{key}: {str(p)!r} is not UTF-8 text") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(f"{key}: {str(p)!r} is readable or writable by others (mode "
                          f"{stat.S_IMODE(st.st_mode):o}); run `chmod 600 {p}`")
    lines = text.splitlines()
    secret = lines[0].strip() if lines else ""
    if not secret:
        raise ConfigError(f"{key}: {str(p)!r} is empty (one line: the password)")
    return secret


def _check_private_file(path: str, key: str) -> None:
    """A users dictionary or a private key: exists, and others cannot read it. ConfigError naming ``key``."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise ConfigError(f"{key}: cannot read {str(p)!r}: {exc.strerror or exc}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(f"{key}: {str(p)!r} is readable or writable by others (mode "
                          f"{stat.S_IMODE(st.st_mode):o}); run `chmod 600 {p}`")


def _check_readable(path: str, key: str) -> None:
    if not Path(path).is_file():
        raise ConfigError(f"{key}: no such file {path!r}")


def acl_config(settings: ZenohSettings) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for ``settings.access_control`` (docs/security.md).

    Default deny. Every listed identity may subscribe and watch tokens under ``<p>/**`` and receive
    everything there; beyond that each role may put and declare tokens only on its own keys. Subjects
    match the identity as the certificate common name (mutual TLS) and, with a ``users_file``, as the
    user name too (both must match when both are configured)."""
    a = settings.access_control
    p = settings.prefix
    fields: list[str] = []
    if settings.tls.enabled and settings.tls.mutual:
        fields.append("cert_common_names")
    if settings.users_file:
        fields.append("usernames")
    if not fields:  # a subject without a field would match every session
        raise ConfigError("zenoh.access_control.enabled: needs mutual TLS (zenoh.tls) or zenoh.users_file")
    rules: list[dict[str, Any]] = [
        {"id": "read", "messages": list(ACL_MESSAGES_READ), "flows": ["egress"], "permission": "allow",
         "key_exprs": [f"{p}/**"]},
        {"id": "listen", "messages": list(ACL_MESSAGES_LISTEN), "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{p}/**"]},
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    ids: dict[str, str] = {}

    def subject(identity: str) -> str:
        if identity not in ids:
            ids[identity] = f"s{len(ids)}"
            subjects.append({"id": ids[identity], **{f: [identity] for f in fields}})
        return ids[identity]

    def grant(rule_id: str, identities: list[str], puts: list[str], tokens: list[str]) -> None:
        names: list[str] = []
        if puts:
            rules.append({"id": f"{rule_id}/put", "messages": ["put"], "flows": ["ingress"],
                          "permission": "allow", "key_exprs": puts})
            names.append(f"{rule_id}/put")
        if tokens:
            rules.append({"id": f"{rule_id}/token", "messages": ["liveliness_token"], "flows": ["ingress"],
                          "permission": "allow", "key_exprs": tokens})
            names.append(f"{rule_id}/token")
        if names and identities:
            policies.append({"id": rule_id, "rules": names, "subjects": [subject(i) for i in identities]})

    grant("service", list(a.service),
          [f"{p}/agent/*/cmd", f"{p}/agent/*/vrange/*", f"{p}/target/*/estimate", f"{p}/target/*/truth",
           f"{p}/service/tick_done", f"{p}/event"], [f"{p}/alive/service", f"{p}/alive/shard/*"])
    by_identity: dict[str, list[str]] = {}
    for aid, ident in a.agents.items():
        by_identity.setdefault(ident, []).append(aid)
    for n, (ident, aids) in enumerate(sorted(by_identity.items())):
        puts = [k for aid in sorted(aids) for k in
                (f"{p}/agent/{aid}/odom", f"{p}/agent/{aid}/status", f"{p}/agent/{aid}/range/*")]
        grant(f"agents{n}", [ident], [*puts, f"{p}/control/ack", f"{p}/event"],
              [f"{p}/alive/agent/{aid}" for aid in sorted(aids)])
    grant("sim", list(a.sim), [f"{p}/clock", f"{p}/sim/**"], [f"{p}/alive/sim"])
    grant("operators", list(a.operators), [f"{p}/control/request"], [])
    grant("mocap", list(a.mocap), [f"{p}/mocap/*/odom"], [])
    everyone = [*a.service, *a.agents.values(), *a.sim, *a.operators, *a.mocap, *a.observers]
    policies.insert(0, {"id": "everyone", "rules": ["read", "listen"],
                        "subjects": [subject(i) for i in dict.fromkeys(everyone)]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _insert(cfg: zenoh.Config, key: str, value: Any) -> None:
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:  # a value Zenoh refuses
        raise ConfigError(f"zenoh: Zenoh refused {key} = {json.dumps(value)[:200]}: {exc}") from None


def config_file_in_use(settings: ZenohSettings) -> str:
    """The Zenoh config file applied first: ``zenoh.config_file``, else ``$ZENOH_CONFIG``, else ''."""
    return settings.config_file or os.environ.get(ZENOH_CONFIG_ENV, "")


def zenoh_config(settings: ZenohSettings, mode: str | None = None) -> zenoh.Config:
    """The Zenoh configuration of :class:`ZenohSettings`: the Zenoh config file first
    (:func:`config_file_in_use`), then our keys on top: mode (``mode`` overrides it: the router
    passes ``"router"``), scouting (off unless asked for), endpoints, TLS, user/password, and, in a
    router, the access control of :func:`acl_config`. Raises ConfigError naming the key."""
    path = config_file_in_use(settings)
    if path:
        key = "zenoh.config_file" if settings.config_file else f"${ZENOH_CONFIG_ENV}"
        if not Path(path).is_file():
            raise ConfigError(f"{key}: no such Zenoh config file {path!r}")
        try:
            cfg = zenoh.Config.from_file(path)
        except zenoh.ZError as exc:
            raise ConfigError(f"{key}: {path!r} is not a Zenoh config Zenoh accepts: {exc}") from None
        log.info("Zenoh config file %s applied first (%s)", path, key)
    else:
        cfg = zenoh.Config()
    mode = mode or settings.mode
    _insert(cfg, "mode", mode)
    _insert(cfg, "scouting/multicast/enabled", settings.multicast_scouting)
    _insert(cfg, "scouting/gossip/enabled", settings.gossip_scouting)
    _insert(cfg, "listen/endpoints", list(settings.listen))
    _insert(cfg, "connect/endpoints", list(settings.connect))
    t = settings.tls
    if t.enabled:
        _check_readable(t.root_ca_certificate, "zenoh.tls.root_ca_certificate")
        tls: dict[str, Any] = {"root_ca_certificate": t.root_ca_certificate, "enable_mtls": t.mutual,
                               "verify_name_on_connect": t.verify_name}
        if t.certificate:
            _check_readable(t.certificate, "zenoh.tls.certificate")
            _check_private_file(t.private_key, "zenoh.tls.private_key")
            tls.update(listen_certificate=t.certificate, listen_private_key=t.private_key,
                       connect_certificate=t.certificate, connect_private_key=t.private_key)
        _insert(cfg, "transport/link/tls", tls)
    if settings.user:
        _insert(cfg, "transport/auth/usrpwd/user", settings.user)
        _insert(cfg, "transport/auth/usrpwd/password", read_secret_file(settings.password_file, "zenoh.password_file"))
    if settings.users_file:
        _check_private_file(settings.users_file, "zenoh.users_file")
        _insert(cfg, "transport/auth/usrpwd/dictionary_file", settings.users_file)
    if mode == "router" and settings.access_control.enabled:
        _insert(cfg, "access_control", acl_config(settings))
    return cfg


class Router:
    """A Zenoh router: a zenoh-python session in mode ``router`` with the settings' endpoints, TLS,
    user/password dictionary and access control (:func:`zenoh_config`); ``groundstation router``."""

    def __init__(self, settings: ZenohSettings) -> None:
        self.settings = settings
        self._session: zenoh.Session | None = None

    def open(self) -> Router:
        """Start routing; raises ConfigError when the config cannot be used or the router cannot listen."""
        if self._session is None:
            cfg = zenoh_config(self.settings, mode="router")
            try:
                self._session = zenoh.open(cfg)
            except zenoh.ZError as exc:
                raise ConfigError(f"zenoh.listen: the router could not start on "
                                  f"{', '.join(self.settings.listen)}: {exc}") from None
        return self

    def close(self) -> None:
        session, self._session = self._session, None
        if session is not None:
            session.close()

    def __enter__(self) -> Router:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()


def shard_token(keys: Keys, shard: int) -> str:
    """The liveliness token of service shard ``shard`` (``service.shards`` > 1, docs/scaling.md), declared beside
    ``<p>/alive/service``: ``<p>/alive/shard/<shard>``. Zenoh merges equal tokens of several sessions (a watcher of
    ``<p>/alive/service`` sees it go only when the last shard goes), so each shard also holds its own."""
    return f"{keys.prefix}/alive/shard/{shard}"


def shard_of_token(keys: Keys, key: str) -> int | None:
    """The shard index of a :func:`shard_token` key; None for any other key (a wildcard token, say)."""
    pre = f"{keys.prefix}/alive/shard/"
    tail = key[len(pre):] if key.startswith(pre) else ""
    return int(tail) if tail.isdigit() and tail == str(int(tail)) else None


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now (for tests and dry runs)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_pair(port: int | None = None) -> tuple[ZenohSettings, ZenohSettings]:
    """Settings for a listening session and one that connects to it, on 127.0.0.1."""
    port = port or free_loopback_port()
    ep = f"tcp/127.0.0.1:{port}"
    return ZenohSettings(listen=(ep,)), ZenohSettings(listen=(), connect=(ep,))  # (not the default 7447 too)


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
        self._memo: dict[tuple[str, bytes], Any] = {}
        """(key, payload) -> its validated dict (or struct): samples decoded, and samples this bus published (a
        session receives its own publications when it subscribes to their keys: validated once, on the way out)."""
        self._memo_batches: deque[tuple[str, bytes]] = deque(maxlen=_MEMO_BATCHES)
        """The memo's keys of the batches and large messages this bus published or decoded last (older ones leave
        the memo: a 1000-agent telemetry batch holds 2000 structs, a clock part 300 lists, and 2048 of them kept
        a world's heap growing by 1000s of objects a tick, each full garbage collection tens of ms)."""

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

    def publish(self, kind: str, key: str, msg: dict[str, Any] | msgspec.Struct) -> None:
        """Encode ``msg`` (a dict, or a struct of :mod:`groundstation.wire.schema`) as ``kind``, validating it
        once, and put it on ``key`` (signed with a bus key)."""
        prof = PROFILE.on
        if prof:
            t0 = perf_ns()
        data, st = encode_message(kind, msg)
        _published.last = (msg, kind, st)
        memo = self._memo
        if len(memo) >= _MEMO_SIZE:
            memo.clear()
        memo[(key, data)] = st
        if kind in BATCH_KINDS or len(data) > _MEMO_LARGE_BYTES:  # keep the last few of these, not 2048
            self._memo_recent((key, data))
        if prof:
            t1 = perf_ns()
            PROFILE.add("publish" if kind in TELEMETRY_KINDS else "command", t1 - t0)
        if self.signer is not None:
            self._publisher(key).put(data, attachment=self.signer.attachment(key, data))
        else:
            self._publisher(key).put(data)
        self.stats.published += 1
        if prof:
            PROFILE.add("transport", perf_ns() - t1)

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
            if type(hit) is dict:
                return hit
            msg = to_dict(hit)  # a struct this bus published
        else:
            msg = decode(kind, data)
        if len(self._memo) >= _MEMO_SIZE:
            self._memo.clear()
        self._memo[memo_key] = msg
        if len(data) > _MEMO_LARGE_BYTES:
            self._memo_recent(memo_key)
        return msg

    def _decode_batch(self, kind: str, key: str, data: bytes) -> list[BatchEntry]:
        """:func:`decode_batch`'s items, with the memo of :meth:`_decode` (a batch this bus published is not
        validated again)."""
        memo_key = (key, data)
        hit = self._memo.get(memo_key)
        if isinstance(hit, list):
            return hit
        entries = hit.entries() if isinstance(hit, EncodedBatch) else decode_batch(kind, data)[1]
        if len(self._memo) >= _MEMO_SIZE:
            self._memo.clear()
        self._memo[memo_key] = entries
        self._memo_recent(memo_key)
        return entries

    def _memo_recent(self, memo_key: tuple[str, bytes]) -> None:
        """Keep ``memo_key`` (a batch or a large message) in the memo among the last :data:`_MEMO_BATCHES` only."""
        recent = self._memo_batches
        if len(recent) == recent.maxlen:
            self._memo.pop(recent[0], None)
        recent.append(memo_key)

    def _deliver_batch(self, kind: str, key: str, ids: dict[str, str], payload: bytes, handler: Handler,
                       kinds: frozenset[str] | None, t0: int | None,
                       batch_handler: BatchHandler | None = None) -> None:
        """Each item of a batch to ``handler`` as if it had come alone on its own key (``ids`` with the batch's
        ``host``, and ``sid`` when signed); a bad item is rejected under its own key, the others stand.
        With ``batch_handler``, the valid items go to it in one call instead, in the batch's order."""
        try:
            entries = self._decode_batch(kind, key, payload)
        except ProtocolError as exc:
            self.stats.received += 1
            self.reject(key, exc.reason, str(exc))
            return
        self.stats.received += len(entries)
        extra = {k: ids[k] for k in ("host", "sid") if k in ids}
        if t0 is not None:
            t1 = perf_ns()
            PROFILE.add("decode", t1 - t0, len(entries))
        items: list[tuple[str, dict[str, str], dict[str, Any]]] = []
        for e in entries:
            if e.error is not None:
                self.reject(f"{self.keys.prefix}/{e.key}", e.error.reason,
                            f"{e.error} (an item of the batch on {key})")
                continue
            if kinds is not None and e.kind not in kinds:
                continue
            if batch_handler is not None:
                items.append((e.kind, {**e.ids, **extra}, e.msg))  # type: ignore[arg-type]
                continue
            try:
                handler(e.kind, {**e.ids, **extra}, e.msg)  # type: ignore[arg-type]
            except Exception:  # a handler bug must not kill Zenoh's thread
                self.stats.handler_errors += 1
                log.exception("%s: handler for %s (in the batch on %s) failed", self.name, e.key, key)
        if batch_handler is not None and items:
            try:
                batch_handler(items)
            except Exception:  # a handler bug must not kill Zenoh's thread
                self.stats.handler_errors += 1
                log.exception("%s: batch handler for the batch on %s failed", self.name, key)
        if t0 is not None:
            PROFILE.add("apply" if kind == "cmd_batch" else "ingest", perf_ns() - t1, len(entries))

    def subscribe(self, key_expr: str, handler: Handler, kinds: frozenset[str] | None = None,
                  require_signed: bool = False, batch_handler: BatchHandler | None = None,
                  executor: Callable[[Callable[[], None], int], None] | None = None) -> None:
        """Deliver every valid sample under ``key_expr`` to ``handler(kind, ids, msg)``.

        kinds: if given, samples of other kinds are skipped unread (neither received nor rejected);
        keys outside the contract are still rejected. Handlers must not mutate ``msg``.
        require_signed: accept only samples signed with this bus's key (the bus must have one);
        the handler gets the signer's session id as ``ids["sid"]``.
        Batches (``<p>/batch/<host>/telemetry``, ``<p>/batch/<host>/cmd``; docs/protocol.md): each item is
        handed over as the message it carries, with the kind and ids of its own key plus ``ids["host"]``;
        ``kinds`` then filters the items. ``batch_handler(items)``, when given, gets a batch's valid items at
        once, as a list of ``(kind, ids, msg)`` (a receiver that takes a lock per message takes it once a batch);
        single messages still go to ``handler``.
        executor: when given, Zenoh's thread only copies the sample's bytes and calls ``executor(work, nbytes)``
        with the rest of the work (checking, decoding, the handler) as a callable to run on a thread of the
        receiver's choosing and the sample's size (the real-time service runs it on its loop's thread, between
        its steps: :mod:`groundstation.service.inbox`).
        """
        verifier = self.verifier
        if require_signed and verifier is None:
            raise ValueError(f"{self.name}: require_signed needs a bus made with a bus key")

        def on_sample(sample: zenoh.Sample) -> None:
            # on Zenoh's thread: the key's kind and the filter (cheap: the classification is cached), so that a
            # sample of a kind this subscriber skips is neither copied nor queued; the rest in process()
            key = str(sample.key_expr)
            try:
                kind, ids = classify_kind_cached(self.keys, key)
            except ProtocolError as exc:
                self.stats.received += 1
                self.reject(key, exc.reason, str(exc))
                return
            batch = kind in BATCH_KINDS
            if kinds is not None and not (BATCH_KINDS[kind] & kinds if batch else kind in kinds):
                return
            payload = sample.payload.to_bytes()
            att = sample.attachment if require_signed else None
            att_bytes = att.to_bytes() if att is not None else None
            if executor is None:
                process(key, kind, ids, payload, att_bytes)
            else:
                executor(functools.partial(process, key, kind, ids, payload, att_bytes), len(payload))

        def process(key: str, kind: str, ids: dict[str, str], payload: bytes, att_bytes: bytes | None) -> None:
            prof = PROFILE.on
            if prof:
                t0 = perf_ns()
            batch = kind in BATCH_KINDS
            if not batch:
                self.stats.received += 1
            if require_signed:
                assert verifier is not None
                try:
                    sid = verifier.verify(key, payload, att_bytes)
                except ProtocolError as exc:
                    if batch:
                        self.stats.received += 1
                    self.reject(key, exc.reason, str(exc))
                    return
                ids = {**ids, "sid": sid}
            if batch:
                self._deliver_batch(kind, key, ids, payload, handler, kinds, t0 if prof else None, batch_handler)
                return
            try:
                msg = self._decode(kind, key, payload)
            except ProtocolError as exc:
                self.reject(key, exc.reason, str(exc))
                return
            if prof:
                t1 = perf_ns()
                PROFILE.add("decode", t1 - t0)
            try:
                handler(kind, ids, msg)
            except Exception:  # a handler bug must not kill Zenoh's thread
                self.stats.handler_errors += 1
                log.exception("%s: handler for %s failed", self.name, key)
            if prof:
                PROFILE.add("apply" if kind in ("cmd", "control") else "ingest", perf_ns() - t1)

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
