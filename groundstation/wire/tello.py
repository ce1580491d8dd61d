"""The DJI Tello SDK text protocol (SDK 1.3 / 2.0 / 3.0), from bytes. Pure: no sockets, no threads.

What a Tello sends and takes, as measured on real drones (issue 7), in SI units:

* **State strings** (UDP, about 10 Hz, to the client's port 8890): ``key:value;`` pairs ending in
  ``\\r\\n``. SDK 1.3 sends ``pitch roll yaw vgx vgy vgz templ temph tof h bat baro time agx agy agz``;
  SDK 2.0 (EDU) prepends the mission-pad fields ``mid x y z mpry``. :func:`parse_state` turns one
  datagram into a :class:`TelloState`; anything else (truncated, malformed, a stray ``ok`` reply, a
  binary ``0xCC`` packet of the Tello's internal protocol) raises :class:`TelloProtocolError` naming
  what was wrong.
* **Replies** to commands (UDP, from port 8889): ``ok``, ``error ...`` (``error Motor stop``),
  ``unknown command: <cmd>``, or a read value in the firmware's own format, which is *not* the
  guide's: ``height?`` -> ``15dm``, ``tof?`` -> ``875mm``, ``temp?`` -> ``85~88C``,
  ``time?`` -> ``11s``, ``battery?`` -> ``87``. :func:`parse_reply` classifies one,
  :func:`parse_read_reply` turns a read reply into SI.
* **rc**: ``rc a b c d``, each an integer in -100..100: a = left/right (right positive),
  b = forward/backward (forward positive), c = up/down (up positive), d = yaw (clockwise positive).
  :func:`rc_from_body` / :func:`rc_from_world` build it from velocities with a configurable
  :class:`RcScale` (m/s per rc unit; uncalibrated defaults) and clamp it.

Frames and units. The Tello's own axes are x forward, y right, z down and yaw clockwise in degrees
from its heading when the SDK started. This module converts everything to the project's z-up,
counter-clockwise convention (x forward, y left, z up, yaw counter-clockwise [rad]), the
**take-off frame** the Tello driver speaks natively:

* ``pitch``, ``roll``, ``yaw``: degrees -> rad; yaw and roll change sign (counter-clockwise positive,
  right side up positive); pitch keeps the Tello's sign (nose up positive).
* ``vgx``, ``vgy``, ``vgz``: dm/s -> m/s (the evidence: a flight at about 50 cm/s reported about 7),
  in the Tello's start-up frame; ``vy`` and ``vz`` change sign (left and up positive).
* ``h``, ``tof``, ``baro``, mission-pad ``x y z``: cm -> m. ``templ``, ``temph``: deg C.
  ``bat``: percent. ``time``: s (motors on). ``agx agy agz``: 0.001 g -> m/s^2.

Those signs (yaw clockwise, vgy right, vgz down) are the Tello's documented axis convention; they
must be pinned on a real drone by a round trip (``docs/drivers/tello.md``); the emulator
(:mod:`groundstation.sitl.tello_emulator`) speaks exactly what this module parses.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Final

from groundstation.core.frames import body_to_world, world_to_body, wrap_angle

STANDARD_GRAVITY_MPS2: Final[float] = 9.80665
RC_MAX: Final[int] = 100

SDK13_FIELDS: Final[tuple[str, ...]] = (
    "pitch", "roll", "yaw", "vgx", "vgy", "vgz", "templ", "temph", "tof", "h", "bat", "baro", "time",
    "agx", "agy", "agz",
)
"""The fields every state string carries (SDK 1.3 and later), in the firmware's order."""

MISSION_PAD_FIELDS: Final[tuple[str, ...]] = ("mid", "x", "y", "z", "mpry")
"""The fields SDK 2.0+ (Tello EDU) prepends: mission pad id (-1: none), pad-relative x y z [cm], mpry [deg]."""

MAX_STATE_BYTES: Final[int] = 1024

RANGE_FIELD_PREFIX: Final[str] = "rng_"
"""Not a Tello field: ``rng_<target id>:<cm>;`` carries a range to a target measured by a sensor riding on the
drone (an extension the emulator sends on request, standing for an external range sensor)."""


def ranges_m(state: TelloState) -> dict[str, float]:
    """The ``rng_<target>`` fields of a state [m] by target id (empty for a plain Tello). Raises on a bad value."""
    out: dict[str, float] = {}
    for k, v in state.extra.items():
        if k.startswith(RANGE_FIELD_PREFIX) and len(k) > len(RANGE_FIELD_PREFIX):
            try:
                r = float(v) / 100.0
            except ValueError:
                raise TelloProtocolError(f"state string: {k}:{v!r} is not a number") from None
            if not (math.isfinite(r) and r >= 0):
                raise TelloProtocolError(f"state string: {k}:{v!r} is not a distance")
            out[k[len(RANGE_FIELD_PREFIX):]] = r
    return out


class TelloProtocolError(ValueError):
    """Bytes that are not what the Tello protocol says at that place. The message says what and why."""


class TelloReplyError(TelloProtocolError):
    """The drone refused a command (``error ...`` or ``unknown command: ...``); ``reply`` is what it said."""

    def __init__(self, message: str, reply: Reply) -> None:
        super().__init__(message)
        self.reply = reply


# --------------------------------------------------------------------------- state


@dataclass(frozen=True)
class MissionPad:
    """A Tello EDU's mission-pad fix. pad_id: the pad seen (1..8). position_m: (x, y, z) of the drone
    relative to the pad [m, the pad's axes as the Tello reports them]. attitude_rad: mpry (pitch, roll,
    yaw) relative to the pad [rad, the Tello's signs]."""

    pad_id: int
    position_m: tuple[float, float, float]
    attitude_rad: tuple[float, float, float]


@dataclass(frozen=True)
class TelloState:
    """One state string, in SI and the z-up take-off frame (see the module docstring).

    pitch_rad (nose up +), roll_rad (right side up +), yaw_rad (counter-clockwise +, from the SDK's
    start-up heading) [rad]. velocity_mps: (forward, left, up) in the start-up frame [m/s].
    height_m: above the take-off point (``h``) [m]. tof_m: time-of-flight ground distance [m].
    baro_m: barometric altitude [m]. battery_pct [%]. temp_low_c, temp_high_c [deg C].
    motor_time_s: motors-on time [s]. accel_mps2: (agx, agy, agz) [m/s^2, the Tello's axes].
    mission_pad: the pad fix, or None (SDK 1.3, or ``mid:-1``). sdk: ``"1.3"`` or ``"2.0"``
    (which field set the string had). extra: fields this module does not know, as text.
    """

    pitch_rad: float
    roll_rad: float
    yaw_rad: float
    velocity_mps: tuple[float, float, float]
    height_m: float
    tof_m: float
    baro_m: float
    battery_pct: float
    temp_low_c: float
    temp_high_c: float
    motor_time_s: float
    accel_mps2: tuple[float, float, float]
    mission_pad: MissionPad | None = None
    sdk: str = "2.0"
    extra: dict[str, str] = field(default_factory=dict)

    @property
    def temperature_c(self) -> float:
        """The mean of the low and high temperature [deg C]."""
        return 0.5 * (self.temp_low_c + self.temp_high_c)


def _decode(data: bytes | str, what: str) -> str:
    if isinstance(data, str):
        return data
    if not data:
        raise TelloProtocolError(f"{what}: an empty datagram")
    if data[0] == 0xCC:
        raise TelloProtocolError(f"{what}: a binary packet (first byte 0xCC, the Tello's internal protocol, "
                                 f"{len(data)} bytes), not SDK text")
    try:
        return data.decode("ascii")
    except UnicodeDecodeError as exc:
        raise TelloProtocolError(f"{what}: not ASCII text (byte {data[exc.start]:#04x} at {exc.start})") from None


_PAIR_NO_COLON = re.compile(r"([a-z]+?)(-?\d.*)")


def _pairs(text: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for part in text.split(";"):
        part = part.strip()
        if not part:
            continue
        if ":" in part:
            key, _, value = part.partition(":")
        else:  # the SDK 1.3 guide prints "vgy%d" without its colon; accept a known key glued to a number
            m = _PAIR_NO_COLON.fullmatch(part)
            if m is None or m.group(1) not in SDK13_FIELDS:
                raise TelloProtocolError(f"state string: field {part!r} is not key:value")
            key, value = m.group(1), m.group(2)
        key = key.strip()
        if not key or key in out:
            raise TelloProtocolError(f"state string: {'an empty key' if not key else f'key {key!r} twice'}")
        out[key] = value.strip()
    return out


def _num(fields: dict[str, str], key: str) -> float:
    raw = fields[key]
    try:
        v = float(raw)
    except ValueError:
        raise TelloProtocolError(f"state string: {key}:{raw!r} is not a number") from None
    if not math.isfinite(v):
        raise TelloProtocolError(f"state string: {key}:{raw!r} is not finite")
    return v


def parse_state(data: bytes | str) -> TelloState:
    """One state datagram -> :class:`TelloState` (SI, z-up take-off frame). Raises TelloProtocolError.

    Accepts SDK 1.3 strings and SDK 2.0+ strings (with the mission-pad fields). Unknown extra fields
    are kept in ``extra``; a missing standard field, a non-number, a reply (``ok``, ``error ...``)
    or a binary packet is an error that says which.
    """
    if len(data) > MAX_STATE_BYTES:
        raise TelloProtocolError(f"state string: {len(data)} bytes, more than {MAX_STATE_BYTES}")
    text = _decode(data, "state string").strip()
    if not text:
        raise TelloProtocolError("state string: empty")
    low = text.lower()
    if low == "ok" or low.startswith("error") or low.startswith("unknown command"):
        raise TelloProtocolError(f"state string: got a command reply {text!r} (a reply sent to the state port?)")
    fields = _pairs(text)
    missing = [k for k in SDK13_FIELDS if k not in fields]
    if missing:
        raise TelloProtocolError(f"state string: truncated or not a state string, missing {', '.join(missing)}")
    pad_keys = [k for k in MISSION_PAD_FIELDS if k in fields]
    if pad_keys and len(pad_keys) != len(MISSION_PAD_FIELDS):
        absent = [k for k in MISSION_PAD_FIELDS if k not in fields]
        raise TelloProtocolError(f"state string: mission-pad fields incomplete, missing {', '.join(absent)}")
    pad: MissionPad | None = None
    if pad_keys:
        mid = _num(fields, "mid")
        parts = fields["mpry"].split(",")
        try:
            mpry = tuple(math.radians(float(p)) for p in parts)
        except ValueError:
            mpry = ()
        if len(mpry) != 3 or not all(math.isfinite(a) for a in mpry):
            raise TelloProtocolError(f"state string: mpry:{fields['mpry']!r} is not three numbers")
        if mid >= 1:
            pad = MissionPad(int(mid), (_num(fields, "x") / 100.0, _num(fields, "y") / 100.0,
                                        _num(fields, "z") / 100.0), (mpry[0], mpry[1], mpry[2]))
        else:
            for k in ("x", "y", "z"):
                _num(fields, k)
    known = set(SDK13_FIELDS) | set(MISSION_PAD_FIELDS)
    g = STANDARD_GRAVITY_MPS2 / 1000.0
    return TelloState(
        pitch_rad=math.radians(_num(fields, "pitch")),
        roll_rad=-math.radians(_num(fields, "roll")),
        yaw_rad=-math.radians(_num(fields, "yaw")),
        velocity_mps=(_num(fields, "vgx") / 10.0, -_num(fields, "vgy") / 10.0, -_num(fields, "vgz") / 10.0),
        height_m=_num(fields, "h") / 100.0,
        tof_m=_num(fields, "tof") / 100.0,
        baro_m=_num(fields, "baro") / 100.0,
        battery_pct=_num(fields, "bat"),
        temp_low_c=_num(fields, "templ"),
        temp_high_c=_num(fields, "temph"),
        motor_time_s=_num(fields, "time"),
        accel_mps2=(_num(fields, "agx") * g, _num(fields, "agy") * g, _num(fields, "agz") * g),
        mission_pad=pad,
        sdk="2.0" if pad_keys else "1.3",
        extra={k: v for k, v in fields.items() if k not in known},
    )


def format_state(*, pitch_rad: float = 0.0, roll_rad: float = 0.0, yaw_rad: float = 0.0,
                 velocity_mps: tuple[float, float, float] = (0.0, 0.0, 0.0), height_m: float = 0.0,
                 tof_m: float = 0.1, baro_m: float = 0.0, battery_pct: float = 100.0, temp_low_c: float = 60.0,
                 temp_high_c: float = 62.0, motor_time_s: float = 0.0,
                 accel_mps2: tuple[float, float, float] = (0.0, 0.0, -STANDARD_GRAVITY_MPS2),
                 mission_pad: MissionPad | None = None, sdk: str = "2.0",
                 extra: dict[str, str] | None = None) -> bytes:
    """A state datagram as the firmware formats it (integers where it sends integers), from SI values in
    the z-up take-off frame: the inverse of :func:`parse_state` up to the firmware's rounding
    (1 deg, 1 dm/s, 1 cm). ``sdk="2.0"`` prepends the mission-pad fields (``mid:-1`` placeholders
    without a pad); ``"1.3"`` leaves them out. ``extra``: fields appended as they are (not a Tello's;
    the emulator's optional range fields, see :data:`RANGE_FIELD_PREFIX`)."""
    g = STANDARD_GRAVITY_MPS2 / 1000.0
    parts: list[str] = []
    if sdk != "1.3":
        if mission_pad is None:
            parts.append("mid:-1;x:-100;y:-100;z:-100;mpry:0,0,0;")
        else:
            x, y, z = (round(c * 100.0) for c in mission_pad.position_m)
            mp = ",".join(str(round(math.degrees(a))) for a in mission_pad.attitude_rad)
            parts.append(f"mid:{mission_pad.pad_id};x:{x};y:{y};z:{z};mpry:{mp};")
    vf, vl, vu = velocity_mps
    parts.append(
        f"pitch:{round(math.degrees(pitch_rad))};roll:{round(-math.degrees(roll_rad))};"
        f"yaw:{round(-math.degrees(yaw_rad))};vgx:{round(vf * 10.0)};vgy:{round(-vl * 10.0)};"
        f"vgz:{round(-vu * 10.0)};templ:{round(temp_low_c)};temph:{round(temp_high_c)};"
        f"tof:{round(tof_m * 100.0)};h:{round(height_m * 100.0)};bat:{round(battery_pct)};"
        f"baro:{baro_m * 100.0:.2f};time:{round(motor_time_s)};agx:{accel_mps2[0] / g:.2f};"
        f"agy:{accel_mps2[1] / g:.2f};agz:{accel_mps2[2] / g:.2f};")
    parts.extend(f"{k}:{v};" for k, v in (extra or {}).items())
    parts.append("\r\n")
    return "".join(parts).encode("ascii")


# --------------------------------------------------------------------------- mission pads


@dataclass(frozen=True)
class PadPose:
    """Where a Tello EDU mission pad lies in the world (from the config).

    pad_id: the number printed on it (1..8). position_m: its centre (x, y, z) [m, world: x east, y north,
    z up]. yaw_rad: the heading of the pad's +x axis [rad, counter-clockwise from world +x].

    The pad's axes as this module reads the Tello's ``x y z`` (the SDK 2.0 guide draws them; pin the signs on
    a real pad, ``docs/drivers/tello.md``): x towards the rocket's nose printed on the pad, y to its left,
    z up (a drone 80 cm above the pad reports ``z:80``); ``mpry``'s yaw is the drone's heading from the
    pad's +x axis, clockwise in degrees like the state's ``yaw``.
    """

    pad_id: int
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.pad_id, bool) or not isinstance(self.pad_id, int) or not 1 <= self.pad_id <= 8:
            raise ValueError(f"pad_id must be a mission pad number 1..8, got {self.pad_id!r}")
        if len(self.position_m) != 3 or not all(math.isfinite(float(c)) for c in self.position_m):
            raise ValueError(f"position_m must be 3 finite numbers [m], got {self.position_m!r}")
        if not math.isfinite(self.yaw_rad):
            raise ValueError(f"yaw_rad must be finite, got {self.yaw_rad!r}")


def pad_fix_to_world(fix: MissionPad, pad: PadPose) -> tuple[tuple[float, float, float], float]:
    """A mission-pad fix (the drone relative to ``pad``) -> the drone's world position [m] and world yaw
    [rad, ccw from +x], with the pad's axes of :class:`PadPose`. Pure."""
    if fix.pad_id != pad.pad_id:
        raise TelloProtocolError(f"mission pad: a fix on pad {fix.pad_id} given with pad {pad.pad_id}'s pose")
    x, y, z = fix.position_m
    c, s = math.cos(pad.yaw_rad), math.sin(pad.yaw_rad)
    px, py, pz = pad.position_m
    yaw = wrap_angle(pad.yaw_rad - fix.attitude_rad[2])  # mpry yaw: clockwise from the pad's +x
    return (px + c * x - s * y, py + s * x + c * y, pz + z), yaw


def world_to_pad_fix(pad: PadPose, position_m: tuple[float, float, float], yaw_rad: float) -> MissionPad:
    """The inverse of :func:`pad_fix_to_world`: what a drone at ``position_m`` [m, world] heading ``yaw_rad``
    [rad, ccw] reports over ``pad`` (the emulator's side). Pure."""
    dx, dy = position_m[0] - pad.position_m[0], position_m[1] - pad.position_m[1]
    c, s = math.cos(pad.yaw_rad), math.sin(pad.yaw_rad)
    return MissionPad(pad.pad_id, (c * dx + s * dy, -s * dx + c * dy, position_m[2] - pad.position_m[2]),
                      (0.0, 0.0, -wrap_angle(yaw_rad - pad.yaw_rad)))


# --------------------------------------------------------------------------- replies


@dataclass(frozen=True)
class Reply:
    """A reply to a command. kind: ``ok``, ``error`` (``error ...``), ``unknown`` (``unknown command: ...``)
    or ``value`` (a read reply). text: the reply as received, stripped. detail: after ``error`` /
    ``unknown command:``."""

    kind: str
    text: str
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.kind in ("ok", "value")


def parse_reply(data: bytes | str) -> Reply:
    """Classify one reply datagram. Raises TelloProtocolError for a binary packet, non-text or an empty one."""
    text = _decode(data, "reply").strip()
    if not text:
        raise TelloProtocolError("reply: empty")
    low = text.lower()
    if low == "ok":
        return Reply("ok", text)
    if low.startswith("unknown command"):
        return Reply("unknown", text, text.split(":", 1)[1].strip() if ":" in text else "")
    if low.startswith("error"):
        return Reply("error", text, text[5:].strip())
    return Reply("value", text)


def expect_ok(data: bytes | str, command: str) -> Reply:
    """The reply to a control command: returns it if ``ok``; raises TelloReplyError naming the command if not."""
    r = parse_reply(data)
    if r.kind == "ok":
        return r
    if r.kind == "value":
        raise TelloReplyError(f"{command!r}: expected 'ok', got {r.text!r}", r)
    raise TelloReplyError(f"{command!r}: the drone said {r.text!r}", r)


_LENGTH_UNITS: Final[dict[str, float]] = {"mm": 0.001, "cm": 0.01, "dm": 0.1, "m": 1.0}
_NUMBER = r"[-+]?\d+(?:\.\d*)?"
_VALUE_RE = re.compile(rf"({_NUMBER})\s*([a-zA-Z%]*)")
_TEMP_RE = re.compile(rf"({_NUMBER})\s*(?:~\s*({_NUMBER}))?\s*C?")


def _value_text(data: bytes | str, query: str) -> str:
    r = parse_reply(data)
    if r.kind != "value":
        if r.kind == "ok":
            raise TelloProtocolError(f"{query!r}: got 'ok', not a value (a late reply to an earlier command?)")
        raise TelloReplyError(f"{query!r}: the drone said {r.text!r}", r)
    return r.text


def parse_length_m(data: bytes | str, query: str = "length") -> float:
    """A length reply [m]: ``15dm`` -> 1.5, ``875mm`` -> 0.875, ``30cm``, ``2m``; a bare number is cm
    (the guide's unit)."""
    text = _value_text(data, query)
    m = _VALUE_RE.fullmatch(text)
    if m is None or m.group(2).lower() not in ("", *_LENGTH_UNITS):
        raise TelloProtocolError(f"{query!r}: {text!r} is not a length (like 15dm, 875mm)")
    unit = m.group(2).lower()
    return _finite(float(m.group(1)) * (_LENGTH_UNITS[unit] if unit else 0.01), query, text)


def _finite(v: float, query: str, text: str) -> float:
    """``v``, or TelloProtocolError when a reply's number overflows (a 400-digit value reads as inf)."""
    if not math.isfinite(v):
        raise TelloProtocolError(f"{query!r}: {text[:40]!r} is not a finite number")
    return v


def parse_temperature_c(data: bytes | str, query: str = "temp?") -> tuple[float, float]:
    """A temperature reply [deg C] as (low, high): ``85~88C`` -> (85, 88); ``86C`` or ``86`` -> (86, 86)."""
    text = _value_text(data, query)
    m = _TEMP_RE.fullmatch(text)
    if m is None:
        raise TelloProtocolError(f"{query!r}: {text!r} is not a temperature (like 85~88C)")
    lo = _finite(float(m.group(1)), query, text)
    hi = _finite(float(m.group(2)), query, text) if m.group(2) is not None else lo
    return lo, hi


def parse_duration_s(data: bytes | str, query: str = "time?") -> float:
    """A duration reply [s]: ``11s`` -> 11.0; a bare number is seconds."""
    text = _value_text(data, query)
    m = _VALUE_RE.fullmatch(text)
    if m is None or m.group(2).lower() not in ("", "s"):
        raise TelloProtocolError(f"{query!r}: {text!r} is not a duration (like 11s)")
    return _finite(float(m.group(1)), query, text)


def parse_number(data: bytes | str, query: str = "value") -> float:
    """A plain number reply (``battery?`` -> ``87``, ``speed?`` -> ``100.0``, ``wifi?`` -> ``90``)."""
    text = _value_text(data, query)
    try:
        v = float(text)
    except ValueError:
        raise TelloProtocolError(f"{query!r}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise TelloProtocolError(f"{query!r}: {text!r} is not finite")
    return v


def parse_read_reply(query: str, data: bytes | str) -> float | tuple[float, float] | str:
    """A read command's reply in SI, by query: ``height?``/``tof?`` [m], ``temp?`` (low, high) [deg C],
    ``time?`` [s], ``battery?`` [%], ``speed?`` [m/s; the Tello answers cm/s], ``wifi?`` (SNR),
    ``baro?`` [m]; ``sdk?``, ``sn?`` and others: the text. Raises TelloProtocolError / TelloReplyError."""
    q = query.strip()
    if q in ("height?", "tof?"):
        return parse_length_m(data, q)
    if q == "temp?":
        return parse_temperature_c(data, q)
    if q == "time?":
        return parse_duration_s(data, q)
    if q in ("battery?", "wifi?"):
        return parse_number(data, q)
    if q == "speed?":
        return parse_number(data, q) / 100.0
    if q == "baro?":
        return parse_number(data, q)
    return _value_text(data, q)


# --------------------------------------------------------------------------- commands


@dataclass(frozen=True)
class RcScale:
    """How fast a Tello flies per ``rc`` unit. mps_per_unit: horizontal and vertical speed per unit [m/s]
    (default 0.01: rc 100 = 1 m/s; uncalibrated, measure it per drone). rad_s_per_unit: yaw rate per
    unit [rad/s] (default 1 deg/s)."""

    mps_per_unit: float = 0.01
    rad_s_per_unit: float = math.radians(1.0)

    def __post_init__(self) -> None:
        for name in ("mps_per_unit", "rad_s_per_unit"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")


@dataclass(frozen=True)
class RcCommand:
    """``rc a b c d`` values, each -100..100: right, forward, up, clockwise yaw."""

    right: int
    forward: int
    up: int
    yaw_cw: int

    def encode(self) -> bytes:
        return f"rc {self.right} {self.forward} {self.up} {self.yaw_cw}".encode("ascii")


RC_ZERO: Final[RcCommand] = RcCommand(0, 0, 0, 0)


def _rc_unit(value: float, per_unit: float, name: str) -> int:
    if not math.isfinite(value):
        raise TelloProtocolError(f"rc: non-finite {name} {value!r}")
    return max(-RC_MAX, min(RC_MAX, round(value / per_unit)))


def rc_from_body(forward_mps: float, left_mps: float, up_mps: float, yaw_rate_rad_s: float,
                 scale: RcScale = RcScale()) -> RcCommand:
    """Body velocities (forward, left, up) [m/s] and a counter-clockwise yaw rate [rad/s] -> rc values,
    rounded and clamped to -100..100. Raises TelloProtocolError on a non-finite input."""
    return RcCommand(right=_rc_unit(-left_mps, scale.mps_per_unit, "left"),
                     forward=_rc_unit(forward_mps, scale.mps_per_unit, "forward"),
                     up=_rc_unit(up_mps, scale.mps_per_unit, "up"),
                     yaw_cw=_rc_unit(-yaw_rate_rad_s, scale.rad_s_per_unit, "yaw rate"))


def body_from_rc(rc: RcCommand, scale: RcScale = RcScale()) -> tuple[float, float, float, float]:
    """rc values -> (forward, left, up) [m/s] and the counter-clockwise yaw rate [rad/s]: the inverse of
    :func:`rc_from_body` up to rounding and clamping."""
    k = scale.mps_per_unit
    return rc.forward * k, -rc.right * k, rc.up * k, -rc.yaw_cw * scale.rad_s_per_unit


def rc_from_world(vx_mps: float, vy_mps: float, vz_mps: float, yaw_rate_rad_s: float, heading_rad: float,
                  scale: RcScale = RcScale()) -> RcCommand:
    """A velocity (vx, vy, vz) [m/s] in a z-up frame and a yaw rate [rad/s, ccw] -> rc, with the
    vehicle's heading ``heading_rad`` in that frame [rad, ccw] **at the instant of sending**."""
    forward, left = world_to_body(vx_mps, vy_mps, heading_rad)
    return rc_from_body(forward, left, vz_mps, yaw_rate_rad_s, scale)


def world_from_rc(rc: RcCommand, heading_rad: float, scale: RcScale = RcScale()) -> tuple[float, float, float, float]:
    """rc -> (vx, vy, vz) [m/s] and the yaw rate [rad/s, ccw] in the frame ``heading_rad`` is given in."""
    f, left, up, rate = body_from_rc(rc, scale)
    vx, vy = body_to_world(f, left, heading_rad)
    return vx, vy, up, rate


_RC_RE = re.compile(r"rc\s+(-?\d+)\s+(-?\d+)\s+(-?\d+)\s+(-?\d+)")


def parse_rc(data: bytes | str) -> RcCommand:
    """``rc a b c d`` -> RcCommand (the emulator's side). Raises TelloProtocolError if malformed or out of range."""
    text = _decode(data, "rc").strip()
    m = _RC_RE.fullmatch(text)
    if m is None:
        raise TelloProtocolError(f"rc: {text!r} is not 'rc a b c d'")
    vals = [int(g) for g in m.groups()]
    if any(abs(v) > RC_MAX for v in vals):
        raise TelloProtocolError(f"rc: {text!r} has a value outside -100..100")
    return RcCommand(*vals)


CONTROL_COMMANDS: Final[frozenset[str]] = frozenset({
    "command", "takeoff", "land", "emergency", "streamon", "streamoff", "stop", "motoron", "motoroff",
    "up", "down", "left", "right", "forward", "back", "cw", "ccw", "flip", "go", "curve", "jump", "speed",
    "mon", "moff", "mdirection", "wifi", "ap", "port", "setfps", "setbitrate", "setresolution", "reboot",
    "keepalive", "downvision",
})
READ_COMMANDS: Final[frozenset[str]] = frozenset({
    "speed?", "battery?", "time?", "wifi?", "sdk?", "sn?", "height?", "temp?", "attitude?", "baro?", "tof?",
    "acceleration?", "hardware?", "active?", "wifiversion?", "ap?", "ssid?",
})


def command_name(data: bytes | str) -> str:
    """The first word of a command datagram (``rc``, ``takeoff``, ``battery?``)."""
    text = _decode(data, "command").strip()
    return text.split(None, 1)[0] if text else ""
