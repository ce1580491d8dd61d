"""Fault injection on loopback (issue 9, part 5): each test runs one fault once; tests/faults/run_matrix.py
repeats them and prints the table of docs/safety.md ("Fault injection: measured").

The service is a real subprocess (signed with a key from ``groundstation keygen``); the measured vehicles
are SITL vehicles in real time in this process, timed on the world's clock (tests/faults/harness.py).
"""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from faults import harness as h
from faults import links


def _ok(r: h.Result) -> None:
    print(r)
    assert r.ok, "; ".join(r.notes)


def test_service_kill9_mid_flight_holds_at_once_and_lands_land_after_s_later(tmp_path: Path) -> None:
    r = h.service_signal(tmp_path, signal.SIGKILL)
    _ok(r)
    assert r.hold_s is not None and r.hold_s <= h.TTL_S  # the token goes with the process: at once
    assert r.land_s is not None and h.LAND_AFTER_S - 0.1 <= r.land_s


def test_service_kill9_with_mavsdk_vehicles_holds_although_mavsdk_resends_and_lands(tmp_path: Path) -> None:
    """The MAVSDK driver against the MAVLink emulator (about 8 s): MAVSDK re-sends the last set-point at 20 Hz by
    itself, so only zeros may reach the vehicle after the hold, and nothing once its landing began."""
    pytest.importorskip("mavsdk")
    pytest.importorskip("pymavlink")
    r = h.service_signal(tmp_path, signal.SIGKILL, kind="mavsdk")
    _ok(r)
    assert r.hold_s is not None and r.hold_s <= h.TTL_S
    assert r.land_s is not None and h.LAND_AFTER_S - 0.1 <= r.land_s
    sp = r.extra["setpoints_after_fault"]
    assert sp["zero"] > 0 and sp["stale"] == 0 and sp["after_landing"] == 0, sp


def test_service_sigstop_then_sigcont_its_resumed_commands_are_not_flown(tmp_path: Path) -> None:
    r = h.service_signal(tmp_path, signal.SIGSTOP, stop_s=1.2)
    _ok(r)
    assert r.extra["commands_after_fault"] > 0 and r.bad == 0
    assert r.hold_s is not None and r.hold_s >= h.TTL_S - 0.17  # the token stays: the last command's expiry


def test_a_restarted_service_is_not_flown_without_an_operator(tmp_path: Path) -> None:
    r = h.service_restart(tmp_path)
    _ok(r)
    assert r.extra["refused_other_service"] > 0


@pytest.mark.slow
def test_one_driver_process_killed_the_other_team_flies_on(tmp_path: Path) -> None:
    r = h.driver_kill(tmp_path)
    _ok(r)


def test_a_lossy_bus_never_applies_a_command_out_of_order_and_a_returning_link_replays_nothing(
        tmp_path: Path) -> None:
    r = h.bus_lossy(tmp_path)
    _ok(r)
    assert r.extra["replays_refused"] == r.extra["replays_sent"] > 0
    assert r.extra["proxy"]["dropped"] > 0 and r.extra["proxy"]["duplicated"] > 0 and r.extra["proxy"]["held"] > 0
    assert r.bad == 0


@pytest.mark.slow
def test_a_restarted_router_reconnects_and_the_vehicles_wait_for_an_operator(tmp_path: Path) -> None:
    r = h.router_restart(tmp_path)
    _ok(r)
    assert r.extra["commands_after_reconnect"] > 0


# --------------------------------------------------------------------------- the vehicle links


@pytest.mark.slow
def test_a_lossy_tello_link_holds_at_every_deadline_and_lands() -> None:
    r = links.tello_link(cycles=3)
    _ok(r)
    assert r.land_s is not None


@pytest.mark.slow
def test_a_late_tello_rc_from_before_the_deadline_never_outlasts_the_hold() -> None:
    # the bug it found: three rc 0 0 0 0 at the deadline, then nothing; a late rc from before it left the drone
    # flying its last velocity until the landing. Now the zeros go on at the rc rate while it holds.
    r = links.tello_link(faults=links.LATE_RC, cycles=3, directions=("up",))
    _ok(r)
    assert r.hold_s is not None and r.hold_s <= links.LATE_RC.reorder_s + 0.1  # the late rc, then a zero


@pytest.mark.slow
def test_a_lossy_mavlink_link_holds_at_every_deadline_and_lands() -> None:
    pytest.importorskip("pymavlink")
    r = links.mavlink_link(cycles=3)
    _ok(r)
    # the link re-sends NAV_LAND every 0.5 s until the vehicle is seen landing: with 20 % loss each way the
    # first one (or its effect's report) is lost in about a third of the runs (measured: 2.12 s and 2.62 s
    # in two CI runs, 2.20 s worst of 10 in the matrix), so the bound is land_after_s plus two re-sends
    assert r.land_s is not None and r.land_s <= links.LAND_AFTER_S + 2 * 0.5 + 0.3


@pytest.mark.slow
@pytest.mark.xdist_group("px4")  # one worker for every real PX4 (its fixed bus port 7447 too)
@pytest.mark.parametrize("fault", ["kill9", "sigstop"])
@pytest.mark.parametrize("driver", ["pymavlink", "mavsdk"])
def test_service_kill9_or_sigstop_against_a_real_px4(tmp_path: Path, driver: str, fault: str) -> None:
    """Opt-in (GS_FAULTS_PX4=1): about 20 s each and most of a core for PX4; tests/faults/run_matrix.py --only
    px4,px4-mavsdk,px4-sigstop,px4-mavsdk-sigstop. kill -9 takes the service's token: a hold at once; SIGSTOP
    leaves it: the last command runs out (``ttl_s``) and the continued service's commands are not flown. With
    MAVSDK, its stream (which re-sends the last set-point by itself) must stop before PX4 reports the landing."""
    import os

    from faults import px4

    if os.environ.get("GS_FAULTS_PX4") != "1":
        pytest.skip("set GS_FAULTS_PX4=1 (a real PX4 SITL: about 20 s and most of a core)")
    try:
        r = px4.px4_kill9(tmp_path, driver=driver, fault=fault)
    except px4.UnavailableError as exc:
        pytest.skip(str(exc))
    _ok(r)
    bound_s = h.TTL_S if fault == "kill9" else h.TTL_S + h.SLACK_S
    assert r.hold_s is not None and r.hold_s <= bound_s and r.bad == 0
    if driver == "mavsdk":
        assert r.extra["stream_stopped_s"] is not None and r.land_s is not None
        assert r.extra["stream_stopped_s"] <= r.land_s


def test_a_restarted_service_flies_only_after_groundstation_control_resume(tmp_path: Path) -> None:
    r = h.service_restart_resume(tmp_path)
    _ok(r)
    assert r.extra["control"] == 0 and r.bad == 0
