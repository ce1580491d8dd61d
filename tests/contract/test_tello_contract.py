"""The Tello driver passes the contract suite (issue 7): djitellopy against the Tello emulator on loopback.

The ``tello`` factory (``factories_tello.py``) is not in ``SHIPPED``: in one process its 58 checks take about
235 s of wall time, almost all of it the suite's own real-time windows (take-offs, the watchdog's ``land_after_s``,
turns) while the CPU idles (about 8 s of CPU in all). This test runs the same suite against it in :data:`SHARDS`
subprocesses at once (``GS_CONTRACT_FACTORIES=tello``, each given its share of the collected test ids, balanced
by :data:`COST_S`), each with its own djitellopy ports, emulator command port and Zenoh ports, and asserts from
their JUnit reports that every collected check ran once and none failed. Nothing is shortened: the same
windows, the same djitellopy over real UDP, only side by side.

The other emulator factories (``mavlink``, ``mavsdk``, ``ardupilot``: about 4 min each in one process) could be
run the same way with :func:`run_sharded` (and a cost table of their own); they are not here (the budget).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from contract.factories import FACTORIES_ENV
from contract.test_mutants_are_caught import Results, run_jobs

pytest.importorskip("djitellopy", reason="the tello extra (djitellopy) is not installed")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
SUITE = HERE / "test_driver_contract.py"
SHARDS = 10
"""Subprocesses at once (each mostly sleeps): 32 s of wall time with 10 (the longest test alone is 9.4 s; each
subprocess's start-up costs about 1.5 s of CPU), 37 s with 8, measured on this 2-core machine at load 1.7-1.9."""
TIMEOUT_S = 180.0
COST_S: dict[str, float] = {
    "test_the_watchdog_lands_land_after_s_after_the_deadline": 9.4,
    "test_the_watchdog_lands_land_after_s_after_take_off_if_no_command_comes": 9.2,
    "test_the_direction_is_right_at_any_heading": 8.3,
    "test_land_returns_at_once_is_idempotent_and_lands_where_it_is": 6.8,
    "test_the_vehicles_of_one_link_are_independent": 6.5,
    "test_losing_the_service_holds_at_once_then_lands": 6.6,
    "test_a_yaw_set_point_is_reached_and_none_keeps_the_heading": 5.6,
    "test_a_stream_of_fresh_commands_keeps_it_flying_past_land_after_s": 5.4,
    "test_the_direction_is_right_while_turning": 5.4,
    "test_control_calls_do_not_block": 5.4,
    "test_fresh_hold_commands_keep_it_hovering_past_land_after_s": 5.3,
    "test_shutdown_holds_and_lands_every_vehicle": 5.3,
    "test_a_land_command_lands_only_that_vehicle_and_it_stays_landed": 5.3,
    "test_declaring_vehicles_does_no_io_and_an_unreachable_vehicle_fails_connect": 5.1,
    "test_the_speed_is_clamped_to_the_vehicles_limits": 3.3,
    "test_takeoff_all_and_land_all_run_every_vehicle_at_once": 4.6,
    "test_a_command_during_landing_does_not_stop_the_landing": 4.6,
    "test_shutdown_with_wait_returns_once_every_vehicle_is_down": 4.5,
    "test_hold_stops_the_vehicle_at_once_and_it_hovers": 4.4,
    "test_a_command_stops_at_its_deadline_with_no_further_call": 3.8,
    "test_a_command_is_flown_on_arrival_until_its_ttl_then_the_vehicle_holds": 3.6,
    "test_a_stalled_host_cannot_keep_a_vehicle_flying": 3.6,
    "test_ranges_are_the_true_distances_to_the_targets_they_name": 3.5,
    "test_velocity_moves_each_vehicle_in_its_commanded_world_direction": 3.3,
    "test_a_command_stops_at_its_deadline_even_if_the_host_loop_does_not_run": 3.2,
    "test_the_host_publishes_what_the_vehicles_push_in_the_world_frame": 3.0,
    "test_a_non_finite_command_raises_driver_error_and_changes_nothing": 2.8,
}
"""Wall time of each contract test against the tello factory [s] (setup + call, measured in one process with
``--durations``; for balancing the shares only: a wrong figure costs wall time, not correctness). Others: 2 s."""

pytestmark = [pytest.mark.skipif(bool(os.environ.get(FACTORIES_ENV)),
                                 reason="runs the suite itself; not inside a run on chosen factories"),
              pytest.mark.slow]


def collect(factory: str) -> list[str]:
    """The contract suite's test ids against ``factory`` (``pytest --collect-only`` in a subprocess)."""
    env = {**os.environ, FACTORIES_ENV: factory}
    out = subprocess.run([sys.executable, "-m", "pytest", str(SUITE), "-q", "--collect-only", "-p", "no:cacheprovider"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=60.0)
    ids = [line.strip() for line in out.stdout.splitlines() if "::" in line]
    assert out.returncode == 0 and ids, f"collecting the {factory} contract suite failed:\n{out.stdout[-3000:]}"
    return ids


def shares(ids: list[str], n: int, cost_s: dict[str, float]) -> list[list[str]]:
    """``ids`` in ``n`` shares of about equal cost: longest first, each to the cheapest share so far."""
    def cost(test_id: str) -> float:
        return cost_s.get(test_id.split("::")[-1].split("[")[0], 2.0)

    out: list[list[str]] = [[] for _ in range(n)]
    load = [0.0] * n
    for test_id in sorted(ids, key=cost, reverse=True):
        k = load.index(min(load))
        out[k].append(test_id)
        load[k] += cost(test_id)
    return [s for s in out if s]


def run_sharded(factory: str, shards: int, tmp: Path, cost_s: dict[str, float]) -> tuple[Results, int, list[str]]:
    """The contract suite against ``factory`` in ``shards`` subprocesses at once: the results, how many tests were
    collected, and each subprocess's output."""
    ids = collect(factory)
    jobs = [(factory, share) for share in shares(ids, shards, cost_s)]
    results, logs = run_jobs(jobs, tmp, TIMEOUT_S, extra=("--durations=5",))
    return results, len(ids), logs


def test_the_tello_driver_passes_the_contract_suite(tmp_path: Path) -> None:
    res, collected, logs = run_sharded("tello", SHARDS, tmp_path, COST_S)
    failed = res.failed.get("tello", {})
    detail = "\n".join(f"  {t}: {why}" for t, why in sorted(failed.items()))
    tails = "\n".join(out[-2500:] for out in logs) if failed else ""
    assert not failed, f"the tello driver failed {len(failed)} contract checks:\n{detail}\n{tails}"
    assert res.ran.get("tello", 0) == collected, f"ran {res.ran.get('tello', 0)} of the {collected} contract checks"
