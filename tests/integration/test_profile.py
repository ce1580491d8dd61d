"""``python -m groundstation.app.bench speed --profile`` (issue 10, part 5): the stage counters of
``groundstation/profiling.py`` count a real lockstep run over loopback Zenoh, and cost nothing when off."""

from __future__ import annotations

import io
import time

from rich.console import Console

from groundstation.app.bench import PROFILE_WARMUP_TICKS, print_profile, profile_speed
from groundstation.bus import Bus, loopback_pair
from groundstation.profiling import PROFILE, STAGES
from groundstation.wire.protocol import Keys


def test_a_profiled_lockstep_run_counts_every_stage() -> None:
    steps = PROFILE_WARMUP_TICKS + 10
    (res,) = profile_speed((1,), steps, Console(file=io.StringIO()))
    assert res.failure is None, res.failure
    assert res.agents == 2 and res.ticks == 10 and res.wall_s > 0
    for stage in STAGES:
        ns, calls = res.stages[stage]
        assert ns > 0 and calls > 0, stage
    # per tick: 2 odometry and 2 ranges (+ truth, clock) out; 2 commands, 1 estimate and tick_done back
    assert res.stages["publish"][1] >= 6 * 10
    assert res.stages["command"][1] >= 4 * 10
    assert res.stages["estimate"][1] == 10
    assert not PROFILE.on
    out = io.StringIO()
    print_profile([res], Console(file=out, width=200))
    text = out.getvalue()
    assert "2 agents" in text and "rest" in text and all(s in text for s in STAGES)


def test_counters_are_off_unless_profiling() -> None:
    a, b = loopback_pair()
    got: list[dict] = []
    with Bus(a, Keys(), name="svc") as svc, Bus(b, Keys(), name="drv") as drv:
        svc.subscribe("gs/agent/**", lambda kind, ids, msg: got.append(msg))
        time.sleep(0.3)
        msg = {"v": 1, "t": 1.0, "seq": 0, "range_m": 2.0, "sigma_m": 0.0}
        PROFILE.start()
        PROFILE.on = False
        for i in range(5):
            drv.publish("range", "gs/agent/a1/range/t", {**msg, "seq": i})
        deadline = time.monotonic() + 5
        while len(got) < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(got) == 5
        assert dict(PROFILE.ns) == {}
        PROFILE.start()
        try:
            drv.publish("range", "gs/agent/a1/range/t", {**msg, "seq": 5})
            while len(got) < 6 and time.monotonic() < deadline:
                time.sleep(0.01)
        finally:
            stages = PROFILE.stop()
        assert len(got) == 6
        assert {"publish", "transport"} <= set(stages)
        assert stages["publish"][1] == 1
