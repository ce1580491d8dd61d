"""The typed structs of ``groundstation/wire/schema.py`` are the one definition of the v1 payloads (issue 10).

* ``docs/protocol.schema.json`` is exactly what the structs generate (regenerate:
  ``python -m groundstation.wire.schema docs/protocol.schema.json``).
* The field checks (``protocol.SCHEMAS``) built from the structs are those of the hand-written contract:
  same fields, same order, same required flags.
* The new decoder judges every payload as the frozen hand-written one did
  (``tests/protocol/legacy_protocol_v1.py``): the same dict when accepted, the same reason *and message*
  when rejected, on generated near-valid payloads of every kind and on the edge cases where msgspec and
  the standard library's JSON differ (duplicate keys, lone surrogates, deep nesting, huge integers).
* Encoding: the same rejections; what is accepted reads back as the same JSON.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import legacy_protocol_v1 as legacy
import msgspec
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_decoders_fuzz import FULL, fuzz, near_valid_payloads, valid_messages

from groundstation.wire import protocol, schema

DOC_SCHEMA = Path(__file__).resolve().parents[2] / "docs" / "protocol.schema.json"
KINDS = sorted(legacy.SCHEMAS)


def outcome(decoder: Any, kind: str, payload: bytes) -> Any:
    try:
        return ("ok", decoder(kind, payload))
    except legacy.ProtocolError as exc:
        return ("rejected", exc.reason, exc.detail)
    except protocol.ProtocolError as exc:
        return ("rejected", exc.reason, exc.detail)


def same_judgement(kind: str, payload: bytes) -> None:
    old, new = outcome(legacy.decode, kind, payload), outcome(protocol.decode, kind, payload)
    assert new == old, (kind, payload[:200])
    if new[0] == "ok":  # and the same types: numbers as float, integers as int
        assert [type(v) for v in new[1].values()] == [type(old[1][k]) for k in new[1]]


def test_the_committed_json_schema_is_the_structs() -> None:
    assert DOC_SCHEMA.read_text(encoding="utf-8") == schema.json_schema_text(), (
        "docs/protocol.schema.json drifted from groundstation/wire/schema.py: run "
        "`python -m groundstation.wire.schema docs/protocol.schema.json`")
    doc = json.loads(DOC_SCHEMA.read_text(encoding="utf-8"))
    assert set(doc["kinds"]) == set(schema.STRUCTS) == set(legacy.SCHEMAS) | set(protocol.BATCH_KINDS)
    for kind in legacy.SCHEMAS:
        d = doc["$defs"][schema.STRUCTS[kind].__name__]
        required = [n for n, (_c, req) in legacy.SCHEMAS[kind].items() if req]
        assert sorted(d["required"]) == sorted(required), kind
        assert list(d["properties"]) == sorted(legacy.SCHEMAS[kind]), kind


def test_protocol_md_links_the_schema() -> None:
    text = (DOC_SCHEMA.parent / "protocol.md").read_text(encoding="utf-8")
    assert "(protocol.schema.json)" in text


@pytest.mark.parametrize("kind", KINDS)
def test_the_derived_checks_are_the_contracts(kind: str) -> None:
    new, old = protocol.SCHEMAS[kind], legacy.SCHEMAS[kind]
    assert list(new) == list(old)
    assert [req for _c, req in new.values()] == [req for _c, req in old.values()]


@pytest.mark.parametrize("kind", KINDS)
@fuzz(150)
@given(data=st.data())
def test_near_valid_payloads_are_judged_as_before(kind: str, data: st.DataObject) -> None:
    same_judgement(kind, data.draw(near_valid_payloads(kind)))


@pytest.mark.parametrize("kind", KINDS)
@fuzz(40)
@given(data=st.data())
def test_valid_messages_decode_as_before(kind: str, data: st.DataObject) -> None:
    msg = data.draw(valid_messages(kind))
    same_judgement(kind, json.dumps(msg).encode())
    assert protocol.validate(kind, msg) == legacy.validate(kind, msg)
    assert json.loads(protocol.encode(kind, msg)) == json.loads(legacy.encode(kind, msg))


BASE = b'{"v":1,"t":12.5,"seq":3,"range_m":2.5,"sigma_m":0.05'
EDGES = [
    BASE + b',"range_m":"a"}',  # duplicate keys: the last one counts
    b'{"v":1,"t":12.5,"seq":3,"range_m":"a","sigma_m":0.05,"range_m":2.5}',
    BASE + b',"range_m":3}',
    BASE + b',"x":"\\ud800"}',  # a lone surrogate, escaped: valid JSON for the standard library
    BASE + b',"x":"\xed\xa0\x80"}',  # and as raw bytes: not UTF-8
    BASE + b',"x":"\xc3"}',
    BASE + b',"x":1' + b"0" * 5000 + b"}",  # an integer the standard library refuses (int_max_str_digits)
    BASE + b',"x":1' + b"0" * 400 + b"}",
    BASE + b',"x":1e999}',
    BASE + b',"x":-1e999}',
    BASE + b',"x":NaN}',
    BASE + b',"x":Infinity}',
    BASE + b',"x":-Infinity}',
    BASE + b',"tick":1e2}',
    BASE + b',"tick":100.0}',
    BASE + b',"tick":-0}',
    BASE + b',"tick":' + str(2**53 + 1).encode() + b"}",
    BASE + b',"tick":' + str(2**64).encode() + b"}",
    BASE + b',"seq":' + str(2**63).encode() + b"}",
    BASE.replace(b'"v":1', b'"v":1.0') + b"}",
    BASE.replace(b'"v":1', b'"v":true') + b"}",
    BASE.replace(b'"range_m":2.5', b'"range_m":-0.0') + b"}",
    BASE.replace(b'"range_m":2.5', b'"range_m":5e-324') + b"}",
    BASE + b"} ",
    b" \n" + BASE + b"}\n",
    BASE + b"}\x00",
    b"\xef\xbb\xbf" + BASE + b"}",  # a UTF-8 byte order mark
    BASE + b',"\\u0076":2}',  # an escaped key: "v" again
    BASE.replace(b'"v":1', b'"\\u0076":1') + b"}",
    BASE + b"," + b'"x":' + b"[" * 100 + b"]" * 100 + b"}",
    *[BASE + b',"x":' + b"[" * n + b"]" * n + b"}" for n in (200, 255, 256, 300, 900, 990, 1000, 1100, 5000)],
    *[BASE + b',"x":' + b'{"a":' * n + b"1" + b"}" * n + b"}" for n in (200, 990, 1000, 5000)],
    b"[" * 300 + b"]" * 300,
    b"{}",
    b"[]",
    b"",
]


@pytest.mark.parametrize("payload", EDGES, ids=[f"edge{i}" for i in range(len(EDGES))])
def test_edge_cases_are_judged_as_before(payload: bytes) -> None:
    same_judgement("range", payload)


def test_huge_messages_are_judged_as_before() -> None:
    truth = dict(FULL["truth"])
    truth["agents"] = {f"a{i}": {"x": 1.0 * i, "y": -2.0, "z": 1.0} for i in range(200)}
    same_judgement("truth", json.dumps(truth).encode())
    truth["agents"]["a7"]["y"] = float("nan")
    same_judgement("truth", json.dumps(truth).encode())
    truth["agents"]["a7"] = {"x": 1.0, "y": 2.0}
    same_judgement("truth", json.dumps(truth).encode())
    clock = dict(FULL["clock"])
    clock["agents"] = [f"a{i}" for i in range(1025)]
    same_judgement("clock", json.dumps(clock).encode())


@pytest.mark.parametrize("kind", KINDS)
def test_encode_refuses_what_it_refused(kind: str) -> None:
    """Each field given a value of the wrong type, out of range or not finite: the same ProtocolError."""
    for name in legacy.SCHEMAS[kind]:
        for wrong in (math.nan, math.inf, -1e300, "x" * 600, True, None, [1], {"a": 1}, 2**64, -1):
            msg = dict(FULL[kind])
            msg[name] = wrong
            try:
                old: Any = ("ok", json.loads(legacy.encode(kind, msg)))
            except legacy.ProtocolError as exc:
                old = (exc.reason, exc.detail)
            try:
                new: Any = ("ok", json.loads(protocol.encode(kind, msg)))
            except protocol.ProtocolError as exc:
                new = (exc.reason, exc.detail)
            assert new == old, (kind, name, wrong)


def test_typed_messages_encode_like_dicts() -> None:
    cmd = schema.Cmd(v=1, t=3.0, seq=30, mode="velocity", vx=5.0, vy=-1.607, vz=0.0, yaw=-0.705, ttl_s=0.25, tick=30)
    as_dict = {"v": 1, "t": 3.0, "seq": 30, "mode": "velocity", "vx": 5.0, "vy": -1.607, "vz": 0.0, "yaw": -0.705,
               "ttl_s": 0.25, "tick": 30}
    assert protocol.encode("cmd", cmd) == protocol.encode("cmd", as_dict)
    assert protocol.decode("cmd", protocol.encode("cmd", cmd)) == as_dict == protocol.validate("cmd", cmd)
    # a struct's constructor checks no constraint: encoding does, as for a dict
    for bad, reason in ((schema.Cmd(v=1, t=3.0, seq=0, mode="velocity", vx=math.nan, vy=0.0, vz=0.0, yaw=None,
                                    ttl_s=0.25), "not_finite"),
                        (msgspec.structs.replace(cmd, ttl_s=0.0), "out_of_range"),
                        (msgspec.structs.replace(cmd, mode="fly"), "bad_value")):
        with pytest.raises(protocol.ProtocolError) as info:
            protocol.encode("cmd", bad)
        assert info.value.reason == reason


def test_numpy_floats_are_accepted_as_before() -> None:
    np = pytest.importorskip("numpy")
    msg = dict(FULL["range"], range_m=np.float64(2.5))
    assert protocol.validate("range", msg) == legacy.validate("range", msg)
    assert json.loads(protocol.encode("range", msg)) == json.loads(legacy.encode("range", msg))
    msg = dict(FULL["range"], range_m=np.float32(2.5))  # not a float: refused, as before
    with pytest.raises(protocol.ProtocolError) as info:
        protocol.validate("range", msg)
    assert info.value.reason == "bad_type"
