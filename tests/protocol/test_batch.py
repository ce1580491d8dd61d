"""Batches of v1 messages (issue 10, part 2; docs/protocol.md, Batches): each item of a batch is judged exactly
as the message it carries would be alone, a bad item is rejected alone, and the envelope has rules of its own."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_decoders_fuzz import FULL, fuzz, near_valid_payloads

from groundstation.wire.protocol import (
    MAX_BATCH_BYTES,
    MAX_BATCH_ITEMS,
    MAX_PAYLOAD_BYTES,
    ProtocolError,
    batch_item_kind,
    decode,
    decode_batch,
    encode,
    encode_batch,
    encode_message,
    prepare_batch,
)

ITEM_KEYS = {"odom": "agent/a1/odom", "range": "agent/a1/range/target", "status": "agent/a1/status",
             "cmd": "agent/a1/cmd", "estimate": "target/t1/estimate", "target_truth": "target/t1/truth",
             "vrange": "agent/a1/vrange/t1"}


def alone(kind: str, payload: bytes) -> Any:
    try:
        return decode(kind, payload)
    except ProtocolError as exc:
        return (exc.reason, exc.detail)


def in_batch(batch_kind: str, key: str, payload: bytes) -> Any:
    """The judgement of ``payload`` as the one item of a batch (None: the batch itself is rejected)."""
    data = b'{"v":1,"t":1.0,"seq":0,"items":[{"key":' + json.dumps(key).encode() + b',"msg":' + payload + b"}]}"
    try:
        _head, (entry,) = decode_batch(batch_kind, data)
    except ProtocolError:
        return None
    return entry.msg if entry.error is None else (entry.error.reason, entry.error.detail)


@pytest.mark.parametrize(("batch_kind", "kind"), [("telemetry_batch", "odom"), ("telemetry_batch", "range"),
                                                  ("telemetry_batch", "status"), ("cmd_batch", "cmd"),
                                                  ("estimate_batch", "estimate"), ("estimate_batch", "target_truth"),
                                                  ("estimate_batch", "vrange")])
@fuzz(80)
@given(data=st.data())
def test_an_item_is_judged_as_the_message_alone(batch_kind: str, kind: str, data: st.DataObject) -> None:
    payload = data.draw(near_valid_payloads(kind))
    got = in_batch(batch_kind, ITEM_KEYS[kind], payload)
    if got is None:  # the item is not JSON, or not UTF-8, or holds NaN: so is the whole batch
        assert isinstance(alone(kind, payload), tuple)
        return
    assert got == alone(kind, payload)


@pytest.mark.parametrize(("batch_kind", "kind"), [("telemetry_batch", "odom"), ("telemetry_batch", "range"),
                                                  ("cmd_batch", "cmd"), ("estimate_batch", "estimate")])
@fuzz(60)
@given(data=st.data())
def test_items_of_one_kind_are_each_judged_as_alone(batch_kind: str, kind: str, data: st.DataObject) -> None:
    """Several items of one kind in a batch (validated together, one by one only when that fails): each is
    judged as it would be alone, whichever of its neighbours is bad."""
    payloads = data.draw(st.lists(near_valid_payloads(kind), min_size=2, max_size=5))
    items = b",".join(b'{"key":' + json.dumps(ITEM_KEYS[kind]).encode() + b',"msg":' + p + b"}" for p in payloads)
    try:
        _head, entries = decode_batch(batch_kind, b'{"v":1,"t":1.0,"seq":0,"items":[' + items + b"]}")
    except ProtocolError:  # one item is not JSON, or not UTF-8, or holds NaN: so is the whole batch
        assert any(isinstance(alone(kind, p), tuple) for p in payloads)
        return
    got = [e.msg if e.error is None else (e.error.reason, e.error.detail) for e in entries]
    assert got == [alone(kind, p) for p in payloads]


@pytest.mark.parametrize(("batch_kind", "key", "reason"), [
    ("telemetry_batch", "agent/a1/cmd", "bad_key"),
    ("telemetry_batch", "agent/a1/vrange/t", "bad_key"),
    ("telemetry_batch", "clock", "bad_key"),
    ("cmd_batch", "agent/a1/odom", "bad_key"),
    ("cmd_batch", "target/t1/estimate", "bad_key"),
    ("estimate_batch", "agent/a1/cmd", "bad_key"),
    ("estimate_batch", "agent/a1/range/t1", "bad_key"),
    ("estimate_batch", "sim/truth", "bad_key"),
    ("telemetry_batch", "agent/a 1/odom", "bad_id"),
    ("telemetry_batch", "agent/a1/range/t*", "bad_id"),
    ("telemetry_batch", "/agent/a1/odom", "bad_key"),
    ("telemetry_batch", "gs/agent/a1/odom", "bad_key"),
    ("telemetry_batch", "agent/a1/frobnicate", "bad_key"),
])
def test_item_keys(batch_kind: str, key: str, reason: str) -> None:
    with pytest.raises(ProtocolError) as info:
        batch_item_kind(batch_kind, key)
    assert info.value.reason == reason
    msg = FULL[{"cmd_batch": "cmd", "estimate_batch": "estimate"}.get(batch_kind, "odom")]
    got = in_batch(batch_kind, key, json.dumps(msg).encode())
    assert got is not None and got[0] == reason


def test_bad_items_are_rejected_alone() -> None:
    items = [("agent/a1/odom", "odom", FULL["odom"]), ("agent/a2/odom", "odom", FULL["odom"])]
    data, _b = encode_batch("telemetry_batch", 2.0, 5, items)
    data = data.replace(b'"agent/a2/odom","msg":{"v":1,"t":12.5', b'"agent/a2/odom","msg":{"v":1,"t":"x"', 1)
    head, entries = decode_batch("telemetry_batch", data)
    assert head == {"v": 1, "t": 2.0, "seq": 5}
    assert entries[0].error is None and entries[0].ids == {"agent": "a1"} and entries[0].kind == "odom"
    assert entries[1].error is not None and entries[1].error.reason == "bad_type" and entries[1].msg is None
    with pytest.raises(ProtocolError) as info:  # decode() is strict: the first bad item
        decode("telemetry_batch", data)
    assert info.value.reason == "bad_type"


@pytest.mark.parametrize(("payload", "reason"), [
    (b'{"v":1,"t":1.0,"seq":0}', "missing_field"),
    (b'{"v":2,"t":1.0,"seq":0,"items":[]}', "bad_version"),
    (b'{"v":1,"t":"1","seq":0,"items":[]}', "bad_type"),
    (b'{"v":1,"t":1.0,"seq":0,"items":{}}', "bad_type"),
    (b'{"v":1,"t":1.0,"seq":0,"items":[' + b'{"key":"agent/a1/odom","msg":NaN}' + b"]}", "not_finite"),
    (b'[1]', "not_object"),
    (b'{"v":1,', "not_json"),
    (b'\xff', "not_utf8"),
    (b" " * (MAX_BATCH_BYTES + 1), "too_large"),
])
def test_a_bad_envelope_rejects_the_batch(payload: bytes, reason: str) -> None:
    with pytest.raises(ProtocolError) as info:
        decode_batch("telemetry_batch", payload)
    assert info.value.reason == reason


def test_items_that_are_not_items() -> None:
    odom = FULL["odom"]
    _head, entries = decode_batch("telemetry_batch", json.dumps({"v": 1, "t": 1.0, "seq": 0, "items": [
        1, {"key": "agent/a1/odom"}, {"key": "agent/a1/odom", "msg": odom, "x": 1},
        {"key": "agent/a2/odom", "msg": odom}]}).encode())
    assert [e.error.reason if e.error else None for e in entries] == ["bad_type", "bad_type", "bad_type", None]
    assert entries[3].ids == {"agent": "a2"}


def test_encode_batch_validates_each_item_once_and_round_trips() -> None:
    items = [("agent/a1/odom", "odom", FULL["odom"]), ("agent/a1/range/target", "range", FULL["range"]),
             ("agent/a2/status", "status", FULL["status"])]
    data, batch = encode_batch("telemetry_batch", 2.0, 5, items)
    back = decode("telemetry_batch", data)
    assert back == batch.as_dict() == {"v": 1, "t": 2.0, "seq": 5, "items": [
        {"key": k, "msg": decode(kind, encode(kind, m))} for k, kind, m in items]}
    assert encode("telemetry_batch", back) == data  # as a dict too
    pre = [(k, kind, *encode_message(kind, m)) for k, kind, m in items]
    assert prepare_batch("telemetry_batch", 2.0, 5, pre).data == data
    bad = dict(FULL["range"], range_m=-1.0)
    with pytest.raises(ProtocolError) as info:
        encode_batch("telemetry_batch", 2.0, 6, [*items, ("agent/a3/range/target", "range", bad)])
    assert info.value.reason == "out_of_range" and "items'[3]" in info.value.detail
    with pytest.raises(ProtocolError) as info:
        encode_batch("telemetry_batch", 2.0, 6, [("agent/a1/odom", "range", FULL["range"])])
    assert info.value.reason == "bad_key"


def _one_by_one(batch_kind: str, items: list[tuple[str, str, Any]]) -> Any:
    """encode_batch as it was before items of one kind were validated together: each item alone, in order."""
    done = []
    try:
        for i, (key, kind, msg) in enumerate(items):
            try:
                k = batch_item_kind(batch_kind, key)[0]
                if k != kind:
                    raise ProtocolError("bad_key", f"item key {key!r} is a key of {k}, not of {kind}")
                done.append((key, kind, *encode_message(kind, msg)))
            except ProtocolError as exc:
                raise ProtocolError(exc.reason, f"field 'items'[{i}] ({key!r}): {exc.detail}") from None
        return prepare_batch(batch_kind, 1.0, 0, done).data
    except ProtocolError as exc:
        return (exc.reason, exc.detail)


def _together(batch_kind: str, items: list[tuple[str, str, Any]]) -> Any:
    try:
        return encode_batch(batch_kind, 1.0, 0, items)[0]
    except ProtocolError as exc:
        return (exc.reason, exc.detail)


@pytest.mark.parametrize(("batch_kind", "kinds"), [("telemetry_batch", ("odom", "range", "status")),
                                                   ("cmd_batch", ("cmd",)),
                                                   ("estimate_batch", ("estimate", "target_truth", "vrange"))])
@fuzz(60)
@given(data=st.data())
def test_encode_batch_of_dicts_judges_as_item_by_item(batch_kind: str, kinds: tuple[str, ...],
                                                      data: st.DataObject) -> None:
    """Items of one kind validated together give the bytes (or the error, naming the same item) that validating
    them one by one gave: near-valid messages as dicts, mixed kinds, some on keys of another kind."""
    n = data.draw(st.integers(1, 6))
    items: list[tuple[str, str, Any]] = []
    for i in range(n):
        kind = data.draw(st.sampled_from(kinds))
        if data.draw(st.integers(0, 3)) == 0:
            msg: Any = dict(FULL[kind])
        else:
            try:
                msg = json.loads(data.draw(near_valid_payloads(kind)))
            except ValueError:
                msg = dict(FULL[kind])
        key = ITEM_KEYS[kind].replace("a1", f"a{i}")
        if data.draw(st.integers(0, 9)) == 0:
            key = ITEM_KEYS[data.draw(st.sampled_from(sorted(ITEM_KEYS)))]
        items.append((key, kind, msg))
    assert _together(batch_kind, items) == _one_by_one(batch_kind, items)


@pytest.mark.parametrize("case", ["key_of_another_kind", "item_too_large", "one_bad_item", "all_good"])
def test_encode_batch_of_dicts_judges_as_item_by_item_in_the_edge_cases(case: str) -> None:
    items: list[tuple[str, str, Any]] = [("agent/a1/odom", "odom", dict(FULL["odom"])),
                                         ("agent/a1/range/target", "range", dict(FULL["range"])),
                                         ("agent/a2/odom", "odom", dict(FULL["odom"], x=3.0))]
    if case == "key_of_another_kind":
        items.insert(1, ("agent/a3/status", "odom", dict(FULL["odom"])))
    elif case == "item_too_large":
        items = [("target/t1/estimate", "estimate", dict(FULL["estimate"], agents=[f"a{i:060d}" for i in range(300)]))]
    elif case == "one_bad_item":
        items.append(("agent/a3/odom", "odom", dict(FULL["odom"], z=math.nan)))
    batch_kind = "estimate_batch" if case == "item_too_large" else "telemetry_batch"
    got = _together(batch_kind, items)
    assert got == _one_by_one(batch_kind, items)
    assert isinstance(got, bytes) == (case == "all_good"), got


def test_limits() -> None:
    big = dict(FULL["status"], detail="x" * 256)
    n = MAX_PAYLOAD_BYTES // 100 * 2  # well past 16 KiB in all: a batch may be larger than one v1 message
    data, _b = encode_batch("telemetry_batch", 1.0, 0, [(f"agent/a{i}/status", "status", big) for i in range(n)])
    assert MAX_PAYLOAD_BYTES < len(data) <= MAX_BATCH_BYTES
    assert len(decode("telemetry_batch", data)["items"]) == n
    with pytest.raises(ProtocolError) as info:
        encode_batch("telemetry_batch", 1.0, 0, [("agent/a1/odom", "odom", FULL["odom"])] * (MAX_BATCH_ITEMS + 1))
    assert info.value.reason == "out_of_range"
    with pytest.raises(ProtocolError) as info:  # beyond the batch limit
        encode_batch("telemetry_batch", 1.0, 0, [(f"agent/a{i}/status", "status", big) for i in range(MAX_BATCH_ITEMS)])
    assert info.value.reason == "too_large"
