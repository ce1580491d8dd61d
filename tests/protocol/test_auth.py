"""The bus signature (groundstation/wire/auth.py): bytes in, bytes out, no sockets."""

from __future__ import annotations

import os

import pytest

from groundstation.wire.auth import (
    KeyFileError,
    ReplayGuard,
    Signer,
    Verifier,
    new_key,
    read_key_file,
    write_key_file,
)
from groundstation.wire.protocol import ProtocolError

KEY = bytes(range(32))
PAYLOAD = b'{"v":1,"t":1.0,"seq":3,"mode":"velocity","vx":1.0,"vy":0.0,"vz":0.0,"yaw":null,"ttl_s":0.25}'


def test_a_signature_verifies_and_names_its_session() -> None:
    s = Signer(KEY, sid="0123456789abcdef")
    att = s.attachment("gs/agent/a1/cmd", PAYLOAD)
    assert att.startswith(b"gsauth1 0123456789abcdef ")
    assert Verifier(KEY).verify("gs/agent/a1/cmd", PAYLOAD, att) == "0123456789abcdef"


@pytest.mark.parametrize("what", ["payload", "key", "sid", "mac", "other key"])
def test_any_change_breaks_the_signature(what: str) -> None:
    att = Signer(KEY, sid="0123456789abcdef").attachment("gs/agent/a1/cmd", PAYLOAD)
    key_expr, payload, verifier = "gs/agent/a1/cmd", PAYLOAD, Verifier(KEY)
    if what == "payload":
        payload = PAYLOAD.replace(b'"vx":1.0', b'"vx":4.0')
    elif what == "key":
        key_expr = "gs/agent/a2/cmd"
    elif what == "sid":
        att = att.replace(b"0123456789abcdef", b"fedcba9876543210")
    elif what == "mac":
        att = att[:-1] + (b"0" if att[-1:] != b"0" else b"1")
    else:
        verifier = Verifier(new_key())
    with pytest.raises(ProtocolError) as exc:
        verifier.verify(key_expr, payload, att)
    assert exc.value.reason == "bad_signature"


@pytest.mark.parametrize("att", [None, b"", b"gsauth1", b"gsauth1 x y", b"gsauth2 0123456789abcdef " + b"0" * 64,
                                 b"A" * 1000])
def test_unsigned_or_malformed_attachments(att: bytes | None) -> None:
    with pytest.raises(ProtocolError) as exc:
        Verifier(KEY).verify("gs/agent/a1/cmd", PAYLOAD, att)
    assert exc.value.reason in ("unsigned", "bad_signature")
    assert "gs/agent/a1/cmd" in str(exc.value)


def test_replay_guard_accepts_only_newer_seq_per_session_and_key() -> None:
    g = ReplayGuard(max_keys=2)
    g.check("s1", "k", 1)
    g.check("s1", "k", 2)
    with pytest.raises(ProtocolError, match="not newer") as exc:
        g.check("s1", "k", 2)
    assert exc.value.reason == "replayed"
    g.check("s2", "k", 0)  # another session has its own sequence
    g.check("s1", "k2", 0)  # bounded: the oldest pair is forgotten
    assert len(g._last) == 2


def test_key_files(tmp_path) -> None:
    p = tmp_path / "bus.key"
    key = write_key_file(p)
    assert len(key) == 32 and read_key_file(p) == key
    assert (os.stat(p).st_mode & 0o777) == 0o600
    with pytest.raises(FileExistsError):
        write_key_file(p)
    os.chmod(p, 0o644)
    with pytest.raises(KeyFileError, match="chmod 600"):
        read_key_file(p)
    with pytest.raises(KeyFileError, match="no such bus key file"):
        read_key_file(tmp_path / "missing.key")
    bad = tmp_path / "bad.key"
    bad.write_text("not hex\n")
    os.chmod(bad, 0o600)
    with pytest.raises(KeyFileError, match="64 hex digits"):
        read_key_file(bad)
