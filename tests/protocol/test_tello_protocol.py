"""The Tello SDK text protocol from bytes (``groundstation.wire.tello``): no sockets."""

from __future__ import annotations

import math

import pytest

from groundstation.core.frames import body_to_world, world_to_body
from groundstation.wire.tello import (
    RC_ZERO,
    MissionPad,
    PadPose,
    RcCommand,
    RcScale,
    TelloProtocolError,
    TelloReplyError,
    body_from_rc,
    command_name,
    expect_ok,
    format_state,
    pad_fix_to_world,
    parse_duration_s,
    parse_length_m,
    parse_rc,
    parse_read_reply,
    parse_reply,
    parse_state,
    parse_temperature_c,
    ranges_m,
    rc_from_body,
    rc_from_world,
    world_from_rc,
    world_to_pad_fix,
)

SDK20 = (b"mid:-1;x:-100;y:-100;z:-100;mpry:0,0,0;pitch:2;roll:-3;yaw:90;vgx:7;vgy:-5;vgz:2;templ:85;"
         b"temph:88;tof:875;h:150;bat:87;baro:-46.24;time:11;agx:-3.00;agy:1.00;agz:-998.00;\r\n")
SDK20_PAD = (b"mid:3;x:25;y:-40;z:120;mpry:1,-2,45;pitch:0;roll:0;yaw:0;vgx:0;vgy:0;vgz:0;templ:60;"
             b"temph:62;tof:120;h:118;bat:70;baro:12.50;time:30;agx:0.00;agy:0.00;agz:-1000.00;\r\n")
SDK13 = (b"pitch:0;roll:0;yaw:-45;vgx:0;vgy:0;vgz:0;templ:50;temph:52;tof:10;h:0;bat:99;baro:100.00;"
         b"time:0;agx:0.00;agy:0.00;agz:-1001.00;\r\n")


def test_sdk20_state_in_si_and_the_z_up_take_off_frame() -> None:
    s = parse_state(SDK20)
    assert s.sdk == "2.0" and s.mission_pad is None  # mid:-1: the placeholders
    assert s.pitch_rad == pytest.approx(math.radians(2))
    assert s.roll_rad == pytest.approx(math.radians(3))  # sign: right side up positive
    assert s.yaw_rad == pytest.approx(-math.pi / 2)  # the Tello's yaw is clockwise; ours counter-clockwise
    assert s.velocity_mps == pytest.approx((0.7, 0.5, -0.2))  # dm/s -> m/s; y right -> left, z down -> up
    assert s.height_m == pytest.approx(1.5) and s.tof_m == pytest.approx(8.75)
    assert s.baro_m == pytest.approx(-0.4624)
    assert s.battery_pct == 87 and (s.temp_low_c, s.temp_high_c) == (85, 88) and s.temperature_c == 86.5
    assert s.motor_time_s == 11
    assert s.accel_mps2[2] == pytest.approx(-0.998 * 9.80665)
    assert s.extra == {}


def test_mission_pad_fields() -> None:
    s = parse_state(SDK20_PAD)
    assert s.mission_pad is not None and s.mission_pad.pad_id == 3
    assert s.mission_pad.position_m == pytest.approx((0.25, -0.40, 1.20))
    assert s.mission_pad.attitude_rad == pytest.approx(tuple(math.radians(a) for a in (1, -2, 45)))


def test_sdk13_state_and_the_guides_missing_colon() -> None:
    s = parse_state(SDK13)
    assert s.sdk == "1.3" and s.mission_pad is None and s.yaw_rad == pytest.approx(math.radians(45))
    glued = parse_state(SDK13.replace(b"vgy:0", b"vgy-3"))  # "vgy%d" as printed in the SDK 1.3 guide
    assert glued.velocity_mps[1] == pytest.approx(0.3)


def test_unknown_fields_are_kept_and_str_accepted() -> None:
    s = parse_state(SDK13.decode().replace("\r\n", "snr:42;\r\n"))
    assert s.extra == {"snr": "42"}


@pytest.mark.parametrize(("data", "needle"), [
    (SDK20[:60], "missing"),  # truncated
    (SDK13.replace(b"bat:99", b"bat:full"), "bat:'full' is not a number"),
    (SDK13.replace(b"h:0", b"h:nan"), "not finite"),
    (b"ok", "command reply 'ok'"),
    (b"error Motor stop", "command reply"),
    (bytes([0xCC, 0x58, 0x00, 0x7C, 0x48, 0x45]), "0xCC"),
    (b"", "empty"),
    (b"\r\n", "empty"),
    (b"pitch:0;pitch:1;" + SDK13, "twice"),
    (b"\xff\xfepitch", "not ASCII"),
    (SDK20.replace(b"mpry:0,0,0", b"mpry:0,0"), "mpry"),
    (SDK20.replace(b"mid:-1;", b""), "mission-pad fields incomplete, missing mid"),
    (b"garbage;" + SDK13, "not key:value"),
    (b"x" * 2000, "more than"),
])
def test_bad_state_datagrams_say_what(data: bytes, needle: str) -> None:
    with pytest.raises(TelloProtocolError, match="state string") as ei:
        parse_state(data)
    assert needle in str(ei.value)


def test_truncated_names_the_missing_fields() -> None:
    with pytest.raises(TelloProtocolError, match=r"missing .*agx, agy, agz"):
        parse_state(SDK13.split(b"agx")[0])


def test_format_state_round_trips_through_parse_state() -> None:
    pad = MissionPad(2, (0.3, -0.5, 1.0), (0.0, 0.0, math.radians(30)))
    raw = format_state(pitch_rad=0.05, roll_rad=-0.1, yaw_rad=1.0, velocity_mps=(0.5, -0.3, 0.2), height_m=1.23,
                       tof_m=1.25, battery_pct=81, motor_time_s=12.4, mission_pad=pad)
    s = parse_state(raw)
    assert raw.endswith(b";\r\n") and s.sdk == "2.0"
    assert s.yaw_rad == pytest.approx(1.0, abs=math.radians(0.5))
    assert s.roll_rad == pytest.approx(-0.1, abs=math.radians(0.5))
    assert s.velocity_mps == pytest.approx((0.5, -0.3, 0.2))
    assert s.height_m == pytest.approx(1.23) and s.battery_pct == 81
    assert s.mission_pad == MissionPad(2, (0.3, -0.5, 1.0), (0.0, 0.0, pytest.approx(math.radians(30))))
    assert parse_state(format_state(sdk="1.3")).sdk == "1.3"
    assert b"mid:-1" in format_state()


# --------------------------------------------------------------------------- replies


@pytest.mark.parametrize(("query", "raw", "value"), [
    ("height?", b"15dm", 1.5),
    ("tof?", b"875mm", 0.875),
    ("height?", b"30cm", 0.30),
    ("height?", b"120", 1.20),  # the guide's bare cm
    ("temp?", b"85~88C", (85.0, 88.0)),
    ("temp?", b"86C", (86.0, 86.0)),
    ("time?", b"11s", 11.0),
    ("time?", b"0", 0.0),
    ("battery?", b"87\r\n", 87.0),
    ("speed?", b"100.0", 1.0),
    ("wifi?", b"90", 90.0),
    ("sdk?", b"30", "30"),
    ("sn?", b"0TQZGANED0021X", "0TQZGANED0021X"),
])
def test_read_replies_in_the_firmwares_formats(query: str, raw: bytes, value: object) -> None:
    got = parse_read_reply(query, raw)
    assert got == (pytest.approx(value) if isinstance(value, float | tuple) else value)


def test_read_reply_errors() -> None:
    with pytest.raises(TelloProtocolError, match="not a length"):
        parse_length_m(b"15parsecs", "height?")
    with pytest.raises(TelloProtocolError, match="not a temperature"):
        parse_temperature_c(b"hot")
    with pytest.raises(TelloProtocolError, match="not a duration"):
        parse_duration_s(b"11min")
    with pytest.raises(TelloProtocolError, match="got 'ok', not a value"):
        parse_read_reply("battery?", b"ok")
    with pytest.raises(TelloReplyError, match="unknown command") as ei:
        parse_read_reply("baro?", b"unknown command: baro?")
    assert ei.value.reply.kind == "unknown"
    with pytest.raises(TelloProtocolError, match="0xCC"):
        parse_read_reply("battery?", b"\xcc\x00\x01")


def test_reply_kinds() -> None:
    assert parse_reply(b"ok") .kind == "ok" and parse_reply(b"OK\r\n").ok
    e = parse_reply(b"error Motor stop")
    assert (e.kind, e.detail, e.ok) == ("error", "Motor stop", False)
    u = parse_reply(b"unknown command: fly")
    assert (u.kind, u.detail) == ("unknown", "fly")
    assert parse_reply(b"87").kind == "value"
    assert expect_ok(b"ok", "takeoff").kind == "ok"
    with pytest.raises(TelloReplyError, match="'forward 50': the drone said 'error Motor stop'"):
        expect_ok(b"error Motor stop", "forward 50")
    with pytest.raises(TelloReplyError, match="expected 'ok', got '87'"):
        expect_ok(b"87", "command")
    with pytest.raises(TelloProtocolError, match="empty"):
        parse_reply(b" ")


# --------------------------------------------------------------------------- rc


def test_rc_encoding_signs_scale_and_clamp() -> None:
    sc = RcScale(mps_per_unit=0.01, rad_s_per_unit=math.radians(1.0))
    rc = rc_from_body(0.5, 0.2, -0.1, math.radians(30), sc)
    assert rc == RcCommand(right=-20, forward=50, up=-10, yaw_cw=-30)  # left is negative right; ccw negative cw
    assert rc.encode() == b"rc -20 50 -10 -30"
    assert rc_from_body(5.0, -5.0, 3.0, -10.0, sc) == RcCommand(100, 100, 100, 100)  # clamped
    assert rc_from_body(0.004, 0.0, 0.0, 0.0, sc) == RC_ZERO  # rounds to the nearest unit
    assert rc_from_body(1.0, 0, 0, 0, RcScale(mps_per_unit=0.02)).forward == 50
    with pytest.raises(TelloProtocolError, match="non-finite forward"):
        rc_from_body(math.nan, 0, 0, 0)
    with pytest.raises(ValueError, match="mps_per_unit must be > 0"):
        RcScale(mps_per_unit=0.0)


def test_rc_parse() -> None:
    assert parse_rc(b"rc -20 50 -10 -30") == RcCommand(-20, 50, -10, -30)
    assert parse_rc(RC_ZERO.encode()) == RC_ZERO
    for bad in (b"rc 1 2 3", b"rc 101 0 0 0", b"rc a b c d"):
        with pytest.raises(TelloProtocolError, match="rc"):
            parse_rc(bad)
    assert command_name(b"rc 0 0 0 0") == "rc" and command_name(b"battery?\r\n") == "battery?"


@pytest.mark.parametrize("heading_deg", [0.0, 30.0, 90.0, 135.0, 180.0, -60.0, -170.0])
def test_world_body_rc_world_round_trips(heading_deg: float) -> None:
    heading = math.radians(heading_deg)
    sc = RcScale(mps_per_unit=0.005)
    for vx, vy, vz in ((0.3, 0.0, 0.0), (0.0, 0.3, 0.1), (-0.2, 0.25, -0.2), (0.1, -0.35, 0.0)):
        f, left = world_to_body(vx, vy, heading)
        assert body_to_world(f, left, heading) == pytest.approx((vx, vy))
        rc = rc_from_world(vx, vy, vz, 0.0, heading, sc)
        wx, wy, wz, rate = world_from_rc(rc, heading, sc)
        tol = sc.mps_per_unit * 0.71  # one rc unit's rounding, per axis, rotated
        assert (wx, wy, wz) == pytest.approx((vx, vy, vz), abs=tol)
        assert rate == 0.0
        f2, l2, _, _ = body_from_rc(rc, sc)
        assert (f2, l2) == pytest.approx((f, left), abs=sc.mps_per_unit / 2 + 1e-12)
    # the same world velocity at another heading is another rc: the heading at sending time matters
    if heading_deg != 0.0:
        assert rc_from_world(0.3, 0.0, 0.0, 0.0, heading, sc) != rc_from_world(0.3, 0.0, 0.0, 0.0, 0.0, sc)


def test_state_yaw_and_velocity_feed_the_rc_conversion_consistently() -> None:
    """A Tello facing its take-off frame's +y (yaw 90 deg ccw = -90 on the wire) told to fly +y goes forward."""
    s = parse_state(format_state(yaw_rad=math.pi / 2))
    rc = rc_from_world(0.0, 0.5, 0.0, 0.0, s.yaw_rad)
    assert rc == RcCommand(right=0, forward=50, up=0, yaw_cw=0)


def test_the_emulators_range_fields() -> None:
    s = parse_state(format_state(extra={"rng_t1": "123", "rng_t2": "4.5"}))
    assert ranges_m(s) == {"t1": pytest.approx(1.23), "t2": pytest.approx(0.045)}
    assert ranges_m(parse_state(SDK20)) == {}
    with pytest.raises(TelloProtocolError, match="rng_t1"):
        ranges_m(parse_state(format_state(extra={"rng_t1": "-5"})))


@pytest.mark.parametrize("pad_yaw_deg", [0.0, 90.0, -135.0])
def test_mission_pad_fix_to_world_and_back_through_the_state_string(pad_yaw_deg: float) -> None:
    pad = PadPose(3, (1.0, -2.0, 0.1), math.radians(pad_yaw_deg))
    drone, yaw = (1.3, -1.8, 0.9), math.radians(30.0)
    fix = world_to_pad_fix(pad, drone, yaw)
    st = parse_state(format_state(height_m=0.8, mission_pad=fix))
    assert st.mission_pad is not None and st.mission_pad.pad_id == 3
    p, y = pad_fix_to_world(st.mission_pad, pad)
    assert p == pytest.approx(drone, abs=0.01) and math.remainder(y - yaw, math.tau) == pytest.approx(0, abs=0.01)
    # the pad's frame: 0.3 m along world x lies along the pad's own x only for an unrotated pad
    if pad_yaw_deg == 0.0:
        assert fix.position_m == pytest.approx((0.3, 0.2, 0.8))
    with pytest.raises(TelloProtocolError, match="a fix on pad 3 given with pad 4's pose"):
        pad_fix_to_world(st.mission_pad, PadPose(4))
