"""How many generated bad inputs each decoder survives (docs/safety.md, "Bad input").

    .venv/bin/python tests/fuzz_counts.py            # 100 000 inputs per decoder (a few minutes)
    .venv/bin/python tests/fuzz_counts.py --quick    # 2 000 per decoder (seconds)

For each decoder of bytes from outside (each kind of the bus contract, key classification, the Tello SDK
text parsers, pymavlink's parse_buffer as drivers/mavlink.py calls it) and for the config loader, it
generates inputs the way tests/protocol/test_decoders_fuzz.py and tests/unit/test_config_fuzz.py do
(random bytes; valid messages with fields replaced by any JSON value, dropped or added, NaN/Infinity
tokens, bytes flipped, cut or inserted), with a seeded ``random.Random`` (the same inputs on every run),
and prints a Markdown table: inputs, rejected with a reason (the decoder's own error), accepted (the
mutation happened to leave a valid input, or the undamaged packets of a MAVLink datagram), accepted but wrong
(not re-encodable, not finite, an error message naming no key) and crashed (any other exception). The last two
must be 0; exit status 1 if they are not.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE / "protocol"), str(HERE / "unit")]

import test_config_fuzz as cfz  # noqa: E402 - the tests' base documents and samples
import test_decoders_fuzz as dfz  # noqa: E402

from groundstation.config import ConfigError, from_dict  # noqa: E402
from groundstation.drivers.registry import check_links  # noqa: E402
from groundstation.wire import tello  # noqa: E402
from groundstation.wire.protocol import SCHEMAS, Keys, ProtocolError, decode, encode  # noqa: E402

Outcome = str  # "rejected:<reason>", "accepted", "crashed:<what>"

# --------------------------------------------------------------------------- generators

_IDS = ["a1", "a2", "target", "t-1", "x" * 64, "x" * 65, "a b", "", "é"]
_STRINGS = ["", "world", "velocity", "hold", "land", "ok", "in_air", "ours", "warning", "x" * 300, "\x00", "\ud800"]


def rand_text(rng: random.Random, n: int = 12) -> str:
    return "".join(chr(rng.choice([rng.randint(32, 126), rng.randint(0, 0x2FFF)])) for _ in range(rng.randint(0, n)))


def rand_scalar(rng: random.Random) -> Any:
    r = rng.random()
    if r < 0.1:
        return None
    if r < 0.2:
        return rng.random() < 0.5
    if r < 0.4:
        return rng.choice([0, -1, 1, 7, 2**31, 2**53 + 1, 2**63, -(2**63) - 1, 10**300, rng.randint(-10**9, 10**9)])
    if r < 0.65:
        return rng.choice([math.nan, math.inf, -math.inf, 1e308, -0.0, 5e-324, 1e-3, 10.0, 100.0, 1e6, 1e12,
                           rng.uniform(-1e3, 1e3), 10.0 ** rng.uniform(-300, 300)])
    if r < 0.85:
        return rng.choice(_IDS + _STRINGS)
    return rand_text(rng)


def rand_json(rng: random.Random, depth: int = 0) -> Any:
    r = rng.random()
    if depth >= 3 or r < 0.7:
        return rand_scalar(rng)
    if r < 0.85:
        return [rand_json(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    return {rand_text(rng, 6): rand_json(rng, depth + 1) for _ in range(rng.randint(0, 4))}


def damage(rng: random.Random, data: bytes) -> bytes:
    if not data:
        return bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
    i = rng.randrange(len(data))
    how = rng.random()
    if how < 0.4:
        return data[:i] + bytes([data[i] ^ rng.randint(1, 255)]) + data[i + 1:]
    if how < 0.7:
        return data[:i]
    return data[:i] + bytes(rng.randrange(256) for _ in range(rng.randint(1, 8))) + data[i:]


def rand_bytes(rng: random.Random, n: int = 300) -> bytes:
    return bytes(rng.randrange(256) for _ in range(rng.randint(0, n)))


def bus_inputs(kind: str, rng: random.Random) -> Iterator[bytes]:
    names = sorted(SCHEMAS[kind])
    while True:
        r = rng.random()
        if r < 0.15:
            yield rand_bytes(rng)
            continue
        if r < 0.25:
            yield json.dumps(rand_json(rng), allow_nan=True).encode("utf-8", "surrogatepass")
            continue
        msg = {k: v for k, v in dfz.FULL[kind].items() if k in SCHEMAS[kind]}
        for _ in range(rng.randint(1, 3)):
            a = rng.random()
            name = rng.choice(names)
            if a < 0.65:
                msg[name] = rand_json(rng)
            elif a < 0.85:
                msg.pop(name, None)
            else:
                msg[rand_text(rng, 8)] = rand_json(rng)
        data = json.dumps(msg, allow_nan=True).encode("utf-8", "surrogatepass")
        yield damage(rng, data) if rng.random() < 0.2 else data


def bus_gen(kind: str) -> Callable[[random.Random], Iterator[bytes]]:
    return lambda rng: bus_inputs(kind, rng)


def key_inputs(rng: random.Random) -> Iterator[str]:
    parts = ["agent", "target", "odom", "range", "vrange", "cmd", "status", "estimate", "truth", "alive",
             "service", "sim", "clock", "event", "tick_done", "", "**", "*", *_IDS]
    shapes = [["agent", "ID", "odom"], ["agent", "ID", "range", "ID"], ["agent", "ID", "vrange", "ID"],
              ["agent", "ID", "cmd"], ["agent", "ID", "status"], ["target", "ID", "estimate"],
              ["target", "ID", "truth"],
              ["clock"], ["service", "tick_done"], ["sim", "truth"], ["event"], ["alive", "agent", "ID"],
              ["alive", "service"], ["alive", "sim"]]
    while True:
        if rng.random() < 0.6:
            segs = [rng.choice(_IDS) if seg == "ID" else seg for seg in rng.choice(shapes)]
            i = rng.randrange(len(segs))
            segs[i] = rng.choice([rng.choice(parts), rand_text(rng, 8), segs[i] + rng.choice(["/", "*", " ", ""])])
        else:
            segs = [rng.choice(parts) if rng.random() < 0.8 else rand_text(rng, 8) for _ in range(rng.randint(0, 6))]
        yield rng.choice(["gs/", "gs/", "gs/", "gs", "", "other/"]) + "/".join(segs)


_TELLO_VALUES = ["", "-", "nan", "inf", "-inf", "1e400", "9" * 400, "1,2", "1,2,3,4", "0x10", "1.2.3", " ", "ok",
                 "error", "\x00", "-1", "0", "1e-400", "12", "-100", "3.5"]


def tello_value(rng: random.Random) -> str:
    r = rng.random()
    if r < 0.5:
        return rng.choice(_TELLO_VALUES)
    if r < 0.8:
        return str(rng.choice([rng.randint(-10**6, 10**6), rng.uniform(-1e6, 1e6), 10.0 ** rng.uniform(-300, 300)]))
    return rand_text(rng, 10)


def tello_state_inputs(rng: random.Random) -> Iterator[bytes]:
    while True:
        if rng.random() < 0.15:
            yield rand_bytes(rng)
            continue
        sdk = rng.choice(["1.3", "2.0"])
        pad = tello.MissionPad(rng.randint(1, 8), (0.1, -0.2, 0.3), (0.0, 0.1, -0.1)) \
            if sdk == "2.0" and rng.random() < 0.5 else None
        fields = [f for f in tello.format_state(sdk=sdk, mission_pad=pad).decode("ascii").strip().split(";") if f]
        if rng.random() < 0.3:  # the emulator's range field
            fields.append(f"rng_target:{tello_value(rng)}")
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(fields))
            key = fields[i].split(":", 1)[0]
            a = rng.random()
            if a < 0.6:
                fields[i] = f"{key}:{tello_value(rng)}"
            elif a < 0.75 and len(fields) > 1:
                del fields[i]
            elif a < 0.85:
                fields.insert(i, fields[i])
            elif a < 0.92:
                fields[i] = fields[i].replace(":", "", 1)
            else:
                fields[i] = f"{tello_value(rng)}:{fields[i].split(':', 1)[-1]}"
        data = (";".join(fields) + ";\r\n").encode("utf-8", "surrogatepass")
        yield damage(rng, data) if rng.random() < 0.2 else data


def tello_reply_inputs(rng: random.Random) -> Iterator[tuple[str, bytes]]:
    units = ["", "dm", "mm", "cm", "m", "s", "C", "~88C", "%", " dm", "km"]
    while True:
        query = rng.choice(dfz.READ_QUERIES)
        r = rng.random()
        if r < 0.3:
            data = rand_bytes(rng, 80)
        elif r < 0.5:
            data = rand_text(rng, 60).encode("utf-8", "surrogatepass")
        else:
            data = (tello_value(rng) + rng.choice(units)).encode("utf-8", "surrogatepass")
        yield query, data


def tello_rc_inputs(rng: random.Random) -> Iterator[bytes]:
    while True:
        r = rng.random()
        if r < 0.3:
            yield rand_bytes(rng, 40)
        elif r < 0.5:
            yield rand_text(rng, 40).encode("utf-8", "surrogatepass")
        else:
            vals = [rng.choice([rng.randint(-100, 100), rng.randint(-10**4, 10**4)]) for _ in range(4)]
            text = "rc " + " ".join(map(str, vals))
            yield damage(rng, text.encode()) if rng.random() < 0.3 else text.encode()


def mavlink_inputs(rng: random.Random) -> Iterator[bytes]:
    packets = dfz._packets()
    while True:
        if rng.random() < 0.3:
            yield rand_bytes(rng)
            continue
        buf = bytearray(b"".join(rng.choice(packets) for _ in range(rng.randint(1, 3))))
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(buf))
            buf[i] ^= rng.randint(1, 255)
        yield bytes(buf)


def mavlink_field(rng: random.Random, ftype: str, length: int) -> Any:
    if ftype == "char":
        return bytes(rng.randrange(256) for _ in range(rng.randint(0, length or 1)))
    if ftype in ("float", "double"):
        def one() -> Any:
            return rng.choice([math.nan, math.inf, -math.inf, 0.0, -0.0, 3.4e38, 1e-45, rng.uniform(-1e4, 1e4)])
    else:
        lo, hi = dfz._INT_RANGES[ftype]

        def one() -> Any:
            return rng.choice([lo, hi, 0, rng.randint(lo, hi)])
    return [one() for _ in range(length)] if length else one()


def mavlink_message_inputs(rng: random.Random) -> Iterator[Any]:
    mavlink, _ = dfz._mav()
    classes = [getattr(mavlink, f"MAVLink_{t}_message") for t in dfz._MAV_TYPES]
    while True:
        cls = rng.choice(classes)
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        yield cls(*[mavlink_field(rng, t, lengths[n]) for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)])


def config_inputs(rng: random.Random) -> Iterator[dict[str, Any]]:
    while True:
        doc = cfz._deep(cfz.BASE)
        for _ in range(rng.randint(1, 4)):
            path = rng.choice(cfz.PATHS)
            parent: Any = doc
            try:
                for p in path[:-1]:
                    parent = parent[p]
                last = path[-1]
                parent[last]  # still there after the earlier mutations?
            except (KeyError, IndexError, TypeError):
                continue
            if not isinstance(parent, (dict, list)):  # a path into a value an earlier mutation replaced
                continue
            a = rng.random()
            value = rand_json(rng)
            if value is None:  # TOML has no null
                value = rng.choice([math.nan, "", []])
            if a < 0.6:
                parent[last] = value
            elif a < 0.8:
                target = parent[last] if isinstance(parent[last], dict) else doc
                target[rand_text(rng, 10)] = value
            elif isinstance(parent, dict):
                del parent[last]
        yield doc


# --------------------------------------------------------------------------- one decoder each


def run_bus(kind: str) -> Callable[[bytes], Outcome]:
    def one(data: bytes) -> Outcome:
        try:
            out = decode(kind, data)
        except ProtocolError as exc:
            return f"rejected:{exc.reason}"
        try:
            again = encode(kind, out)
        except ProtocolError as exc:
            return "accepted" if exc.reason == "too_large" else f"unclean:not re-encodable ({exc.reason})"
        return "accepted" if decode(kind, again) == out else "unclean:reads back different"

    return one


def run_key(key: str) -> Outcome:
    try:
        Keys().classify(key)
    except ProtocolError as exc:
        return f"rejected:{exc.reason}"
    return "accepted"


def _tello_reason(exc: Exception) -> str:
    return "rejected:" + type(exc).__name__


def run_tello_state(data: bytes) -> Outcome:
    try:
        s = tello.parse_state(data)
        rng_ok = True
        try:
            rng = tello.ranges_m(s)
            rng_ok = all(math.isfinite(r) and r >= 0 for r in rng.values())
        except tello.TelloProtocolError:
            pass
    except tello.TelloProtocolError as exc:
        return _tello_reason(exc)
    return "accepted" if dfz._finite_everywhere(s) and rng_ok else "unclean:not finite"


def run_tello_reply(item: tuple[str, bytes]) -> Outcome:
    query, data = item
    try:
        tello.parse_reply(data)
        value = tello.parse_read_reply(query, data)
    except tello.TelloProtocolError as exc:
        return _tello_reason(exc)
    if isinstance(value, str) or dfz._finite_everywhere(value):
        return "accepted"
    return f"unclean:{query} gave {value!r}"


def run_tello_rc(data: bytes) -> Outcome:
    try:
        rc = tello.parse_rc(data)
    except tello.TelloProtocolError as exc:
        return _tello_reason(exc)
    ok = all(abs(x) <= tello.RC_MAX for x in (rc.right, rc.forward, rc.up, rc.yaw_cw))
    return "accepted" if ok else "unclean:rc out of range"


def run_mavlink(data: bytes) -> Outcome:
    mavlink, m = dfz._mav()
    try:
        msgs = m.parse_buffer(data) or []
    except mavlink.MAVError:
        return "rejected:MAVError"
    if any(msg.get_type() != "BAD_DATA" for msg in msgs):
        return "accepted"  # the undamaged packets of the datagram
    return "rejected:BAD_DATA" if msgs else "rejected:nothing parsed"


_VEHICLE: list[Any] = []


def run_mavlink_handler(msg: Any) -> Outcome:
    if not _VEHICLE:
        _VEHICLE.append(dfz._mavlink_vehicle())
    outs = dfz._feed(_VEHICLE[0], msg)
    if not outs:
        return "rejected:not parsed"
    for out in outs:
        if out is None:
            continue  # a state update (heartbeat, ack, attitude, ...) or ignored: handled without raising
        values = (*out.position_m, *out.velocity_mps) if hasattr(out, "position_m") else (out.range_m, out.sigma_m)
        if not all(math.isfinite(v) for v in values):
            return f"unclean:{msg.get_type()} gave a non-finite {type(out).__name__}"
    return "accepted"


def run_config(doc: dict[str, Any]) -> Outcome:
    try:
        check_links(from_dict(doc))
    except ConfigError as exc:
        msg = str(exc)
        return "rejected:ConfigError" if "\n" not in msg and dfz.re.match(cfz.KEY_PATH, msg) else \
            "unclean:message names no key"
    return "accepted"


DECODERS: list[tuple[str, Callable[[random.Random], Iterator[Any]], Callable[[Any], Outcome], float]] = [
    *[(f"protocol.decode('{k}')", bus_gen(k), run_bus(k), 1.0) for k in sorted(SCHEMAS)],
    ("protocol.Keys.classify", key_inputs, run_key, 1.0),
    ("tello.parse_state (+ ranges_m)", tello_state_inputs, run_tello_state, 1.0),
    ("tello.parse_reply + parse_read_reply", tello_reply_inputs, run_tello_reply, 1.0),
    ("tello.parse_rc", tello_rc_inputs, run_tello_rc, 1.0),
    ("pymavlink parse_buffer (drivers/mavlink.py)", mavlink_inputs, run_mavlink, 1.0),
    ("drivers/mavlink.py MavlinkVehicle._on_message", mavlink_message_inputs, run_mavlink_handler, 1.0),
    ("config.from_dict + check_links", config_inputs, run_config, 1.0),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-n", type=int, default=100_000, help="inputs per decoder (default 100000)")
    ap.add_argument("--quick", action="store_true", help="2000 inputs per decoder")
    ap.add_argument("--seed", type=int, default=0, help="seed of the generators (default 0)")
    args = ap.parse_args(argv)
    n = 2000 if args.quick else args.n
    if n < 1:
        ap.error("-n must be >= 1")
    print(f"{n} generated inputs per decoder, seed {args.seed}\n")
    print("| decoder | inputs | rejected with a reason | accepted (still valid) | accepted but wrong | crashed "
          "| top reasons |")
    print("|---|---:|---:|---:|---:|---:|---|")
    crashed_total = wrong_total = 0
    t0 = time.monotonic()
    for name, gen, run, share in DECODERS:
        rng = random.Random(f"{args.seed}:{name}")
        count = max(1, int(n * share))
        outcomes: Counter[str] = Counter()
        crashes: Counter[str] = Counter()
        it = gen(rng)
        for _ in range(count):
            item = next(it)
            try:
                out = run(item)
            except Exception as exc:  # noqa: BLE001 - exactly what is being counted
                out = f"crashed:{type(exc).__name__}: {exc}"[:200]
            outcomes[out.split(":", 1)[0]] += 1
            if out.startswith("rejected:"):
                outcomes["reason " + out.split(":", 1)[1]] += 1
            elif out.startswith(("crashed:", "unclean:")):
                crashes[out] += 1
        reasons = sorted(((c, k[7:]) for k, c in outcomes.items() if k.startswith("reason ")), reverse=True)
        top = ", ".join(f"{r} {c}" for c, r in reasons[:4])
        print(f"| {name} | {count} | {outcomes['rejected']} | {outcomes['accepted']} | {outcomes['unclean']} | "
              f"{outcomes['crashed']} | {top} |", flush=True)
        crashed_total += outcomes["crashed"]
        wrong_total += outcomes["unclean"]
        for what, c in crashes.most_common(3):
            print(f"|  | {c} x {what[:120]!r} | | | | | |", flush=True)
    print(f"\n{time.monotonic() - t0:.0f} s; {crashed_total} crashed, {wrong_total} accepted but wrong")
    return 1 if crashed_total or wrong_total else 0


if __name__ == "__main__":
    raise SystemExit(main())
