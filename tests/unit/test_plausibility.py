"""The plausibility gate (``groundstation/core/plausibility.py``) on a fake clock: times in seconds,
positions in world metres."""

from __future__ import annotations

import math

import pytest

from groundstation.core.plausibility import (
    CLOCK_RESYNCED,
    POSITION_REANCHORED,
    AgentGate,
    ClockGate,
    MotionGate,
    PlausibilityLimits,
    check_range,
    check_tick,
)

LIM = PlausibilityLimits()  # 1 s lead, 30 s lag, 1 s re-anchoring, 7.5 m/s, 1 m margin, [0.05, 1e4] m


def test_the_sender_clock_is_learnt_from_the_least_latency_and_a_future_stamp_is_rejected() -> None:
    g = ClockGate(max_lead_s=1.0, max_lag_s=30.0, resync_after_s=1.0)
    # the agent's clock is 1000 s behind the receiver's, latency 10-30 ms
    for k in range(20):
        ref = 1000.0 + 0.05 * k + (0.03 if k % 2 else 0.01)
        assert g.check(0.05 * k, ref).ok
    assert g.offset_s == pytest.approx(1000.01)
    v = g.check(1e12, 1001.02)
    assert v.reason == "time_ahead" and "ahead" in v.detail
    assert g.offset_s == pytest.approx(1000.01)  # a forged stamp teaches nothing
    assert g.check(1.0, 1001.02).ok  # the next honest sample is accepted
    assert g.check(1.5, 1001.02).ok  # 0.49 s ahead: inside the 1 s bound (latency jitter, clock drift)
    assert g.check(2.1, 1001.02).reason == "time_ahead"


def test_samples_just_inside_the_bound_cannot_walk_the_clock_forward() -> None:
    g = ClockGate(max_lead_s=1.0, max_lag_s=30.0, resync_after_s=1.0)
    for k in range(40):  # 2 s of honest samples, latency 10 ms
        assert g.check(0.05 * k, 100.01 + 0.05 * k).ok
    offset = g.offset_s
    ref = 102.0
    for _ in range(1000):  # a forger stamps every sample 0.9 s ahead of what it could be, 1 kHz for 1 s
        ref += 0.001
        expected = ref - g.offset_s  # type: ignore[operator]
        assert g.check(expected + 0.9, ref).ok
    assert offset - g.offset_s == pytest.approx(0.0104, abs=1e-6)  # 1.04 s at MAX_DRIFT, not 900 s
    assert g.check(ref - 100.01, ref).ok  # the honest agent is still on time


def test_a_stamp_absurdly_far_behind_is_rejected() -> None:
    g = ClockGate(1.0, 30.0, 1.0)
    assert g.check(100.0, 100.0).ok
    assert g.check(80.0, 110.0).ok  # 30 s behind what it could send: (just) plausible (a delayed sample)
    assert g.check(70.0, 110.0).reason == "time_behind"


def test_interleaved_forgeries_never_resync_but_a_clock_that_really_jumped_does() -> None:
    g = ClockGate(1.0, 30.0, resync_after_s=1.0)
    assert g.check(0.0, 50.0).ok
    for k in range(1, 60):  # 3 s: honest every 50 ms, a forgery in between
        assert g.check(0.05 * k, 50.0 + 0.05 * k).ok
        assert g.check(1e9, 50.0 + 0.05 * k + 0.01).reason == "time_ahead"
    assert g.offset_s == pytest.approx(50.0)
    # the agent's clock jumps 500 s ahead and stays there: rejected for 1 s, then learnt again
    verdicts = [g.check(503.0 + 0.05 * k, 53.0 + 0.05 * k) for k in range(30)]
    first_ok = next(i for i, v in enumerate(verdicts) if v.ok)
    assert all(v.reason == "time_ahead" for v in verdicts[:first_ok])
    assert verdicts[first_ok].note == CLOCK_RESYNCED and first_ok == 20  # 1.0 s of receiver time
    assert all(v.ok and v.note is None for v in verdicts[first_ok + 1:])


def test_ranges_are_checked_against_the_odometry_clock_but_teach_it_nothing() -> None:
    g = ClockGate(1.0, 30.0, 1.0)
    assert g.check(0.0, 10.0, learn=False).ok and g.offset_s is None
    assert g.check(0.0, 10.0).ok
    for k in range(100):
        assert g.check(1e12, 10.0 + k, learn=False).reason == "time_ahead"
    assert g.offset_s == 10.0


def test_ticks_far_from_the_clock_are_rejected() -> None:
    assert LIM.lead_ticks(0.1) == 11 and LIM.lag_ticks(0.1) == 300
    assert check_tick(51, 50, 11, 300).ok and check_tick(61, 50, 11, 300).ok
    assert check_tick(62, 50, 11, 300).reason == "tick_ahead"
    assert check_tick(0, 300, 11, 300).ok and check_tick(0, 301, 11, 300).reason == "tick_behind"


def test_ranges_outside_the_plausible_interval_are_rejected() -> None:
    assert check_range(0.0, LIM).reason == "range_too_small"
    assert check_range(0.049, LIM).reason == "range_too_small"
    assert check_range(0.05, LIM).ok and check_range(2.0, LIM).ok and check_range(1e4, LIM).ok
    assert check_range(1e4 + 1, LIM).reason == "range_too_large"


def test_a_teleport_is_rejected_and_the_agent_is_accepted_again_where_it_could_be() -> None:
    m = MotionGate(max_speed_mps=7.5, margin_m=1.0, reanchor_after_s=1.0)
    assert m.check(0.0, 0.0, 0.0).ok
    assert m.check(0.1, 0.5, 0.0).ok  # 5 m/s
    v = m.check(0.2, 50.0, 0.0)
    assert v.reason == "teleport" and "moved" in v.detail
    assert m.check(0.3, 1.5, 0.0).ok  # back on its track: compared with the last accepted sample
    assert m.allowed_m(0.1) == pytest.approx(1.75)
    # a long gap allows a long way: 10 s at 7.5 m/s
    assert m.check(10.3, 70.0, 0.0).ok


def test_a_real_relocation_is_accepted_after_it_has_been_consistent_for_reanchor_after_s() -> None:
    m = MotionGate(7.5, 1.0, reanchor_after_s=1.0)
    assert m.check(0.0, 0.0, 0.0).ok
    verdicts = [m.check(0.1 * k, 100.0 + 0.1 * k, 0.0) for k in range(1, 20)]
    first_ok = next(i for i, v in enumerate(verdicts) if v.ok)
    assert all(v.reason == "teleport" for v in verdicts[:first_ok])
    assert verdicts[first_ok].note == POSITION_REANCHORED and first_ok == 10  # t = 1.1: 1.0 s after t = 0.1
    assert all(v.ok and v.note is None for v in verdicts[first_ok + 1:])


def test_scattered_forged_positions_never_reanchor() -> None:
    m = MotionGate(7.5, 1.0, reanchor_after_s=1.0)
    assert m.check(0.0, 0.0, 0.0).ok
    for k in range(1, 100):
        ang = 2.4 * k
        v = m.check(0.1 * k, 500.0 * math.cos(ang), 500.0 * math.sin(ang))  # each far from the last
        assert v.reason == "teleport", k


def test_agent_gate_orders_the_checks_and_resets_the_position_with_a_new_clock() -> None:
    g = AgentGate(LIM)
    assert g.odom(0.0, 0.0, 0.0, ref_s=10.0).ok
    assert g.odom(1e12, 0.0, 0.0, ref_s=10.1).reason == "time_ahead"
    assert g.odom(0.1, 40.0, 0.0, ref_s=10.1).reason == "teleport"
    assert g.range(0.1, 0.0, ref_s=10.1).reason == "range_too_small"
    assert g.range(1e12, 2.0, ref_s=10.1).reason == "time_ahead"
    assert g.range(0.1, 2.0, ref_s=10.1).ok
    # lockstep: the tick is checked first, the tick's length adds to the time lead
    assert g.odom(0.2, 0.0, 0.0, ref_s=10.2, tick=500, clock_tick=2, tick_s=0.1).reason == "tick_ahead"
    assert g.odom(0.2, 0.0, 0.0, ref_s=None, tick=500, clock_tick=None, tick_s=0.1).ok  # no clock yet
    # a clock that jumped (1 s of only rejections), far away: learnt again, and the position with it
    for k in range(25):
        v = g.odom(900.0 + 0.05 * k, 300.0, 300.0, ref_s=11.0 + 0.05 * k)
    assert v.ok and g.offset_s == pytest.approx(11.0 + 0.05 * 20 - 901.0)
    g.reset()
    assert g.offset_s is None and g.odom(5.0, -300.0, 0.0, ref_s=1.0).ok
