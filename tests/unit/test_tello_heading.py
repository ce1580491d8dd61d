"""The Tello driver's heading loop (groundstation/core/yaw_tracking.py: YawSetpoint, yaw_rate_command): pure.

The service sends a yaw set-point with each command (about 10 Hz) that turns with the formation (about 75 deg/s on
the default scenario); the driver turns it into a yaw rate at its rc rate (20 Hz). A P loop alone trails a set-point
turning at w by w / gain; the feed-forward (the set-point's fitted rate) and the set-point carried on to the sending
instant take that away. Checked here in a closed loop that integrates the flown rate like the emulator does.
"""

from __future__ import annotations

import math
import statistics
from collections import deque

import pytest

from groundstation.core.frames import wrap_angle
from groundstation.core.yaw_tracking import (
    YAW_EXTRAPOLATE_MAX_S,
    YAW_FF_GAP_S,
    YawSetpoint,
    heading_error,
    yaw_rate_command,
)

MAX_RATE = math.radians(90.0)
GAIN = 4.0


def _fly(omega_rad_s: float, *, feedforward: bool, seconds: float = 10.0, cmd_hz: float = 10.0,
         rc_hz: float = 20.0, max_rate: float = MAX_RATE, heading0: float = 0.0, every: bool = False) -> list[float]:
    """A heading that follows a set-point turning at ``omega_rad_s``, sent at ``cmd_hz`` and flown at ``rc_hz`` (the
    rate held between rc sends), from ``heading0``: the heading error [rad] at each rc send of the last half (or of
    the whole flight: ``every``), the driver's way (drivers/tello.py ``_rc_now``)."""
    sp: YawSetpoint | None = None
    heading, t = heading0, 0.0
    next_cmd = 0.0
    errs: list[float] = []
    dt = 1.0 / rc_hz
    while t < seconds:
        if t >= next_cmd - 1e-9:
            yaw = wrap_angle(omega_rad_s * t)
            if sp is None:
                sp = YawSetpoint(deque([(t, yaw)]))
            else:
                sp.update(t, yaw)
            next_cmd += 1.0 / cmd_hz
        assert sp is not None
        if feedforward:
            target, ff = sp.at(t), sp.rate_rad_s()
            e = heading_error(target, heading, ff, max_rate, sp.turn)
            sp.turn = math.copysign(1.0, e) if e != 0.0 else sp.turn
            rate = yaw_rate_command(target, ff, heading, GAIN, max_rate, sp.turn)
        else:  # the loop before: P on the last command's yaw, the short way round
            rate = max(-max_rate, min(max_rate, GAIN * wrap_angle(sp.history[-1][1] - heading)))
        if every or t > seconds / 2:
            errs.append(wrap_angle(omega_rad_s * t - heading))
        heading = wrap_angle(heading + rate * dt)
        t += dt
    return errs


def test_p_loop_alone_trails_a_turning_setpoint_by_rate_over_gain() -> None:
    omega = math.radians(75.0)
    errs = _fly(omega, feedforward=False)
    # omega / gain = 18.75 deg, plus the 10 Hz set-point's steps: what the dry run measured (a median 25 deg)
    assert math.degrees(statistics.median(errs)) == pytest.approx(math.degrees(omega / GAIN) + 3.75, abs=3.0)


@pytest.mark.parametrize("omega_deg_s", [-80.0, -30.0, 10.0, 75.0])
def test_feedforward_tracks_a_turning_setpoint_within_a_degree(omega_deg_s: float) -> None:
    errs = _fly(math.radians(omega_deg_s), feedforward=True)
    assert max(abs(math.degrees(e)) for e in errs) < 1.0, max(abs(math.degrees(e)) for e in errs)


def test_a_setpoint_faster_than_the_rate_limit_is_met_again_and_again() -> None:
    # 120 deg/s against 90: chased, it would fall behind by 30 deg/s for ever; met head on (210 deg/s) it passes
    # through the camera's +-35 deg again and again
    errs = _fly(math.radians(120.0), feedforward=True, seconds=20.0)
    share = sum(abs(e) <= math.radians(35.0) for e in errs) / len(errs)
    assert 0.2 <= share <= 0.6, share  # measured 0.4 (chased: 0 after the first second)
    assert sum(abs(e) <= math.radians(35.0) for e in errs[-40:]) > 0  # within the last 2 s, again


def test_rate_is_the_slope_across_the_wrap() -> None:
    sp = YawSetpoint(deque([(0.0, math.radians(170.0))]))
    for i, deg in enumerate((-170.0, -150.0, -130.0), start=1):  # +20 deg per 0.1 s through +-180
        sp.update(0.1 * i, math.radians(deg))
    assert math.degrees(sp.rate_rad_s()) == pytest.approx(200.0, rel=1e-6)
    assert math.degrees(sp.at(0.35)) == pytest.approx(-120.0, abs=1e-6)  # carried on 0.05 s
    # carried on at most YAW_EXTRAPOLATE_MAX_S (the command's ttl), never backwards
    assert math.degrees(sp.at(10.0)) == pytest.approx(-130.0 + 200.0 * YAW_EXTRAPOLATE_MAX_S, abs=1e-6)
    assert math.degrees(sp.at(0.0)) == pytest.approx(-130.0, abs=1e-6)


def test_one_step_of_the_setpoint_hardly_moves_the_rate() -> None:
    sp = YawSetpoint(deque([(0.0, 0.0)]))
    for i, deg in enumerate((7.5, 15.0, 82.5), start=1):  # 75 deg/s, then the estimate jumps: a 60 deg step
        sp.update(0.1 * i, math.radians(deg))
    assert math.degrees(sp.rate_rad_s()) == pytest.approx(75.0)  # the median of 75, 75, 675
    sp.update(0.3 + 0.005, math.radians(83.0))  # a late command right behind it makes no slope
    assert math.degrees(sp.rate_rad_s()) == pytest.approx(75.0)


def test_the_fit_forgets_old_commands_and_a_pause() -> None:
    sp = YawSetpoint(deque([(0.0, 0.0)]))
    for i in range(1, 11):  # 10 deg/s for a second
        sp.update(0.1 * i, math.radians(10.0 * i))
    for i in range(11, 21):  # then it stops turning
        sp.update(0.1 * i, math.radians(100.0))
    assert sp.rate_rad_s() == pytest.approx(0.0, abs=1e-9)
    assert len(sp.history) <= 5
    sp.update(2.0 + YAW_FF_GAP_S + 0.1, math.radians(160.0))  # after a pause: no rate from across it
    assert sp.rate_rad_s() == 0.0 and len(sp.history) == 1
    sp.update(2.0 + YAW_FF_GAP_S + 0.1, math.radians(170.0))  # two at the same instant: no rate either
    assert sp.rate_rad_s() == 0.0


def test_freeze_stops_the_setpoint_where_it_is() -> None:
    sp = YawSetpoint(deque([(0.0, 0.0)]))
    sp.update(0.1, 0.1)
    sp.update(0.2, 0.2)  # 1 rad/s
    sp.freeze(0.3)  # a hold: the set-point stays at 0.3 rad, it does not turn on
    assert sp.frozen and sp.rate_rad_s() == 0.0
    assert sp.at(0.3) == pytest.approx(0.3) and sp.at(5.0) == pytest.approx(0.3)
    sp.update(0.4, 0.5)  # the next command starts a new history (no rate from the frozen point)
    assert not sp.frozen and sp.rate_rad_s() == 0.0 and sp.at(0.5) == pytest.approx(0.5)
    fixed = YawSetpoint.fixed(-1.0, 3.0)
    assert fixed.at(9.0) == -1.0 and fixed.rate_rad_s() == 0.0


def test_yaw_rate_command_clamps_and_takes_the_short_way() -> None:
    assert yaw_rate_command(0.0, 0.0, 0.1, GAIN, MAX_RATE) == pytest.approx(-0.4)
    assert yaw_rate_command(0.0, 0.5, 0.0, GAIN, MAX_RATE) == pytest.approx(0.5)
    assert yaw_rate_command(math.radians(179.0), 0.0, math.radians(-179.0), GAIN, MAX_RATE) == pytest.approx(
        -GAIN * math.radians(2.0))  # across +-180: 2 deg clockwise, not 358 anticlockwise
    assert yaw_rate_command(1.0, 0.3, 0.0, GAIN, MAX_RATE) == MAX_RATE
    assert yaw_rate_command(-1.0, -0.3, 0.0, GAIN, MAX_RATE) == -MAX_RATE


def test_a_fast_setpoint_far_behind_is_met_head_on() -> None:
    w = math.radians(80.0)
    # 70 deg behind a set-point turning clockwise at 80 deg/s: chasing it closes at 10 deg/s (7 s), meeting it
    # head on at 170 deg/s (290 deg in 1.7 s)
    e = heading_error(-math.radians(70.0), 0.0, -w, MAX_RATE)
    assert math.degrees(e) == pytest.approx(290.0)
    assert yaw_rate_command(-math.radians(70.0), -w, 0.0, GAIN, MAX_RATE) == MAX_RATE  # turning ccw, head on
    # a near one is chased; a still set-point is reached the short way; a slow one too
    assert math.degrees(heading_error(-math.radians(10.0), 0.0, -w, MAX_RATE)) == pytest.approx(-10.0)
    assert math.degrees(heading_error(-math.radians(170.0), 0.0, 0.0, MAX_RATE)) == pytest.approx(-170.0)
    assert math.degrees(heading_error(-math.radians(60.0), 0.0, -math.radians(20.0), MAX_RATE)) == pytest.approx(-60)
    # a set-point faster than the vehicle cannot be caught from behind at all: head on, once it is beyond 60 deg
    assert heading_error(-math.radians(70.0), 0.0, -math.radians(120.0), MAX_RATE) > math.pi
    # nearer, the target is in or by the camera's field of view: chased, even when it slowly gains
    assert heading_error(-math.radians(30.0), 0.0, -math.radians(120.0), MAX_RATE) == pytest.approx(-math.radians(30))
    assert heading_error(0.0, 0.0, 1.0, MAX_RATE) == 0.0


def test_the_way_round_is_kept_until_the_other_is_clearly_sooner() -> None:
    w = math.radians(80.0)
    # 65 deg behind a set-point turning at 30 deg/s: chasing takes 65/60 = 1.08 s, head on 295/120 = 2.46 s; the
    # head-on way already under way is kept (it is not 1.5 times slower), none yet or chasing: chased
    e0, w = -math.radians(65.0), math.radians(30.0)
    assert heading_error(e0, 0.0, -w, MAX_RATE, turn=-1.0) == pytest.approx(e0)
    assert heading_error(e0, 0.0, -w, MAX_RATE, turn=0.0) == pytest.approx(e0)
    w = math.radians(50.0)  # chasing 65/40 = 1.6 s, head on 295/140 = 2.1 s: a head-on turn is kept (not 1.5 x)
    assert heading_error(e0, 0.0, -w, MAX_RATE, turn=+1.0) == pytest.approx(e0 + math.tau)
    assert heading_error(e0, 0.0, -w, MAX_RATE, turn=-1.0) == pytest.approx(e0)


def test_starting_far_off_a_fast_setpoint_is_caught_within_two_seconds() -> None:
    omega = math.radians(75.0)
    errs = _fly(omega, feedforward=True, seconds=6.0, heading0=-math.radians(120.0), every=True)
    caught = next(i for i, e in enumerate(errs) if abs(e) < math.radians(5.0)) / 20.0
    assert caught < 2.0, caught  # head on: 240 deg at 165 deg/s (chasing from behind would take 8 s)
    assert max(abs(e) for e in errs[int(20 * (caught + 1.0)):]) < math.radians(1.0)  # and then it tracks
    slow = _fly(omega, feedforward=False, seconds=6.0, heading0=-math.radians(120.0), every=True)
    assert min(abs(e) for e in slow) > math.radians(15.0)  # the P loop alone: never within rate / gain
