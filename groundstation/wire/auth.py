"""Message authentication of the bus: who may command the fleet. Pure (bytes in, bytes out).

An open Zenoh bus routes every key to every session that joins it, so anyone who can reach its
port can publish ``cmd``. A sender that holds the swarm's *bus key* (32 random bytes, made per
run, or read from a key file when the service and the drivers run in separate processes) signs
what it publishes; a receiver that holds the key accepts only signed samples.

Signature: the sample's Zenoh *attachment* (the payload, the JSON of the v1 schema, is unchanged)::

    gsauth1 <sid> <mac>

``sid``: the signing session's id (16 lower-case hex digits, random per session, so a restarted
service has a new one); ``mac``: lower-case hex HMAC-SHA256 over
``b"gsauth1\\n" + sid + b"\\n" + key_expr + b"\\n" + payload`` with the bus key. The key
expression is signed too, so a command for one agent cannot be replayed to another; replays of a
captured command to the same agent are stopped by the receiver's check that ``seq`` grows per
sender session (:class:`ReplayGuard`).

Stdlib only (``hmac``, ``hashlib``, ``secrets``): a vetted HMAC is all this needs.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import secrets
import stat
from dataclasses import dataclass, field
from pathlib import Path

from groundstation.wire.protocol import ProtocolError

SCHEME = b"gsauth1"
KEY_BYTES = 32
SID_RE = re.compile(rb"[0-9a-f]{16}")
MAC_RE = re.compile(rb"[0-9a-f]{64}")
MAX_ATTACHMENT = 128


class KeyFileError(ValueError):
    """A bus key file that cannot be used (says which file and why)."""


def new_key() -> bytes:
    """A fresh random bus key."""
    return secrets.token_bytes(KEY_BYTES)


def new_sid() -> str:
    """A fresh random session id (16 hex digits)."""
    return secrets.token_hex(8)


def write_key_file(path: str | Path, key: bytes | None = None) -> bytes:
    """Write a key file (hex, one line, mode 0600; refuses to overwrite). Returns the key."""
    p = Path(path)
    key = key if key is not None else new_key()
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"{p}: a bus key has {KEY_BYTES} bytes, got {len(key)}")
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(key.hex() + "\n")
    return key


def read_key_file(path: str | Path) -> bytes:
    """Read a key file written by :func:`write_key_file` (or ``groundstation keygen``).

    Refused: a missing file, a file others can read or write (group/other permission bits), and
    anything but 64 hex digits."""
    p = Path(path)
    try:
        st = p.stat()
        text = p.read_text(encoding="ascii").strip()
    except FileNotFoundError:
        raise KeyFileError(f"{p}: no such bus key file (make one with `groundstation keygen {p}`)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"{p}: cannot read the bus key file: {exc}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(f"{p}: the bus key file is readable or writable by others "
                           f"(mode {stat.S_IMODE(st.st_mode):o}); run `chmod 600 {p}`")
    if not re.fullmatch(f"[0-9a-fA-F]{{{2 * KEY_BYTES}}}", text):
        raise KeyFileError(f"{p}: a bus key file holds {2 * KEY_BYTES} hex digits on one line")
    return bytes.fromhex(text)


def _mac(key: bytes, sid: bytes, key_expr: str, payload: bytes) -> bytes:
    msg = b"".join((SCHEME, b"\n", sid, b"\n", key_expr.encode("utf-8"), b"\n", payload))
    return hmac.new(key, msg, hashlib.sha256).hexdigest().encode("ascii")


@dataclass(frozen=True)
class Signer:
    """Signs samples for one session: ``attachment(key_expr, payload)``."""

    key: bytes
    sid: str = field(default_factory=new_sid)

    def __post_init__(self) -> None:
        if len(self.key) != KEY_BYTES:
            raise ValueError(f"a bus key has {KEY_BYTES} bytes, got {len(self.key)}")
        if not SID_RE.fullmatch(self.sid.encode("ascii")):
            raise ValueError(f"sid must be 16 hex digits, got {self.sid!r}")

    def attachment(self, key_expr: str, payload: bytes) -> bytes:
        sid = self.sid.encode("ascii")
        return b" ".join((SCHEME, sid, _mac(self.key, sid, key_expr, payload)))


@dataclass(frozen=True)
class Verifier:
    """Checks the signature of received samples against the bus key."""

    key: bytes

    def verify(self, key_expr: str, payload: bytes, attachment: bytes | None) -> str:
        """The signing session's ``sid``; raises ProtocolError ``unsigned`` or ``bad_signature``."""
        if attachment is None or not attachment:
            raise ProtocolError("unsigned", f"{key_expr}: not signed with the bus key (no attachment): "
                                            "only the swarm's own sessions may publish this")
        if len(attachment) > MAX_ATTACHMENT:
            raise ProtocolError("bad_signature",
                                f"{key_expr}: attachment of {len(attachment)} bytes is not a signature")
        parts = attachment.split(b" ")
        if len(parts) != 3 or parts[0] != SCHEME or not SID_RE.fullmatch(parts[1]) or not MAC_RE.fullmatch(parts[2]):
            raise ProtocolError("bad_signature", f"{key_expr}: attachment is not a '{SCHEME.decode()} <sid> <mac>' "
                                                 "signature")
        if not hmac.compare_digest(_mac(self.key, parts[1], key_expr, payload), parts[2]):
            raise ProtocolError("bad_signature", f"{key_expr}: signature does not match (another bus key, or the "
                                                 "message was altered)")
        return parts[1].decode("ascii")


@dataclass
class ReplayGuard:
    """Per (sender session, key), accept only a ``seq`` larger than the last accepted one.

    Bounded: at most ``max_keys`` (sid, key) pairs are remembered (the oldest forgotten first);
    the senders that may sign are few, so this only matters against a flood."""

    max_keys: int = 4096
    _last: dict[tuple[str, str], int] = field(default_factory=dict)

    def check(self, sid: str, key_expr: str, seq: int) -> None:
        """Raises ProtocolError ``replayed`` for a seq at or below the last accepted one."""
        k = (sid, key_expr)
        last = self._last.get(k)
        if last is not None and seq <= last:
            raise ProtocolError("replayed", f"{key_expr}: seq {seq} from session {sid} is not newer than {last} "
                                            "(a replayed or reordered message)")
        if last is None and len(self._last) >= self.max_keys:
            self._last.pop(next(iter(self._last)))
        self._last[k] = seq
