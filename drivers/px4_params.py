"""Which PX4 failsafe parameter values are safe to fly with this ground station. Pure.

The ground station holds and lands a vehicle on its own when commands stop (the link's watchdog),
but if the whole laptop or its link dies the autopilot's failsafes are all that is left: they must
bring the vehicle down or home, never cut its motors and never wait long. Values (PX4 1.14+):

- ``COM_OF_LOSS_T`` [s]: set-points missing this long count as an offboard loss. Safe: (0, 3].
- ``COM_OBL_RC_ACT``: the action on an offboard loss: 0 position, 1 altitude, 2 manual (without RC
  these three become RTL), 3 return, 4 land, 5 hold, 6 terminate, 7 disarm. Unsafe: 6 and 7 (the
  vehicle falls).
- ``NAV_DLL_ACT``: the action on a lost ground data link: 0 disabled, 1 hold, 2 return, 3 land,
  5 terminate, 6 lockdown. Unsafe: 5 and 6.
- ``GF_ACTION``: the geofence breach action: 0 none, 1 warning, 2 hold, 3 return, 4 terminate,
  5 land. Unsafe: 4.
"""

from __future__ import annotations

import math

PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_DLL_ACT", "GF_ACTION")
MAX_OFFBOARD_LOSS_S = 3.0

_UNSAFE_ACTIONS: dict[str, dict[int, str]] = {
    "COM_OBL_RC_ACT": {6: "terminate: the motors stop and the vehicle falls",
                       7: "disarm: the motors stop and the vehicle falls"},
    "NAV_DLL_ACT": {5: "terminate: the motors stop and the vehicle falls",
                    6: "lockdown: the motors stop and the vehicle falls"},
    "GF_ACTION": {4: "terminate: the motors stop and the vehicle falls"},
}


def judge(name: str, value: float | None) -> tuple[bool, str]:
    """(safe, why) for one parameter's value; None (no reply) is not safe: it cannot be checked."""
    if value is None:
        return False, "no reply (cannot be checked)"
    if not math.isfinite(value):
        return False, f"{value!r} is not a number"
    if name == "COM_OF_LOSS_T":
        if not 0 < value <= MAX_OFFBOARD_LOSS_S:
            return False, (f"{value:g} s: must be in (0, {MAX_OFFBOARD_LOSS_S:g}] s, or a vehicle whose ground "
                           "station died keeps flying its last set-point that long")
        return True, f"{value:g} s"
    bad = _UNSAFE_ACTIONS.get(name, {}).get(int(value))
    if bad is not None:
        return False, f"{value:g} ({bad})"
    return True, f"{value:g}"
