"""Coordinate frames: vehicle local frames <-> the ground station's world frame. Pure.

World frame: right-handed, x east, y north, z up [m]; yaw counter-clockwise from +x
(east) [rad], wrapped to (-pi, pi].

Each vehicle reports and accepts positions, velocities and yaws in its own local
frame. :class:`FrameParams` describes that frame relative to the world:

* ``convention`` -- how the vehicle's axes are laid out:

  - ``"enu"``: a right-handed z-up frame used as is (ENU, or a Tello-style take-off
    frame x forward / y left / z up); yaw counter-clockwise from its +x.
  - ``"ned"``: x north, y east, z down, yaw clockwise from north (PX4 / ArduPilot
    local frames). A ned vector (n, e, d) is first made z-up as (e, n, -d) and a
    ned yaw psi becomes pi/2 - psi.

* ``yaw_rad`` -- rotation about world z, counter-clockwise [rad], of the vehicle
  frame *after* its convention has been made z-up.
* ``origin_m`` -- where the vehicle frame's origin lies, in world coordinates [m].

vehicle -> world is therefore: convention to z-up, rotate by ``yaw_rad``, translate
by ``origin_m`` (velocities: no translation). A ``ned`` frame with zero yaw and
origin is a PX4 local frame whose north is world north, sharing the world origin.

Body-frame helpers (:func:`world_to_body`, :func:`body_to_world`) convert horizontal
velocities between a horizontal frame and the vehicle's body (forward, left).

Everything works on plain floats and tuples; no I/O, no project imports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

Vec3 = tuple[float, float, float]

FRAME_CONVENTIONS: Final[tuple[str, str]] = ("enu", "ned")

_TAU: Final[float] = 2.0 * math.pi
_HALF_PI: Final[float] = 0.5 * math.pi


def wrap_angle(a: float) -> float:
    """Wrap an angle [rad] to (-pi, pi].

    An angle already in (-pi, pi] is returned unchanged (bitwise). A non-finite
    input gives NaN (it propagates, like the rest of the float arithmetic here).
    """
    if -math.pi < a <= math.pi:
        return a
    if not math.isfinite(a):
        return math.nan
    r = math.remainder(a, _TAU)  # exact, in [-pi, pi]
    if r <= -math.pi:
        r += _TAU
    return r


def _finite_float(field: str, value: object) -> float:
    if isinstance(value, bool):
        raise ValueError(f"FrameParams.{field} must be a finite number, got {value!r}")
    try:
        f = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"FrameParams.{field} must be a finite number, got {value!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"FrameParams.{field} must be a finite number, got {value!r}")
    return f


@dataclass(frozen=True)
class FrameParams:
    """A vehicle's local frame relative to the world frame (see the module docstring).

    Attributes:
        origin_m: the vehicle frame's origin in the world frame (x east, y north, z up) [m].
        yaw_rad: rotation about world z, counter-clockwise [rad], of the vehicle frame
            after its convention has been made z-up.
        convention: one of :data:`FRAME_CONVENTIONS` (``"enu"`` or ``"ned"``).

    Raises:
        ValueError: on an unknown convention or a non-finite / non-numeric number;
            the message names the field and the value.
    """

    origin_m: Vec3 = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    convention: str = "enu"

    def __post_init__(self) -> None:
        if self.convention not in FRAME_CONVENTIONS:
            raise ValueError(f"FrameParams.convention must be one of {FRAME_CONVENTIONS}, got {self.convention!r}")
        try:
            n = len(self.origin_m)
        except TypeError:
            n = -1
        if n != 3:
            raise ValueError(f"FrameParams.origin_m must be 3 finite numbers [m], got {self.origin_m!r}")
        try:
            origin = tuple(_finite_float("origin_m", v) for v in self.origin_m)
        except ValueError:
            raise ValueError(f"FrameParams.origin_m must be 3 finite numbers [m], got {self.origin_m!r}") from None
        object.__setattr__(self, "origin_m", origin)
        object.__setattr__(self, "yaw_rad", _finite_float("yaw_rad", self.yaw_rad))


class VehicleFrame:
    """Converts between one vehicle's local frame and the world frame.

    Positions [m], velocities [m/s] and yaws [rad]; vehicle-side values are in the
    vehicle's convention (``enu``: as is; ``ned``: north, east, down, yaw clockwise
    from north), world-side values are x east, y north, z up, yaw counter-clockwise
    from east. Yaws are returned wrapped to (-pi, pi].
    """

    __slots__ = ("_c", "_identity", "_ned", "_ox", "_oy", "_oz", "_s", "_yaw", "_yaw_offset", "params")

    def __init__(self, params: FrameParams) -> None:
        self.params = params
        self._ned = params.convention == "ned"
        self._c = math.cos(params.yaw_rad)
        self._s = math.sin(params.yaw_rad)
        self._ox, self._oy, self._oz = params.origin_m
        self._yaw = params.yaw_rad
        # ned: yaw_world = (pi/2 + yaw_rad) - psi ; enu: yaw_world = yaw_rad + yaw_vehicle
        self._yaw_offset = _HALF_PI + params.yaw_rad if self._ned else params.yaw_rad
        self._identity = (
            not self._ned and params.yaw_rad == 0.0 and self._ox == 0.0 and self._oy == 0.0 and self._oz == 0.0
        )

    def __repr__(self) -> str:
        return f"VehicleFrame({self.params!r})"

    @property
    def is_identity(self) -> bool:
        """True when vehicle and world frames coincide (enu, zero yaw, zero origin); outputs then equal inputs."""
        return self._identity

    # -- vectors -------------------------------------------------------------------------------------------------

    def _rot_to_world(self, v: Vec3) -> Vec3:
        x, y, z = v
        if self._ned:
            x, y, z = y, x, -z  # (n, e, d) -> (e, n, up)
        c, s = self._c, self._s
        return (c * x - s * y, s * x + c * y, z)

    def _rot_to_vehicle(self, x: float, y: float, z: float) -> Vec3:
        c, s = self._c, self._s
        xv, yv = c * x + s * y, -s * x + c * y
        if self._ned:
            return (yv, xv, -z)  # (e, n, up) -> (n, e, d)
        return (xv, yv, z)

    def position_to_world(self, p: Vec3) -> Vec3:
        """Vehicle-frame position [m] -> world position (x east, y north, z up) [m]."""
        if self._identity:
            return (float(p[0]), float(p[1]), float(p[2]))
        x, y, z = self._rot_to_world(p)
        return (x + self._ox, y + self._oy, z + self._oz)

    def position_to_vehicle(self, p_world: Vec3) -> Vec3:
        """World position (x east, y north, z up) [m] -> vehicle-frame position [m]."""
        if self._identity:
            return (float(p_world[0]), float(p_world[1]), float(p_world[2]))
        x, y, z = p_world
        return self._rot_to_vehicle(x - self._ox, y - self._oy, z - self._oz)

    def velocity_to_world(self, v: Vec3) -> Vec3:
        """Vehicle-frame velocity [m/s] -> world velocity [m/s]. Rotation and convention only, no translation."""
        if self._identity:
            return (float(v[0]), float(v[1]), float(v[2]))
        return self._rot_to_world(v)

    def velocity_to_vehicle(self, v_world: Vec3) -> Vec3:
        """World velocity [m/s] -> vehicle-frame velocity [m/s]. Rotation and convention only, no translation."""
        if self._identity:
            return (float(v_world[0]), float(v_world[1]), float(v_world[2]))
        x, y, z = v_world
        return self._rot_to_vehicle(x, y, z)

    # -- yaw -----------------------------------------------------------------------------------------------------

    def yaw_to_world(self, yaw_vehicle_rad: float) -> float:
        """Vehicle yaw [rad] (enu: ccw from its +x; ned: cw from north) -> world yaw, ccw from east, in (-pi, pi]."""
        if self._ned:
            return wrap_angle(self._yaw_offset - yaw_vehicle_rad)
        if self._identity:
            return wrap_angle(yaw_vehicle_rad)
        return wrap_angle(yaw_vehicle_rad + self._yaw_offset)

    def yaw_to_vehicle(self, yaw_world_rad: float) -> float:
        """World yaw [rad], ccw from east -> vehicle yaw (enu: ccw from its +x; ned: cw from north), in (-pi, pi]."""
        if self._ned:
            return wrap_angle(self._yaw_offset - yaw_world_rad)
        if self._identity:
            return wrap_angle(yaw_world_rad)
        return wrap_angle(yaw_world_rad - self._yaw_offset)


IDENTITY: Final[VehicleFrame] = VehicleFrame(FrameParams())
"""The world frame itself: every conversion returns its input."""


# -- body frame --------------------------------------------------------------------------------------------------


def world_to_body(vx_mps: float, vy_mps: float, heading_rad: float) -> tuple[float, float]:
    """Horizontal velocity (vx, vy) [m/s] -> body (forward, left) [m/s].

    ``heading_rad`` is the vehicle's heading in the same horizontal frame as (vx, vy),
    counter-clockwise from that frame's +x [rad]: forward = c*vx + s*vy,
    left = -s*vx + c*vy.

    Use the vehicle's heading at the instant the command is sent, not its take-off
    heading: a body command is interpreted relative to where the vehicle points *now*,
    so a stale heading sends it in a rotated (wrong) direction.
    """
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return (c * vx_mps + s * vy_mps, -s * vx_mps + c * vy_mps)


def body_to_world(forward_mps: float, left_mps: float, heading_rad: float) -> tuple[float, float]:
    """Body (forward, left) [m/s] -> horizontal velocity (vx, vy) [m/s]; inverse of :func:`world_to_body`.

    ``heading_rad`` is the vehicle's heading in the (vx, vy) frame, counter-clockwise
    from its +x [rad], taken at the instant of sending (not the take-off heading):
    vx = c*forward - s*left, vy = s*forward + c*left.
    """
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return (c * forward_mps - s * left_mps, s * forward_mps + c * left_mps)
