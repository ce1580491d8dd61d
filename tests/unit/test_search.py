"""The search of a team holding for want of ranges (groundstation/core/search.py): face, sweep, look. Pure."""

from __future__ import annotations

import math

import pytest

from groundstation.core.search import FACE_MAX_S, FACE_TOL_RAD, SearchState, search_yaw, sighting

RATE = 0.6


def test_it_faces_the_estimate_then_sweeps_from_there() -> None:
    yaw, st = search_yaw(None, 10.0, heading_rad=-2.0, bearing_rad=1.0, sees_target=False, rate_rad_s=RATE)
    assert yaw == pytest.approx(1.0) and st == SearchState("face", 10.0, 1.0)
    yaw, st = search_yaw(st, 10.5, heading_rad=0.0, bearing_rad=1.0, sees_target=False, rate_rad_s=RATE)
    assert yaw == pytest.approx(1.0) and st.phase == "face"  # not there yet
    yaw, st = search_yaw(st, 11.0, heading_rad=1.0 - 0.5 * FACE_TOL_RAD, bearing_rad=1.0, sees_target=False,
                         rate_rad_s=RATE)
    assert st == SearchState("sweep", 11.0, 1.0) and yaw == pytest.approx(1.0)
    yaw, st = search_yaw(st, 13.0, heading_rad=1.5, bearing_rad=1.0, sees_target=False, rate_rad_s=RATE)
    assert yaw == pytest.approx(1.0 + 2.0 * RATE)
    yaw, _ = search_yaw(st, 11.0 + 2 * math.pi / RATE + 0.5, heading_rad=0.0, bearing_rad=1.0, sees_target=False,
                        rate_rad_s=RATE)
    assert yaw == pytest.approx(1.0 + 0.5 * RATE)  # round and round, wrapped
    yaw, _ = search_yaw(SearchState("sweep", 0.0, 3.0), 1.0, 0.0, 0.0, False, rate_rad_s=-RATE)
    assert yaw == pytest.approx(3.0 - RATE)  # negative: clockwise


def test_a_vehicle_that_never_faces_it_sweeps_after_face_max_s() -> None:
    _, st = search_yaw(None, 0.0, heading_rad=0.0, bearing_rad=math.pi, sees_target=False, rate_rad_s=RATE)
    _, st = search_yaw(st, FACE_MAX_S - 0.1, 0.0, math.pi, False, RATE)
    assert st.phase == "face"
    _, st = search_yaw(st, FACE_MAX_S, 0.0, math.pi, False, RATE)
    assert st.phase == "sweep"


def test_an_agent_that_ranges_keeps_its_heading_then_faces_the_estimate_again() -> None:
    st = SearchState("sweep", 0.0, 0.0)
    yaw, st = search_yaw(st, 2.0, heading_rad=1.2, bearing_rad=0.3, sees_target=True, rate_rad_s=RATE)
    assert yaw == pytest.approx(1.2) and st == SearchState("look", 2.0, 1.2)
    yaw, st = search_yaw(st, 2.5, heading_rad=1.25, bearing_rad=0.3, sees_target=True, rate_rad_s=RATE)
    assert yaw == pytest.approx(1.2)  # the heading of its first sight, not the one it drifted to
    yaw, st = search_yaw(st, 3.0, heading_rad=1.25, bearing_rad=0.3, sees_target=False, rate_rad_s=RATE)
    assert st == SearchState("face", 3.0, 0.3) and yaw == pytest.approx(0.3)


def test_an_estimate_without_information_is_not_faced() -> None:
    yaw, st = search_yaw(None, 5.0, heading_rad=2.0, bearing_rad=None, sees_target=False, rate_rad_s=-RATE)
    assert st == SearchState("sweep", 5.0, 2.0) and yaw == pytest.approx(2.0)
    yaw, st = search_yaw(st, 6.0, heading_rad=1.5, bearing_rad=None, sees_target=False, rate_rad_s=-RATE)
    assert yaw == pytest.approx(2.0 - RATE) and st.t0_s == 5.0
    # once the estimate is informed, a sweep under way goes on (it started from the heading, not the estimate)
    yaw, st = search_yaw(st, 7.0, heading_rad=1.0, bearing_rad=0.0, sees_target=False, rate_rad_s=-RATE)
    assert st.phase == "sweep" and yaw == pytest.approx(2.0 - 2 * RATE)


def test_the_others_face_a_sighting_then_sweep_round_it() -> None:
    assert sighting((1.0, 2.0), math.pi / 2, 3.0) == pytest.approx((1.0, 5.0))
    st = SearchState("sweep", 0.0, 0.0)
    yaw, st = search_yaw(st, 1.0, heading_rad=2.0, bearing_rad=0.5, sees_target=False, rate_rad_s=RATE,
                         sighting_rad=-1.0)
    assert yaw == pytest.approx(-1.0) and st == SearchState("sight", 1.0, -1.0)
    yaw, st = search_yaw(st, 2.0, 2.0, 0.5, False, RATE, sighting_rad=-0.9)  # it follows the sighting as it moves
    assert yaw == pytest.approx(-0.9)
    yaw, st = search_yaw(st, 1.0 + FACE_MAX_S + 1.0, 2.0, 0.5, False, RATE, sighting_rad=-0.9)
    assert yaw == pytest.approx(-0.9 + RATE)  # in vain for FACE_MAX_S: it sweeps round it
    yaw, st = search_yaw(st, 7.0, 2.0, 0.5, False, RATE)  # the other lost it too: face the estimate again
    assert st == SearchState("face", 7.0, 0.5) and yaw == pytest.approx(0.5)
    yaw, st = search_yaw(st, 7.5, 2.0, 0.5, True, RATE, sighting_rad=-0.9)  # its own range comes first
    assert st.phase == "look" and yaw == pytest.approx(2.0)
