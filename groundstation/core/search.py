"""The search of a team that holds for want of ranges (``service.search_yaw_rate_rad_s``). Pure, time as argument.

A team with fewer than two usable ranges for ``service.ranges_lost_hold_s`` holds position. With a camera a
vehicle held facing away from the target would never range it again, so while it holds each agent turns in place
(zero velocity, yaw only):

1. **face** the estimate (the bearing from the agent to the team's estimate), until its heading is within
   ``FACE_TOL_RAD`` of it or ``FACE_MAX_S`` has passed (a vehicle that cannot yaw never gets there); an estimate
   that holds no information yet (a team that never ranged) is not faced: the sweep starts from the heading;
2. **sweep**: from that bearing, round at ``rate_rad_s`` (counter-clockwise when positive), on and on (the service
   turns a team's agents alternately both ways, so that two of them side by side cover the circle in half the
   time);
3. **look**: an agent with a fresh range of its own keeps the heading it had when that range came (the target
   is in its picture), until its ranges stop; it then faces the estimate again;
4. **sight**: while another agent of the team looks, the others face its *sighting*, the point its range reaches
   along its heading (:func:`sighting`; the target is within the camera's +-35 deg of that line, so within
   ``range x tan 35 deg`` of the point), rather than an estimate that one range cannot fix; after ``FACE_MAX_S``
   in vain they sweep round it.

Angles in the world frame [rad, counter-clockwise from +x]; times on the service's clock [s].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from groundstation.core.frames import wrap_angle

FACE_TOL_RAD = math.radians(10.0)
"""A heading within this of the bearing to the estimate faces it [rad]: the sweep starts."""
FACE_MAX_S = 4.0
"""The sweep starts at the latest this long after the facing did [s] (a 180 deg turn at 90 deg/s takes 2 s)."""


@dataclass(frozen=True)
class SearchState:
    """Where one agent's search is: ``phase`` ("face", "sweep", "look" or "sight") since ``t0_s`` [s], from
    ``yaw0_rad`` [rad, world] (the sweep's start, the heading kept while looking, the bearing to the sighting)."""

    phase: str
    t0_s: float
    yaw0_rad: float


def sighting(position_m: tuple[float, float], heading_rad: float, range_m: float) -> tuple[float, float]:
    """Where an agent at ``position_m`` [m, world xy] heading ``heading_rad`` [rad, world] that ranges the target at
    ``range_m`` [m] sees it: ``range_m`` along its heading [m, world xy]."""
    return (position_m[0] + range_m * math.cos(heading_rad), position_m[1] + range_m * math.sin(heading_rad))


def search_yaw(state: SearchState | None, now_s: float, heading_rad: float, bearing_rad: float | None,
               sees_target: bool, rate_rad_s: float, sighting_rad: float | None = None) -> tuple[float, SearchState]:
    """The yaw set-point [rad, world] of a searching agent now, and its next state.

    state: the agent's search so far (None: it starts now). heading_rad: its heading [rad, world].
    bearing_rad: from it to the team's estimate [rad, world]; None: the estimate holds no information (the sweep
    starts from the heading). sees_target: it has a fresh range of its own. rate_rad_s: the sweep's rate
    [rad/s, ccw]. sighting_rad: the bearing from it to another agent's sighting [rad, world], None: no other agent
    sees the target."""
    if sees_target:
        if state is None or state.phase != "look":
            state = SearchState("look", now_s, wrap_angle(heading_rad))
        return state.yaw0_rad, state
    if sighting_rad is not None:
        if state is None or state.phase != "sight":
            state = SearchState("sight", now_s, sighting_rad)
        swept_s = max(0.0, now_s - state.t0_s - FACE_MAX_S)
        return wrap_angle(sighting_rad + rate_rad_s * swept_s), state
    if bearing_rad is None:
        if state is None or state.phase != "sweep":  # (also after a look or a sight)
            state = SearchState("sweep", now_s, wrap_angle(heading_rad))
        return wrap_angle(state.yaw0_rad + rate_rad_s * (now_s - state.t0_s)), state
    if state is None or state.phase in ("look", "sight"):
        state = SearchState("face", now_s, bearing_rad)
    if state.phase == "face":
        if abs(wrap_angle(heading_rad - bearing_rad)) <= FACE_TOL_RAD or now_s - state.t0_s >= FACE_MAX_S:
            state = SearchState("sweep", now_s, bearing_rad)
        else:
            return wrap_angle(bearing_rad), state
    return wrap_angle(state.yaw0_rad + rate_rad_s * (now_s - state.t0_s)), state
