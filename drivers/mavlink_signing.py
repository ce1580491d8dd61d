"""MAVLink 2 signing for the pymavlink link: the key from a file, refused frames counted by reason.

With the link option ``signing_key_file`` set, :class:`LinkSigning` turns on pymavlink's own signing
(``MAVLink.signing``: the SHA-256 signature of the MAVLink 2 spec, 48-bit timestamps in 10 µs units
since 2015-01-01, per-stream replay protection) on the link's two pymavlink objects: every frame we
send is signed, and every frame received must carry a valid signature. pymavlink turns a frame that
fails into a ``BAD_DATA`` message with the reason ``Invalid signature``; :meth:`LinkSigning.refused`
classifies it from its bytes and counts it:

- ``mavlink1``: a MAVLink 1 frame (magic 0xFE), which cannot carry a signature;
- ``unsigned``: a MAVLink 2 frame without the signed flag;
- ``bad signature``: signed, but with another key, or a timestamp not newer than the last one of
  its stream (a replay).

The first refusal of each reason from each address is logged (a warning naming them), and every
1000th after it.

The key file holds the 32-byte secret: either the 32 raw bytes, or 64 hexadecimal digits (one line).
MAVProxy's ``signing setup <passphrase>`` uses SHA-256 of the passphrase as the key, so the file for
a vehicle set up that way is ``sha256(passphrase)``. How to make one is in docs/drivers/mavlink-signing.md.

A new stream (a vehicle first heard) is accepted whatever its timestamp (the receiving side starts at
timestamp 0): a vehicle without GPS time may start far behind our clock, and on a ``udpin`` link we
cannot send it a signed frame (which would move its clock forward) before we have heard it. Replays
within a stream are refused as usual.
"""

from __future__ import annotations

import logging
import os
import stat
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from groundstation.drivers.base import DriverError

log = logging.getLogger("groundstation.drivers.mavlink_signing")

KEY_BYTES = 32
EPOCH_2015_UNIX_S = 1420070400
"""MAVLink signing timestamps count 10 µs units from 2015-01-01 00:00 UTC."""
REASONS = ("mavlink1", "unsigned", "bad signature")
_WHY = {"mavlink1": "a MAVLink 1 frame (it cannot be signed)",
        "unsigned": "an unsigned MAVLink 2 frame",
        "bad signature": "a frame signed with another key, or replayed (timestamp not newer than its stream's)"}


def load_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte key in ``path`` (32 raw bytes, or 64 hex digits). Raises DriverError naming the file."""
    p = Path(path).expanduser()
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise DriverError(f"signing_key_file {str(p)!r}: cannot read it ({exc.strerror or exc})") from None
    if len(data) != KEY_BYTES:
        text = data.strip()
        try:
            data = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            data = b""
        if len(data) != KEY_BYTES:
            raise DriverError(f"signing_key_file {str(p)!r}: expected {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex "
                              f"digits, got {len(text)} bytes that are neither")
    try:
        if p.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            log.warning("signing_key_file %s is readable by other users (chmod 600 it)", p)
    except OSError:
        pass
    return data


def timestamp_now(unix_s: float | None = None) -> int:
    """The MAVLink 2 signing timestamp of ``unix_s`` (now by default) [10 µs since 2015-01-01]."""
    t = time.time() if unix_s is None else unix_s
    return int(max(0.0, t - EPOCH_2015_UNIX_S) * 100_000)


def classify(frame: bytes | bytearray) -> str:
    """Why a frame that failed signing was refused: ``mavlink1``, ``unsigned`` or ``bad signature``."""
    if frame[:1] == bytes([mavlink.PROTOCOL_MARKER_V1]):
        return "mavlink1"
    if len(frame) > 2 and frame[2] & mavlink.MAVLINK_IFLAG_SIGNED:
        return "bad signature"
    return "unsigned"


class LinkSigning:
    """Signing of one link: ``apply`` it to the link's sending and receiving pymavlink objects."""

    def __init__(self, key: bytes, source: str = "", link_id: int = 0) -> None:
        if len(key) != KEY_BYTES:
            raise DriverError(f"a MAVLink 2 signing key is {KEY_BYTES} bytes, got {len(key)}")
        if not 0 <= link_id <= 255:
            raise DriverError(f"signing link_id must be in 0..255, got {link_id}")
        self.key = key
        self.source = source
        self.link_id = link_id
        self.refused_counts: dict[str, int] = dict.fromkeys(REASONS, 0)
        self._seen: set[tuple[str, object]] = set()

    @classmethod
    def from_file(cls, path: str) -> LinkSigning:
        return cls(load_key(path), source=path)

    def apply(self, tx: mavlink.MAVLink, rx: mavlink.MAVLink) -> None:
        """Sign everything ``tx`` packs (from the wall clock's timestamp on); ``rx`` refuses what is not signed."""
        tx.signing.secret_key, tx.signing.sign_outgoing, tx.signing.link_id = self.key, True, self.link_id
        tx.signing.timestamp = timestamp_now()
        rx.signing.secret_key, rx.signing.sign_outgoing = self.key, False
        rx.signing.allow_unsigned_callback = None
        rx.signing.timestamp = 0  # a new stream is accepted whatever its timestamp (module docstring)

    def refused(self, msg: mavlink.MAVLink_message, addr: object, where: str = "") -> bool:
        """True (and counted, maybe logged) when ``msg`` is a frame pymavlink refused for its signature."""
        if msg.get_type() != "BAD_DATA" or getattr(msg, "reason", "") != "Invalid signature":
            return False
        frame = bytes(msg.data)
        reason = classify(frame)
        self.refused_counts[reason] += 1
        n = self.refused_counts[reason]
        first = (reason, addr) not in self._seen
        if first or n % 1000 == 0:
            self._seen.add((reason, addr))
            log.warning("%s: refused %s from %s (%s; %d refused for this reason so far)", where or "MAVLink link",
                        _WHY[reason], addr, "signing is on", n)
        return True
