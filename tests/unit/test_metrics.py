"""Settled ticks, error statistics and recovery after jumps."""

from __future__ import annotations

import numpy as np

from groundstation.core.metrics import error_stats, recovery_ticks, settled_mask, target_summary, worst_of


def test_settled_needs_tick_30_and_20_ticks_after_the_latest_jump() -> None:
    ticks = np.arange(0, 100)
    m = settled_mask(ticks, [0, 40])
    assert not m[:30].any()
    assert m[30:41].all()  # the jump at 40 only moves the target at 41
    assert not m[41:60].any()
    assert m[60:].all()


def test_settled_without_jumps() -> None:
    m = settled_mask(np.arange(50), [])
    assert m.sum() == 20


def test_error_stats() -> None:
    e = np.array([5.0, 1.0, 0.1, 0.2, np.nan])
    s = error_stats(e, np.array([False, False, True, True, True]))
    assert s["settled_max"] == 0.2
    assert s["peak"] == 5.0
    assert abs(s["rms"] - np.sqrt(np.mean(np.array([5.0, 1.0, 0.1, 0.2]) ** 2))) < 1e-12
    empty = error_stats(e, np.zeros(5, dtype=bool))
    assert empty["settled_max"] is None and empty["settled_p95"] is None


def test_recovery_ticks_per_jump_and_none_when_the_next_jump_comes_first() -> None:
    ticks = np.arange(60)
    est = np.full(60, 0.01)
    as_ = np.full(60, 0.1)
    est[11:16] = 2.0  # jump at 10: back at 16 -> 6 ticks
    as_[31:] = 3.0  # jump at 30: never back before the next jump at 50
    rec = recovery_ticks(ticks, est, as_, [10, 30, 50])
    assert rec == [6, None, None]


def test_target_summary_and_worst_case() -> None:
    ticks = np.arange(100)
    a = target_summary(ticks, np.full(100, 0.1), np.full(100, 0.2), [0])
    b = target_summary(ticks, np.full(100, 0.3), np.full(100, 0.1), [0, 50])
    w = worst_of({"t1": a, "t2": b})
    assert w["estimation_error_m"]["settled_max"] == 0.3
    assert w["as_error_m"]["settled_max"] == 0.2
    assert w["jumps"] == {"t1": [0], "t2": [0, 50]}
    assert worst_of({"t1": a})["jumps"] == [0]
