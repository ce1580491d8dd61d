"""Which ArduCopter failsafe parameter values are safe to fly with this ground station. Pure.

As for PX4 (:mod:`groundstation.drivers.px4_params`): the link's watchdog holds and lands a vehicle
when our commands stop, but if this laptop or its link dies only the autopilot's own failsafes are
left, and ArduPilot's defaults leave them **off**. Values (ArduCopter 4.x):

- ``FS_GCS_ENABLE``: the action when GCS heartbeats stop for FS_GCS_TIMEOUT: 0 disabled (the
  default), 1 RTL, 2 continue a mission in AUTO (else RTL), 3 SmartRTL or RTL, 4 SmartRTL or land,
  5 land, 6 auto DO_LAND_START or RTL, 7 brake or land. Unsafe: 0 (a vehicle whose ground station
  died hovers in GUIDED until its battery failsafe), and any value not listed.
- ``GUID_TIMEOUT`` [s]: a GUIDED velocity target older than this is dropped and the vehicle stops.
  Safe: (0, 3] (ArduPilot's own range is 0.1..5; the default is 3).
- ``FENCE_ENABLE``: 0 off (the default), 1 on. Unsafe: 0 (nothing bounds a vehicle that flies off
  on a bad position estimate or a bad command; set FENCE_TYPE, FENCE_RADIUS, FENCE_ALT_MAX too).
"""

from __future__ import annotations

import math

PARAMS = ("FS_GCS_ENABLE", "GUID_TIMEOUT", "FENCE_ENABLE")
MAX_GUIDED_TIMEOUT_S = 3.0

_FS_GCS_ACTIONS = {1: "RTL", 2: "continue in AUTO, else RTL", 3: "SmartRTL or RTL", 4: "SmartRTL or land", 5: "land",
                   6: "DO_LAND_START or RTL", 7: "brake or land"}

RECOMMENDED: dict[str, float] = {"FS_GCS_ENABLE": 1, "GUID_TIMEOUT": 3.0, "FENCE_ENABLE": 1}
"""Values that pass (what docs/drivers/ardupilot.md recommends; FS_GCS_ENABLE 5, land, passes too)."""


def judge(name: str, value: float | None) -> tuple[bool, str]:
    """(safe, why) for one parameter's value; None (no reply) is not safe: it cannot be checked."""
    if value is None:
        return False, "no reply (cannot be checked)"
    if not math.isfinite(value):
        return False, f"{value!r} is not a number"
    if name == "GUID_TIMEOUT":
        if not 0 < value <= MAX_GUIDED_TIMEOUT_S:
            return False, (f"{value:g} s: must be in (0, {MAX_GUIDED_TIMEOUT_S:g}] s, or a vehicle whose ground "
                           "station died keeps flying its last velocity that long")
        return True, f"{value:g} s"
    if name == "FS_GCS_ENABLE":
        if value == 0:
            return False, ("0 (disabled): a vehicle whose ground station died hovers in GUIDED until its battery "
                           "failsafe; set 1 (RTL) or 5 (land)")
        act = _FS_GCS_ACTIONS.get(int(value)) if value == int(value) else None
        if act is None:
            return False, f"{value:g}: not an ArduCopter GCS failsafe action"
        return True, f"{value:g} ({act})"
    if name == "FENCE_ENABLE":
        if value == 0:
            return False, "0 (no geofence): set FENCE_ENABLE 1 with FENCE_TYPE, FENCE_RADIUS and FENCE_ALT_MAX"
        return True, f"{value:g} (on)"
    return True, f"{value:g}"
