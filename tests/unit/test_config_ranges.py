"""The config's ranges and cross-key checks (issue 9, finding 8): every numeric key finite, bounded and
consistent; every error a ConfigError naming the key; the CLI prints one line and exits 2."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from groundstation.app.cli import main
from groundstation.config import (
    CMD_TTL_MAX_S,
    CMD_TTL_MIN_S,
    DT_MAX_S,
    DT_MIN_S,
    MAX_CONFIG_POSITION_M,
    ConfigError,
    check_endpoint,
    from_dict,
    load,
    paper_scenario,
)
from groundstation.wire.protocol import MAX_RANGE_M, ProtocolError, encode

EXAMPLES = sorted((Path(__file__).resolve().parents[2] / "docs" / "examples").glob("*.toml"))
TWO = {"agents": [{"id": "a1"}, {"id": "a2", "initial_position_m": [0.0, 1.0]}],
       "targets": [{"id": "t", "agents": ["a1", "a2"]}]}


def error_of(data: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as info:
        from_dict(data)
    msg = str(info.value)
    assert "\n" not in msg
    return msg


# issue 9, finding 8, one by one, then every other range
FINDING_8 = [
    ({"failsafe": {"land_after_s": math.inf}}, "failsafe.land_after_s"),
    ({"service": {"cmd_ttl_s": 0.0005}}, "service.cmd_ttl_s"),
    ({"zenoh": {"listen": ["tcp/127.0.0.1:99999"]}}, "zenoh.listen[0]"),
    ({"zenoh": {"listen": ["foo/bar"]}}, "zenoh.listen[0]"),
    ({"sim": {"seed": -1}}, "sim.seed"),
    ({**TWO, "agents": [{"id": "a1", "initial_position_m": [1e308, 0.0]}, {"id": "a2"}]},
     "agents[0].initial_position_m[0]"),
    ({"dt_s": 1e-9}, "dt_s"),
    ({"controller": {"radius_m": math.inf}}, "controller.radius_m"),
]

OTHERS = [
    ({"dt_s": 11.0}, "dt_s"),
    ({"dt_s": -math.inf}, "dt_s"),
    ({"failsafe": {"land_after_s": 601.0}}, "failsafe.land_after_s"),
    ({"failsafe": {"land_after_s": 0.0}}, "failsafe.land_after_s"),
    ({"service": {"cmd_ttl_s": 0.05}}, "service.cmd_ttl_s"),  # shorter than one tick (0.1 s)
    ({"service": {"rate_hz": 2.0}}, "service.cmd_ttl_s"),  # 0.5 s between commands, ttl 0.25 s
    ({"service": {"rate_hz": 5000.0}}, "service.rate_hz"),
    ({"service": {"stale_after_s": 0.05}}, "service.stale_after_s"),  # shorter than one tick (0.1 s)
    ({"service": {"stale_after_s": 3.0}}, "service.drop_after_s"),  # dropped (2 s) before it is stale
    ({"service": {"stale_after_s": math.inf}}, "service.stale_after_s"),
    ({"service": {"drop_after_s": 1e9}}, "service.drop_after_s"),
    ({"service": {"lockstep_timeout_s": 1e9}}, "service.lockstep_timeout_s"),
    ({"zenoh": {"connect": ["tcp/127.0.0.1:0"]}}, "zenoh.connect[0]"),
    ({"zenoh": {"listen": ["tcp/127.0.0.1"]}}, "zenoh.listen[0]"),
    ({"zenoh": {"listen": ["tcp/300.0.0.1:7447"]}}, "zenoh.listen[0]"),
    ({"zenoh": {"listen": ["tcp/[::zz]:7447"]}}, "zenoh.listen[0]"),
    ({"zenoh": {"listen": ["tcp/bad host:7447"]}}, "zenoh.listen[0]"),
    ({"zenoh": {"listen": ["serial//dev/ttyUSB0:115200"]}}, "zenoh.listen[0]"),
    ({"zenoh": {"listen": ["quic/127.0.0.1:7447"]}}, "zenoh.listen[0]"),
    ({"sim": {"steps": 10**9}}, "sim.steps"),
    ({"sim": {"seed": 2**64}}, "sim.seed"),
    ({"sim": {"range_noise_m": math.inf}}, "sim.range_noise_m"),
    ({"sim": {"response_lag_s": math.inf}}, "sim.response_lag_s"),
    ({"sim": {"max_axis_speed_mps": math.inf}}, "sim.max_axis_speed_mps"),
    ({"sim": {"substeps": 10**6}}, "sim.substeps"),
    ({"controller": {"radius_m": 0.0}}, "controller.radius_m"),
    ({"controller": {"omega_rad_per_tick": math.inf}}, "controller.omega_rad_per_tick"),
    ({"controller": {"omega_rad_per_tick": 4.0}}, "controller.omega_rad_per_tick"),
    ({"controller": {"phase_rad": -math.inf}}, "controller.phase_rad"),
    ({"controller": {"max_step_m": -math.inf}}, "controller.max_step_m"),
    ({"controller": {"excitation_boost_rad_per_tick": math.inf}}, "controller.excitation_boost_rad_per_tick"),
    ({"estimator": {"min_baseline_m": math.inf}}, "estimator.min_baseline_m"),
    ({"estimator": {"excitation_threshold_m2": math.inf}}, "estimator.excitation_threshold_m2"),
    ({"estimator": {"initial_information": 1e300}}, "estimator.initial_information"),
    ({"estimator": {"window": {"jump_min_m": -1.0}}}, "estimator.window.jump_min_m"),
    ({"estimator": {"window": {"excitation_threshold_m2": math.inf}}}, "estimator.window.excitation_threshold_m2"),
    ({"estimator": {"window": {"window_ticks": 10**7}}}, "estimator.window.window_ticks"),
    ({"estimator": {"window": {"iterations": 10**7}}}, "estimator.window.iterations"),
    ({"limits": {"geofence_max_m": [1e308, 1000.0, 20.0]}}, "limits.geofence_max_m[0]"),
    ({"limits": {"max_vertical_speed_mps": 1e6}}, "limits.max_vertical_speed_mps"),
    ({"flight": {"land_timeout_s": math.inf}}, "flight.land_timeout_s"),
    ({"flight": {"duration_s": math.inf}}, "flight.duration_s"),
    ({**TWO, "agents": [{"id": "a1", "initial_position_m": [5000.0, 0.0]}, {"id": "a2"}]},
     "agents[0].initial_position_m[0]"),  # outside the geofence (+-1000 m)
    ({**TWO, "agents": [{"id": "a1", "frame": {"origin_m": [0.0, 1e9, 0.0]}}, {"id": "a2"}]},
     "agents[0].frame.origin_m[1]"),
    ({**TWO, "agents": [{"id": "a1", "frame": {"yaw_rad": 1e9}}, {"id": "a2"}]}, "agents[0].frame.yaw_rad"),
    ({**TWO, "agents": [{"id": "a1", "limits": {"max_axis_speed_mps": 1e9}}, {"id": "a2"}]},
     "agents[0].limits.max_axis_speed_mps"),
    ({**TWO, "targets": [{"id": "t", "agents": ["a1", "a2"], "initial_estimate_m": [0.0, -1e6]}]},
     "targets[0].initial_estimate_m[1]"),
    ({**TWO, "targets": [{"id": "t", "agents": ["a1", "a2"], "motion": {"initial_m": [math.inf, 0.0]}}]},
     "targets[0].motion.initial_m[0]"),
    ({**TWO, "targets": [{"id": "t", "agents": ["a1", "a2"], "motion": {"drift_m": 1e9}}]},
     "targets[0].motion.drift_m"),
    ({**TWO, "targets": [{"id": "t", "agents": ["a1", "a2"], "motion": {"jump_m": math.inf}}]},
     "targets[0].motion.jump_m"),
    ({**TWO, "targets": [{"id": "t", "agents": ["a1", "a2"], "motion": {"first_jump_tick": -1}}]},
     "targets[0].motion.first_jump_tick"),
    ({**TWO, "targets": [{"id": "t", "agents": ["a1", "a2"], "motion": {"extra_gap_mean_ticks": math.inf}}]},
     "targets[0].motion.extra_gap_mean_ticks"),
    ({"sim": {"range_noise_m": 10**400}}, "sim.range_noise_m"),  # an int too large for a float
    ({"service": {'a\nb': 1}}, 'service."a\\nb"'),  # a quoted key stays on one line
]


@pytest.mark.parametrize(("data", "key"), FINDING_8 + OTHERS)
def test_each_bad_value_names_its_key(data: dict[str, Any], key: str) -> None:
    msg = error_of(data)
    assert msg.startswith(key + ":"), msg


def test_the_finding_8_messages_say_what_is_wrong() -> None:
    assert error_of({"failsafe": {"land_after_s": math.inf}}) == \
        "failsafe.land_after_s: must be a finite number in (0, 600] s, got inf"
    assert "port must be in 1..65535" in error_of({"zenoh": {"listen": ["tcp/127.0.0.1:99999"]}})
    assert "[0.001, 10] s" in error_of({"service": {"cmd_ttl_s": 0.0005}})
    assert "one command period, 0.5 s" in error_of({"service": {"rate_hz": 2.0}})


def test_defaults_and_examples_stay_valid() -> None:
    assert from_dict({}) == paper_scenario()
    assert EXAMPLES
    for p in EXAMPLES:
        load(p)


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1:7447", "udp/0.0.0.0:1", "tcp/[::1]:65535", "tcp/localhost:7447",
                                "tcp/gs-host.lab.example:7447", "tcp/192.168.1.10:7447#iface=eth0"])
def test_good_endpoints(ep: str) -> None:
    check_endpoint("zenoh.listen[0]", ep)


def test_edges_are_accepted() -> None:
    from_dict({"dt_s": DT_MIN_S, "service": {"cmd_ttl_s": CMD_TTL_MAX_S, "rate_hz": 1000.0}})
    from_dict({"dt_s": DT_MAX_S, "service": {"cmd_ttl_s": CMD_TTL_MAX_S, "stale_after_s": DT_MAX_S,
                                             "drop_after_s": DT_MAX_S}})
    from_dict({"failsafe": {"land_after_s": 600.0}, "controller": {"max_step_m": math.inf}, "sim": {"seed": 2**63 - 1}})


def test_cmd_ttl_bounds_are_the_encoders() -> None:
    cmd = {"v": 1, "t": 0.0, "seq": 0, "mode": "velocity", "vx": 0.0, "vy": 0.0, "vz": 0.0, "yaw": None}
    for ttl in (CMD_TTL_MIN_S, CMD_TTL_MAX_S):
        encode("cmd", {**cmd, "ttl_s": ttl})
    for ttl in (CMD_TTL_MIN_S / 2, CMD_TTL_MAX_S * 1.01):
        with pytest.raises(ProtocolError):
            encode("cmd", {**cmd, "ttl_s": ttl})


def test_positions_keep_every_range_inside_the_protocols() -> None:
    assert math.hypot(2 * MAX_CONFIG_POSITION_M, 2 * MAX_CONFIG_POSITION_M) < MAX_RANGE_M


# --------------------------------------------------------------------------- the command line


@pytest.fixture
def bad_toml(tmp_path: Path) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text("[failsafe]\nland_after_s = inf\n")
    return p


@pytest.mark.parametrize("command", [["--sitl"], ["service"], ["sim"], ["fly"], ["config"], ["control", "hold"],
                                     ["router"], []])
def test_every_command_with_a_config_refuses_it(command: list[str], bad_toml: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*command, "--config", str(bad_toml)] if command else ["--config", str(bad_toml)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "failsafe.land_after_s: must be a finite number in (0, 600] s, got inf" in err


@pytest.mark.parametrize(("argv", "where"), [
    (["--sitl", "--seed", "-1"], "--seed -1: sim.seed:"),
    (["sim", "--seed", "-1"], "--seed -1: sim.seed:"),
    (["--sitl", "--steps", str(10**9)], "--steps 1000000000: sim.steps:"),
    (["--sitl", "--range-noise", "1e9"], "sim.range_noise_m:"),
    (["fly", "--duration", "1e9"], "--duration 1000000000.0: flight.duration_s:"),
])
def test_flags_get_the_config_ranges(argv: list[str], where: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and where in err, err


@pytest.mark.parametrize("argv", [["--sitl", "--speed", "1e-9"], ["--sitl", "--speed", "1e9"],
                                  ["bench", "estimators", "--ticks", "-5"], ["bench", "--seeds", "0"]])
def test_bad_flag_values_are_argparse_errors(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "error: argument" in err
