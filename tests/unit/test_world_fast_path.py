"""The SITL world's array fast path (``SimWorld(fast=True)``, the default) steps every vehicle exactly as the
per-vehicle path (``fast=False``: :meth:`SimVehicle.integrate` one by one) does, to the last bit: positions,
velocities, headings, flags, the landings and their report, through take-offs (instant and climbing), response
lag, body-frame set-points, landings, emergency stops, in-place writes, reassigned arrays, a vehicle added
between steps, substeps and lockstep's one-step ticks."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from groundstation.core.target import TargetParams
from groundstation.sitl.world import SimVehicle, SimWorld


def _world(fast: bool, n: int, substeps: int, lag_s: float = 0.3) -> SimWorld:
    vehicles = {f"v{i}": SimVehicle(f"v{i}", np.array([1.5 * i, -0.7 * i, 0.0]), yaw_rad=0.1 * i,
                                    response_lag_s=lag_s if i % 3 == 1 else 0.0) for i in range(n)}
    return SimWorld(dt_s=0.1, vehicles=vehicles, targets={"t": TargetParams()}, seed=3, substeps=substeps,
                    fast=fast)


def _state(w: SimWorld) -> list[object]:
    out: list[object] = []
    for aid, v in w.vehicles.items():
        out.append((aid, v.position_m.tobytes(), v.velocity_mps.tobytes(), v.commanded_mps.tobytes(),
                    float(v.yaw_rad).hex(), v.commanded_yaw_rad, v.flying, v.landing, v.armed, v.climb_to_m,
                    None if v.body_mps is None else v.body_mps.tobytes(), v.yaw_rate_rad_s))
    return out


def _op(k: int, rng: np.random.Generator, w: SimWorld) -> None:
    """The k-th event of the scenario (the same draws for both worlds)."""
    vs = list(w.vehicles.values())
    for i, v in enumerate(vs):
        r = rng.random()
        if k == 1 and i % 4 != 3:  # take off: instant (in place), or climbing
            v.armed = v.flying = True
            if i % 5 == 2:
                v.climb_to_m, v.climb_mps = 1.0, 0.8
            else:
                v.position_m[2] = 1.0
        elif v.flying and not v.landing and r < 0.5:
            c = rng.normal(0.0, 2.0, 3)
            yaw = None if r < 0.1 else float(rng.uniform(-3, 3))
            v.command((float(c[0]), float(c[1]), float(c[2])), yaw)
        elif v.flying and r < 0.55:
            v.command_body(float(rng.normal()), float(rng.normal()), 0.1, float(rng.normal()))
        elif v.flying and r < 0.58 and k > 6:
            v.landing = True
        elif v.flying and r < 0.59 and k > 6:  # an emergency stop between steps
            v.flying = v.landing = v.armed = False
            v.position_m[2] = 0.0
        elif r < 0.6:
            v.position_m = v.position_m + np.array([0.01, 0.0, 0.0])  # a reassigned array
        elif r < 0.61 and not v.flying and k > 10:  # up again after a landing
            v.armed = v.flying = True
            v.position_m[2] = 0.5
    if k == 12:
        w.vehicles["late"] = SimVehicle("late", np.array([9.0, 9.0, 1.0]), flying=True, armed=True)
        w.vehicles["late"].command((0.3, 0.2, 0.0), 1.0)


@pytest.mark.parametrize("substeps", [1, 10])
@pytest.mark.parametrize("stepper", ["substep", "advance"])
def test_the_fast_path_is_the_per_vehicle_path_bit_for_bit(substeps: int, stepper: str) -> None:
    worlds = [_world(True, 13, substeps), _world(False, 13, substeps)]
    rngs = [np.random.default_rng(7), np.random.default_rng(7)]
    for k in range(40):
        for w, rng in zip(worlds, rngs, strict=True):
            _op(k, rng, w)
            if stepper == "advance":
                w.advance()
            else:
                for _ in range(int(rng.integers(1, substeps + 1))):
                    w.substep()
        fast, ref = worlds
        assert fast.tick == ref.tick and fast.t_s == ref.t_s
        assert _state(fast) == _state(ref), f"the worlds differ after event {k}"
        assert fast.landings == ref.landings
        if k % 9 == 0:
            assert fast.landing_report() == ref.landing_report()
    assert worlds[0].landing_report() == worlds[1].landing_report()
    assert worlds[0].landings, "the scenario landed no vehicle: it tests too little"


def test_a_vehicle_stepped_by_another_world_turns_the_fast_path_off_and_stays_right() -> None:
    shared = SimVehicle("s", np.array([0.0, 0.0, 1.0]), flying=True, armed=True)
    first = SimWorld(dt_s=0.1, vehicles={"s": shared}, targets={}, seed=0)
    assert first.tracks_assignments
    second = SimWorld(dt_s=0.1, vehicles={"s": shared}, targets={}, seed=0)
    assert not second.tracks_assignments  # one world reads a vehicle's assignments, not two
    shared.command((1.0, 0.0, 0.0), None)
    first.advance()
    second.advance()
    assert shared.position_m.tolist() == [0.2, 0.0, 1.0]


def test_assignments_are_reported_to_a_watcher_and_in_place_writes_reach_the_arrays() -> None:
    w = _world(True, 3, 10)
    q = w.watch_assignments()
    assert sorted(q) == ["v0", "v1", "v2"]  # everything counts as changed at first
    q.clear()
    v = w.vehicles["v1"]
    v.flying = True
    v.command((1.0, 0.0, 0.0), 0.5)
    assert set(q) == {"v1"}
    q.clear()
    w.substep()
    p = v.position_m
    p[2] = 2.0  # in place, as a SITL take-off does: the next step starts from it
    w.substep()
    assert v.position_m[2] == 2.0 and not q  # stepping the vehicle on the fast path assigns nothing
    ref = SimVehicle("r", np.array([3.0, -2.1, 2.0]), response_lag_s=0.3, flying=True)
    ref.velocity_mps = v.velocity_mps.copy()
    ref.command((1.0, 0.0, 0.0), 0.5)
    ref.position_m = v.position_m.copy()
    w.substep()
    ref.integrate(0.01)
    assert v.position_m.tobytes() == ref.position_m.tobytes() and math.isclose(v.yaw_rad, 0.5)


def _run(make: Callable[[], SimWorld]) -> bytes:
    w = make()
    for v in w.vehicles.values():
        v.flying = True
        v.command((0.5, -0.25, 0.0), 0.3)
    for k in range(25):
        w.advance() if k % 2 else [w.substep() for _ in range(w.substeps)]
    return b"".join(v.position_m.tobytes() for v in w.vehicles.values())


@pytest.mark.parametrize("lag_s", [0.0, 0.3])
def test_lockstep_ticks_and_substeps_of_a_whole_flying_swarm_are_the_same_either_way(lag_s: float) -> None:
    """x(k+1) = x(k) + u: the lockstep tick of constant commands is one step of dt on both paths (and, with a
    response lag, ten substeps); every vehicle flying without lag is the all-at-once case."""
    assert _run(lambda: _world(True, 6, 10, lag_s)) == _run(lambda: _world(False, 6, 10, lag_s))


def test_a_set_point_is_clipped_as_np_clip_clips_it() -> None:
    rng = np.random.default_rng(4)
    lim = 5.0
    odd = [lim, -lim, 0.0, -0.0, math.nan, math.inf, -math.inf, 5.000000000000001, -4.999999999999999]
    values = [*odd, *rng.normal(0.0, 6.0, 300).tolist(), 3, True]
    for i in range(0, len(values) - 2):
        v = values[i:i + 3]
        ref = np.clip(np.array(v, dtype=float), -lim, lim)
        got = SimVehicle("c", np.zeros(3), max_axis_speed_mps=lim)
        got.command((v[0], v[1], v[2]), None)
        assert got.commanded_mps.tobytes() == ref.tobytes() and got.commanded_mps.dtype == ref.dtype
        got.command_body(v[0], v[1], v[2], 0.0)
        assert got.body_mps is not None and got.body_mps.tobytes() == ref.tobytes()


def test_a_world_nobody_steps_does_not_grow_with_its_vehicles_assignments() -> None:
    """An emulator steps its vehicles itself (``integrate``) in a world it only senses with: the world's queue
    of vehicles to read again holds each vehicle once, however often it is assigned to."""
    w = _world(True, 3, 10)
    v = w.vehicles["v0"]
    v.flying = True
    for _ in range(500):
        v.command((0.1, 0.0, 0.0), None)
        v.integrate(0.01)
    assert len(w._dirty) <= 3
    w.substep()  # and a step after all that reads v0 again
    ref = SimVehicle("r", v.position_m.copy(), velocity_mps=v.velocity_mps.copy(), flying=True, yaw_rad=v.yaw_rad)
    ref.command((0.1, 0.0, 0.0), None)
    v.command((0.1, 0.0, 0.0), None)
    w.substep()
    ref.integrate(0.01)
    assert v.position_m.tobytes() == ref.position_m.tobytes()
