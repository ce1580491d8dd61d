"""Tests of the bus contract v1, ``groundstation/wire/protocol.py``: keys, validation, encode/decode."""

from __future__ import annotations

import copy
import json
from typing import Any

import pytest

from groundstation.wire.protocol import (
    MAX_PAYLOAD_BYTES,
    SCHEMA_VERSION,
    SCHEMAS,
    Keys,
    ProtocolError,
    check_id,
    classify_kind_cached,
    decode,
    encode,
    validate,
)

COMMON: dict[str, Any] = {"v": 1, "t": 12.5, "seq": 3}

SAMPLES: dict[str, dict[str, Any]] = {
    "odom": {
        **COMMON,
        "x": 1.0, "y": -2.0, "z": 1.5, "yaw": 0.25, "vx": 0.1, "vy": -0.2, "vz": 0.0,
        "frame": "world", "tick": 7,
    },
    "range": {**COMMON, "range_m": 2.5, "sigma_m": 0.05, "tick": 7},
    "status": {
        **COMMON,
        "armed": True, "flying": False, "battery_pct": 87.5, "mode": "GUIDED", "link_ok": True,
        "holding": False, "target": "target", "detail": "all good",
    },
    "cmd": {
        **COMMON,
        "mode": "velocity", "vx": 0.5, "vy": -0.5, "vz": 0.0, "yaw": 1.0, "ttl_s": 0.25, "tick": 7,
    },
    "estimate": {
        **COMMON,
        "x": 0.3, "y": -0.4, "cov": [[0.1, 0.01], [0.01, 0.2]], "min_info_eig": 0.25, "health": "ok",
        "agents": ["a1", "a2"], "tick": 7, "estimator": "tpe",
    },
    "clock": {**COMMON, "tick": 7, "dt_s": 0.1, "agents": ["a1", "a2"]},
    "tick_done": {**COMMON, "tick": 7},
    "truth": {
        **COMMON,
        "tick": 7,
        "targets": {"target": {"x": 0.5, "y": 0.25}},
        "agents": {"a1": {"x": 0.0, "y": 1.2, "z": 1.0}, "a2": {"x": 0.0, "y": 2.4, "z": 1.0}},
        "jumped": ["target"],
    },
    "event": {**COMMON, "level": "warning", "source": "service", "text": "agent a3 left", "tick": 7},
    "vrange": {**COMMON, "range_m": 2.5, "sigma_m": 0.05, "virtual": True, "tick": 7},
    "target_truth": {**COMMON, "tick": 7, "x": 0.5, "y": 0.25, "jumped": False, "virtual": True,
                     "last_jump_tick": 3},
    "control": {**COMMON, "id": "3b53e3ad", "action": "hold", "agents": ["a1"], "reason": "wind"},
    "control_ack": {**COMMON, "id": "3b53e3ad", "action": "hold", "source": "drivers", "ok": True,
                    "agents": ["a1"], "detail": "hold: a1"},
}
SAMPLES["telemetry_batch"] = {**COMMON, "items": [{"key": "agent/a1/odom", "msg": SAMPLES["odom"]},
                                                 {"key": "agent/a1/range/target", "msg": SAMPLES["range"]}]}
SAMPLES["cmd_batch"] = {**COMMON, "items": [{"key": "agent/a1/cmd", "msg": SAMPLES["cmd"]}]}
SAMPLES["estimate_batch"] = {**COMMON, "items": [{"key": "target/target/estimate", "msg": SAMPLES["estimate"]}]}

KINDS = sorted(SCHEMAS)


def sample(kind: str) -> dict[str, Any]:
    return copy.deepcopy(SAMPLES[kind])


def raw(msg: dict[str, Any]) -> bytes:
    return json.dumps(msg).encode("utf-8")


def reason_of(kind: str, payload: bytes) -> str:
    with pytest.raises(ProtocolError) as info:
        decode(kind, payload)
    assert str(info.value).startswith(info.value.reason + ":")
    return info.value.reason


def required_fields(kind: str) -> list[str]:
    return [name for name, (_check, required) in SCHEMAS[kind].items() if required]


def number_fields(kind: str) -> list[str]:
    s = SAMPLES[kind]
    return [n for n in SCHEMAS[kind] if isinstance(s.get(n), float)]


def integer_fields(kind: str) -> list[str]:
    s = SAMPLES[kind]
    return [n for n in SCHEMAS[kind] if isinstance(s.get(n), int) and not isinstance(s.get(n), bool)]


# --------------------------------------------------------------------------- round trip


def test_every_kind_has_a_sample() -> None:
    assert set(SAMPLES) == set(SCHEMAS)
    for kind in KINDS:
        # every required field is in the sample, and the sample uses only fields of the schema
        assert set(required_fields(kind)) <= set(SAMPLES[kind]) <= set(SCHEMAS[kind]), kind


@pytest.mark.parametrize("kind", KINDS)
def test_round_trip(kind: str) -> None:
    msg = sample(kind)
    data = encode(kind, msg)
    assert isinstance(data, bytes)
    assert len(data) <= MAX_PAYLOAD_BYTES
    back = decode(kind, data)
    assert back == msg
    assert back == validate(kind, msg)
    # and once more: encoding is stable
    assert encode(kind, back) == data
    assert json.loads(data)["v"] == SCHEMA_VERSION


@pytest.mark.parametrize("kind", KINDS)
def test_optional_fields_may_be_left_out(kind: str) -> None:
    msg = {n: v for n, v in sample(kind).items() if n in required_fields(kind)}
    assert decode(kind, encode(kind, msg)) == msg


def test_numbers_come_back_as_float_and_integers_stay_int() -> None:
    msg = sample("range")
    msg["range_m"] = 3
    msg["t"] = 0
    out = validate("range", msg)
    assert out["range_m"] == 3.0 and isinstance(out["range_m"], float)
    assert isinstance(out["t"], float)
    assert isinstance(out["seq"], int) and isinstance(out["tick"], int)


def test_nullable_fields() -> None:
    cmd = sample("cmd")
    cmd["yaw"] = None
    assert decode("cmd", encode("cmd", cmd))["yaw"] is None
    status = sample("status")
    status["battery_pct"] = None
    status["target"] = None
    out = decode("status", encode("status", status))
    assert out["battery_pct"] is None and out["target"] is None


@pytest.mark.parametrize("kind", KINDS)
def test_extra_unknown_fields_are_dropped(kind: str) -> None:
    msg = sample(kind)
    msg["future_field"] = {"nested": [1, 2, 3]}
    msg["zz"] = "x"
    out = decode(kind, raw(msg))
    assert "future_field" not in out and "zz" not in out
    assert out == validate(kind, sample(kind))
    assert b"future_field" not in encode(kind, msg)


# --------------------------------------------------------------------------- non-finite numbers


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
@pytest.mark.parametrize(("kind", "field"), [("range", "range_m"), ("odom", "x"), ("cmd", "vx"), ("range", "t")])
def test_non_finite_literals_rejected(literal: str, kind: str, field: str) -> None:
    msg = sample(kind)
    msg[field] = "__HERE__"
    payload = raw(msg).replace(b'"__HERE__"', literal.encode())
    assert literal.encode() in payload
    assert reason_of(kind, payload) == "not_finite"


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_literal_anywhere_is_rejected(literal: str) -> None:
    # in a matrix entry and in an extra field that would otherwise be dropped
    msg = sample("estimate")
    msg["cov"] = [[0.1, "__HERE__"], [0.0, 0.2]]
    assert reason_of("estimate", raw(msg).replace(b'"__HERE__"', literal.encode())) == "not_finite"
    msg = sample("range")
    msg["extra"] = "__HERE__"
    assert reason_of("range", raw(msg).replace(b'"__HERE__"', literal.encode())) == "not_finite"


def test_overflowing_float_literal_is_not_finite() -> None:
    payload = raw(sample("range")).replace(b'"range_m": 2.5', b'"range_m": 1e999')
    assert b"1e999" in payload
    assert reason_of("range", payload) == "not_finite"


def test_huge_integer_literal_is_a_protocol_error() -> None:
    payload = raw(sample("range")).replace(b'"range_m": 2.5', b'"range_m": 1' + b"0" * 400)
    with pytest.raises(ProtocolError) as info:
        decode("range", payload)
    assert info.value.reason in ("out_of_range", "not_finite")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_encode_refuses_non_finite(value: float) -> None:
    msg = sample("odom")
    msg["vx"] = value
    with pytest.raises(ProtocolError) as info:
        encode("odom", msg)
    assert info.value.reason == "not_finite"


# --------------------------------------------------------------------------- types and fields


@pytest.mark.parametrize("kind", KINDS)
def test_string_or_bool_for_a_number_is_bad_type(kind: str) -> None:
    fields = number_fields(kind)
    assert fields
    for name in fields:
        for wrong in ("1.0", True, False, [1.0], {"x": 1.0}):
            msg = sample(kind)
            msg[name] = wrong
            assert reason_of(kind, raw(msg)) == "bad_type", (name, wrong)


@pytest.mark.parametrize("kind", KINDS)
def test_wrong_type_for_an_integer_is_bad_type(kind: str) -> None:
    for name in integer_fields(kind):
        if name == "v":
            continue
        for wrong in (1.5, "7", True):
            msg = sample(kind)
            msg[name] = wrong
            assert reason_of(kind, raw(msg)) == "bad_type", (name, wrong)


@pytest.mark.parametrize(
    ("kind", "field", "wrong"),
    [
        ("status", "armed", 1),
        ("status", "link_ok", "true"),
        ("status", "mode", 5),
        ("event", "text", None),
        ("estimate", "cov", [[1.0, 0.0]]),
        ("estimate", "cov", [[1.0, 0.0], [0.0, "x"]]),
        ("estimate", "agents", "a1"),
        ("truth", "targets", [1, 2]),
        ("truth", "targets", {"target": [0.0, 0.0]}),
        ("clock", "agents", {"a1": 1}),
    ],
)
def test_other_wrong_types(kind: str, field: str, wrong: Any) -> None:
    msg = sample(kind)
    msg[field] = wrong
    assert reason_of(kind, raw(msg)) == "bad_type"


@pytest.mark.parametrize(
    ("kind", "field", "wrong"),
    [("cmd", "mode", "fly"), ("odom", "frame", "ned"), ("estimate", "health", "great"), ("event", "level", 3)],
)
def test_bad_enum_value(kind: str, field: str, wrong: Any) -> None:
    msg = sample(kind)
    msg[field] = wrong
    assert reason_of(kind, raw(msg)) == "bad_value"


@pytest.mark.parametrize("kind", KINDS)
def test_missing_required_fields(kind: str) -> None:
    for name in required_fields(kind):
        msg = sample(kind)
        del msg[name]
        expected = "bad_version" if name == "v" else "missing_field"
        assert reason_of(kind, raw(msg)) == expected, name


def test_missing_point_axis() -> None:
    msg = sample("truth")
    del msg["agents"]["a1"]["z"]
    assert reason_of("truth", raw(msg)) == "missing_field"


@pytest.mark.parametrize("version", [2, 0, -1, True, False, "1", None, [1]])
def test_unknown_schema_version(version: Any) -> None:
    msg = sample("range")
    msg["v"] = version
    assert reason_of("range", raw(msg)) == "bad_version"


def test_version_missing() -> None:
    msg = sample("odom")
    del msg["v"]
    assert reason_of("odom", raw(msg)) == "bad_version"


@pytest.mark.parametrize(
    ("kind", "field", "value"),
    [
        ("range", "range_m", -0.5),
        ("range", "range_m", 1e6),
        ("range", "sigma_m", -1.0),
        ("cmd", "ttl_s", 0.0),
        ("cmd", "ttl_s", -1.0),
        ("cmd", "ttl_s", 11.0),
        ("cmd", "vx", 2e3),
        ("odom", "x", 2e6),
        ("odom", "yaw", 1e3),
        ("status", "battery_pct", 100.5),
        ("status", "battery_pct", -1.0),
        ("status", "detail", "x" * 257),
        ("clock", "dt_s", 0.0),
        ("estimate", "min_info_eig", -1e-3),
        ("range", "seq", -1),
        ("range", "tick", -1),
        ("event", "text", "y" * 513),
    ],
)
def test_out_of_range(kind: str, field: str, value: Any) -> None:
    msg = sample(kind)
    msg[field] = value
    assert reason_of(kind, raw(msg)) == "out_of_range"


def test_range_edges_accepted() -> None:
    msg = sample("range")
    msg["range_m"] = 0.0
    assert decode("range", raw(msg))["range_m"] == 0.0
    msg = sample("cmd")
    msg["ttl_s"] = 10.0
    assert decode("cmd", raw(msg))["ttl_s"] == 10.0


# --------------------------------------------------------------------------- bytes


def test_oversize_payload_too_large() -> None:
    msg = sample("range")
    msg["padding"] = "x" * MAX_PAYLOAD_BYTES
    payload = raw(msg)
    assert len(payload) > MAX_PAYLOAD_BYTES
    assert reason_of("range", payload) == "too_large"
    # even when it is not JSON at all: size is checked first
    assert reason_of("range", b"\xff" * (MAX_PAYLOAD_BYTES + 1)) == "too_large"


def test_payload_at_the_limit_is_accepted() -> None:
    msg = sample("range")
    msg["padding"] = ""
    base = len(raw(msg))
    msg["padding"] = "x" * (MAX_PAYLOAD_BYTES - base)
    payload = raw(msg)
    assert len(payload) == MAX_PAYLOAD_BYTES
    assert decode("range", payload)["range_m"] == 2.5


def test_encode_refuses_to_build_an_oversize_payload() -> None:
    msg = sample("truth")
    msg["agents"] = {f"agent{i:04d}": {"x": 123456.789, "y": -98765.4321, "z": 1.5} for i in range(600)}
    with pytest.raises(ProtocolError) as info:
        encode("truth", msg)
    assert info.value.reason == "too_large"


@pytest.mark.parametrize(
    "payload", [b"\xff\xfe{}", b'{"v":1,"t":0,"seq":0,"x":"\xc3"}', b"\x80", b'{"a":"\xed\xa0\x80"}']
)
def test_non_utf8(payload: bytes) -> None:
    assert reason_of("range", payload) == "not_utf8"


@pytest.mark.parametrize(
    "payload", [b"", b"   ", b"{", b'{"v":1,', b"hello", b"{'v': 1}", b'{"v":1}{"v":1}', b"[" * 5000 + b"]" * 5000]
)
def test_not_json(payload: bytes) -> None:
    assert reason_of("range", payload) == "not_json"


@pytest.mark.parametrize("payload", [b"[1, 2]", b"1", b'"range"', b"null", b"true", b"[]"])
def test_json_that_is_not_an_object(payload: bytes) -> None:
    assert reason_of("range", payload) == "not_object"


def test_validate_rejects_non_dict() -> None:
    with pytest.raises(ProtocolError) as info:
        validate("range", [("v", 1)])
    assert info.value.reason == "not_object"


def test_unknown_kind() -> None:
    with pytest.raises(ProtocolError) as info:
        validate("teleport", sample("range"))
    assert info.value.reason == "bad_key"


# --------------------------------------------------------------------------- ids

BAD_IDS = ["a b", "a/b", "", "x" * 65, "agent\u00e9", "\u0661", "a*", "a.b", " a1", "a1 "]


@pytest.mark.parametrize("bad", BAD_IDS)
def test_bad_id_in_fields(bad: str) -> None:
    cases: list[tuple[str, dict[str, Any]]] = []
    m = sample("status")
    m["target"] = bad
    cases.append(("status", m))
    m = sample("estimate")
    m["agents"] = ["a1", bad]
    cases.append(("estimate", m))
    m = sample("clock")
    m["agents"] = [bad]
    cases.append(("clock", m))
    m = sample("truth")
    m["jumped"] = [bad]
    cases.append(("truth", m))
    m = sample("truth")
    m["targets"] = {bad: {"x": 0.0, "y": 0.0}}
    cases.append(("truth", m))
    m = sample("truth")
    m["agents"] = {bad: {"x": 0.0, "y": 0.0, "z": 0.0}}
    cases.append(("truth", m))
    for kind, msg in cases:
        assert reason_of(kind, raw(msg)) == "bad_id", (kind, bad)


def test_good_ids() -> None:
    for good in ("a", "A-1_b", "x" * 64, "0", "-", "_"):
        assert check_id(good, "test") == good


@pytest.mark.parametrize("bad", [*BAD_IDS, 5, None])
def test_check_id_rejects(bad: Any) -> None:
    with pytest.raises(ProtocolError) as info:
        check_id(bad, "test")
    assert info.value.reason == "bad_id"


@pytest.mark.parametrize("where", ["check_id", "key", "field"])
def test_id_with_trailing_newline_is_rejected(where: str) -> None:
    with pytest.raises(ProtocolError) as info:
        if where == "check_id":
            check_id("a1\n", "test")
        elif where == "key":
            Keys().classify("gs/agent/a1\n/odom")
        else:
            m = sample("status")
            m["target"] = "t1\n"
            decode("status", raw(m))
    assert info.value.reason == "bad_id"


# --------------------------------------------------------------------------- keys


def key_cases(k: Keys) -> list[tuple[str, str, dict[str, str]]]:
    return [
        (k.odom("a1"), "odom", {"agent": "a1"}),
        (k.range("a1", "t-9"), "range", {"agent": "a1", "target": "t-9"}),
        (k.vrange("a1", "t-9"), "vrange", {"agent": "a1", "target": "t-9"}),
        (k.target_truth("target"), "target_truth", {"target": "target"}),
        (k.status("a_2"), "status", {"agent": "a_2"}),
        (k.cmd("A3"), "cmd", {"agent": "A3"}),
        (k.estimate("target"), "estimate", {"target": "target"}),
        (k.clock(), "clock", {}),
        (k.tick_done(), "tick_done", {}),
        (k.truth(), "truth", {}),
        (k.event(), "event", {}),
        (k.alive_agent("a1"), "alive_agent", {"agent": "a1"}),
        (k.alive_service(), "alive_service", {}),
        (k.alive_sim(), "alive_sim", {}),
        (k.batch_telemetry("h1"), "telemetry_batch", {"host": "h1"}),
        (k.batch_cmd("h-2"), "cmd_batch", {"host": "h-2"}),
    ]


@pytest.mark.parametrize("prefix", ["gs", "lab-2"])
def test_classify_maps_every_key_kind(prefix: str) -> None:
    k = Keys(prefix)
    cases = key_cases(k)
    assert len({kind for _, kind, _ in cases}) == 16
    for key, kind, ids in cases:
        assert key.startswith(prefix + "/")
        assert k.classify(key) == (kind, ids)
        assert classify_kind_cached(k, key) == (kind, ids)
        assert classify_kind_cached(k, key) == (kind, ids)  # from the cache


def test_key_layout_is_the_documented_one() -> None:
    k = Keys()
    assert k.odom("a1") == "gs/agent/a1/odom"
    assert k.range("a1", "t") == "gs/agent/a1/range/t"
    assert k.cmd("a1") == "gs/agent/a1/cmd"
    assert k.estimate("t") == "gs/target/t/estimate"
    assert k.vrange("a1", "t") == "gs/agent/a1/vrange/t"
    assert k.target_truth("t") == "gs/target/t/truth"
    assert k.clock() == "gs/clock"
    assert k.alive_agent("a1") == "gs/alive/agent/a1"
    assert k.alive_service() == "gs/alive/service"


@pytest.mark.parametrize(
    "key",
    [
        "other/agent/a1/odom",
        "gsx/clock",
        "gs",
        "gs/",
        "gs/clock/extra",
        "gs/agent/a1",
        "gs/agent/a1/teleport",
        "gs/agent/a1/odom/extra",
        "gs/agent/a1/range",
        "gs/agent/a1/range/t1/x",
        "gs/target/t1",
        "gs/target/t1/estimate/x",
        "gs/target/t1/frobnicate",
        "gs/target/t1/truth/x",
        "gs/agent/a1/vrange",
        "gs/alive/agent",
        "gs/alive/other",
        "gs/service",
        "gs/sim/truth/x",
        "gs/batch/h1",
        "gs/batch/h1/odom",
        "gs/batch/h1/cmd/x",
        "gs/agent/a/b/odom",
        "/gs/clock",
    ],
)
def test_classify_rejects_keys_outside_the_contract(key: str) -> None:
    with pytest.raises(ProtocolError) as info:
        Keys().classify(key)
    assert info.value.reason == "bad_key"
    with pytest.raises(ProtocolError):
        classify_kind_cached(Keys(), key)


def test_classify_respects_the_prefix() -> None:
    with pytest.raises(ProtocolError) as info:
        Keys("lab").classify(Keys("gs").odom("a1"))
    assert info.value.reason == "bad_key"


@pytest.mark.parametrize("bad", ["a b", "", "x" * 65, "agent\u00e9", "*", "**", "a$"])
@pytest.mark.parametrize(
    "template",
    [
        "gs/agent/{}/odom",
        "gs/agent/{}/cmd",
        "gs/agent/a1/range/{}",
        "gs/agent/{}/range/t1",
        "gs/target/{}/estimate",
        "gs/alive/agent/{}",
    ],
)
def test_classify_rejects_bad_ids_in_keys(bad: str, template: str) -> None:
    key = template.format(bad)
    with pytest.raises(ProtocolError) as info:
        Keys().classify(key)
    assert info.value.reason == "bad_id"


@pytest.mark.parametrize("template", ["gs/agent/{}/odom", "gs/target/{}/estimate", "gs/alive/agent/{}"])
def test_classify_rejects_slashes_in_ids(template: str) -> None:
    with pytest.raises(ProtocolError) as info:
        Keys().classify(template.format("a/b"))
    assert info.value.reason in ("bad_key", "bad_id")


def test_wildcards_are_not_concrete_keys() -> None:
    k = Keys()
    for key in (k.all_agents(), k.all_estimates(), k.all_alive_agents()):
        with pytest.raises(ProtocolError):
            k.classify(key)
