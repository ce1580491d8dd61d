"""The service's outputs for observers in both forms (docs/protocol.md, Batches, rule 4): estimates, virtual
targets' truths and virtual ranges published single or in an ``estimate_batch``, mixed within one run (each tick
one target's alone and the other's batched, the other way round the next tick), are recorded exactly as when
all come alone. Two Zenoh sessions on loopback; the recorder decodes what comes over the wire."""

from __future__ import annotations

import time
from typing import Any

from groundstation.app.recorder import Recorder
from groundstation.bus import Bus, loopback_pair
from groundstation.wire.protocol import Keys

TICKS = 10
TARGETS = ("t0", "t1")


def outputs(k: int, tid: str) -> list[tuple[str, str, dict[str, Any]]]:
    """(kind, key under the prefix, message) of target ``tid`` at tick ``k``, as a service would publish them."""
    x, y = 0.1 * k + (3.0 if tid == "t1" else 0.0), -0.05 * k
    return [
        ("estimate", f"target/{tid}/estimate", {
            "v": 1, "t": 0.1 * k, "seq": k, "x": x + 0.01, "y": y, "cov": [[0.01, 0.0], [0.0, 0.02]],
            "min_info_eig": 50.0, "health": "ok", "agents": [f"{tid}a0", f"{tid}a1"],
            "team": [f"{tid}a0", f"{tid}a1"], "estimator": "window", "tick": k}),
        ("target_truth", f"target/{tid}/truth", {
            "v": 1, "t": 0.1 * k, "seq": k, "tick": k, "x": x, "y": y, "jumped": k == 4, "virtual": True}),
        ("vrange", f"agent/{tid}a0/vrange/{tid}", {
            "v": 1, "t": 0.1 * k, "seq": k, "range_m": 2.0 + 0.01 * k, "sigma_m": 0.01, "virtual": True,
            "tick": k}),
    ]


def record(mixed: bool) -> Recorder:
    a, b = loopback_pair()
    keys = Keys()
    with Bus(a, keys, name="observer") as obs, Bus(b, keys, name="service") as svc:
        rec = Recorder(obs, {tid: [f"{tid}a0", f"{tid}a1"] for tid in TARGETS})
        rec.start()
        got: list[str] = []
        obs.subscribe(keys.all_batch_estimates(), lambda kind, ids, msg: got.append(kind))
        time.sleep(0.3)
        n = 0
        for k in range(TICKS):
            batched = TARGETS[k % 2] if mixed else None
            items = []
            for tid in TARGETS:
                for kind, key, msg in outputs(k, tid):
                    if tid == batched:
                        items.append({"key": key, "msg": msg})
                    else:
                        svc.publish(kind, f"{keys.prefix}/{key}", msg)
                    n += 1
            if items:
                bkey = keys.batch_estimate("service")
                svc.publish("estimate_batch", bkey, {"v": 1, "t": 0.1 * k, "seq": k, "items": items})
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and obs.stats.received < (n // 2 + TICKS if mixed else n):
            time.sleep(0.01)
        time.sleep(0.2)
        assert obs.stats.rejected == 0
        assert len(got) == (3 * TICKS if mixed else 0)
    return rec


def test_estimate_batches_mixed_with_single_messages_are_recorded_as_single_ones() -> None:
    single, mixed = record(False), record(True)
    for k in range(TICKS):
        a, b = single._ticks[k], mixed._ticks[k]
        assert set(a.estimates) == set(TARGETS)
        assert b.estimates == a.estimates
        assert b.vtruth == a.vtruth
        assert b.ranges == a.ranges and b.virtual_ranges == a.virtual_ranges
    assert mixed.jumps == single.jumps and dict(single.jumps) == {"t0": [4], "t1": [4]}
    assert mixed.teams == single.teams
