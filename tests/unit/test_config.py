"""Unit tests of the TOML configuration, ``groundstation/config.py``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from groundstation.config import (
    Config,
    ConfigError,
    check,
    from_dict,
    load,
    multi_team_scenario,
    paper_scenario,
)
from groundstation.core.controller import DascParams
from groundstation.core.estimator import TpeParams
from groundstation.core.target import TargetParams


def team(*ids: str, target: str = "t1") -> dict[str, Any]:
    return {"id": target, "agents": list(ids)}


def agents(*ids: str) -> list[dict[str, Any]]:
    return [{"id": i} for i in ids]


# --------------------------------------------------------------------------- defaults


def test_defaults_are_the_papers_example() -> None:
    cfg = from_dict({})
    assert cfg.controller.alpha == -0.85
    assert cfg.estimator.gamma1 == 0.3
    assert cfg.estimator.gamma2 == 0.9
    assert cfg.dt_s == 0.1
    assert cfg.controller.max_step_m == 0.5
    assert cfg.controller.radius_m == 2.0
    assert cfg.controller.omega_rad_per_tick == pytest.approx(math.pi / 24)
    assert [a.initial_position_m for a in cfg.agents] == [(0.0, 1.2), (0.0, 2.4)]
    assert len(cfg.targets) == 1
    t = cfg.targets[0]
    assert t.agents == tuple(a.id for a in cfg.agents)
    assert t.initial_estimate_m == (0.0, 0.0)
    m = t.motion
    assert m.initial_m == (0.0, 0.0)
    assert m.drift_m == 0.02
    assert m.drift_rad_per_tick == 0.01
    assert m.jump_m == 1.5
    assert m.first_jump_tick == 0
    assert m.min_gap_ticks == 20
    assert m.jumps_enabled is True
    assert cfg.sim.steps == 300
    assert cfg.rate_hz == pytest.approx(10.0)


def test_paper_scenario_matches_from_empty_dict() -> None:
    assert from_dict({}) == paper_scenario()
    assert check(paper_scenario()) == paper_scenario()


def test_dataclass_defaults_agree_with_the_paper_too() -> None:
    assert DascParams().alpha == -0.85
    assert TpeParams().gamma1 == 0.3 and TpeParams().gamma2 == 0.9
    assert TargetParams().min_gap_ticks == 20
    assert Config().dt_s == 0.1


def test_multi_team_scenario_is_valid() -> None:
    cfg = check(multi_team_scenario(3, agents_per_team=3))
    assert len(cfg.targets) == 3
    assert all(len(t.agents) == 3 for t in cfg.targets)
    assert len({a.id for a in cfg.agents}) == 9


# --------------------------------------------------------------------------- a full file

FULL_TOML = """
dt_s = 0.05

[zenoh]
mode = "client"
listen = []
connect = ["tcp/192.168.1.10:7447"]
multicast_scouting = false
gossip_scouting = false
prefix = "lab1"

[service]
mode = "realtime"
rate_hz = 25.0
accept_new_agents = false
stale_after_s = 0.3
cmd_ttl_s = 0.2
drop_after_s = 1.5
lockstep_timeout_s = 1.0

[estimator]
gamma1 = 0.4
gamma2 = 0.8
initial_information = [[2.0, 0.0], [0.0, 3.0]]
excitation_threshold_m2 = 0.05
min_baseline_m = 0.01

[controller]
alpha = -0.5
radius_m = 3
omega_rad_per_tick = 0.1
phase_rad = 0.25
max_step_m = 0.3

[limits]
max_axis_speed_mps = 3.0
max_horizontal_speed_mps = 4.0
max_vertical_speed_mps = 0.5
geofence_min_m = [-50.0, -50.0, 0.0]
geofence_max_m = [50.0, 50.0, 10.0]
altitude_m = 1.5

[failsafe]
land_after_s = 4.0

[sim]
steps = 500
seed = 7
range_noise_m = 0.05
dropout_probability = 0.1
response_lag_s = 0.2
max_axis_speed_mps = 4.0
substeps = 5

[flight]
on_failure = "continue"
takeoff_timeout_s = 12.0

[[links]]
id = "sim"
uri = "sitl://"
options = { control = "body_rate", takeoff_s = 2.0 }

[[agents]]
id = "alpha-1"
link = "sim"
initial_position_m = [1.0, 2.0]
vehicle = { name = "alpha-1" }

[agents.frame]
origin_m = [1.0, 0.0, 0.0]
yaw_rad = 0.5
convention = "ned"

[agents.limits]
max_axis_speed_mps = 2.0

[[agents]]
id = "alpha_2"
link = "sim"
initial_position_m = [-1.0, 2.0]

[[agents]]
id = "B3"
link = "sim"

[[targets]]
id = "t1"
agents = ["alpha-1", "alpha_2"]
initial_estimate_m = [0.5, 0.5]

[targets.motion]
initial_m = [0.0, 1.0]
drift_m = 0.01
drift_rad_per_tick = 0.02
jump_m = 2.0
first_jump_tick = 5
min_gap_ticks = 30
extra_gap_mean_ticks = 10
gap_distribution = "uniform"
jumps_enabled = true

[[targets]]
id = "t2"
agents = ["B3"]
"""


def test_full_toml_file_loads(tmp_path: Path) -> None:
    path = tmp_path / "full.toml"
    path.write_text(FULL_TOML, encoding="utf-8")
    cfg = load(path)
    assert cfg.dt_s == 0.05
    assert cfg.zenoh.mode == "client"
    assert cfg.zenoh.listen == ()
    assert cfg.zenoh.connect == ("tcp/192.168.1.10:7447",)
    assert cfg.zenoh.prefix == "lab1"
    assert cfg.service.mode == "realtime"
    assert cfg.service.accept_new_agents is False
    assert cfg.rate_hz == 25.0
    assert cfg.estimator.gamma1 == 0.4
    assert cfg.estimator.initial_information == ((2.0, 0.0), (0.0, 3.0))
    assert cfg.estimator.information0().tolist() == [[2.0, 0.0], [0.0, 3.0]]
    assert cfg.controller.alpha == -0.5
    assert cfg.controller.radius_m == 3.0 and isinstance(cfg.controller.radius_m, float)
    assert cfg.limits.geofence_max_m == (50.0, 50.0, 10.0)
    assert cfg.limits.altitude_m == 1.5
    assert cfg.failsafe.land_after_s == 4.0
    assert cfg.sim.steps == 500 and cfg.sim.seed == 7 and cfg.sim.substeps == 5
    assert [a.id for a in cfg.agents] == ["alpha-1", "alpha_2", "B3"]
    assert cfg.agents[0].vehicle == {"name": "alpha-1"}
    assert cfg.agents[0].frame.convention == "ned" and cfg.agents[0].frame.origin_m == (1.0, 0.0, 0.0)
    assert cfg.limits_for("alpha-1").max_axis_speed_mps == 2.0
    assert cfg.limits_for("alpha_2").max_axis_speed_mps == cfg.limits.max_axis_speed_mps
    assert cfg.links[0].options == {"control": "body_rate", "takeoff_s": 2.0}
    assert cfg.flight.on_failure == "continue" and cfg.flight.takeoff_timeout_s == 12.0
    assert cfg.agents[1].initial_position_m == (-1.0, 2.0)
    assert cfg.agents[2].initial_position_m == (0.0, 0.0)
    assert cfg.agent("B3") is cfg.agents[2]
    assert cfg.agent("nobody") is None
    t1, t2 = cfg.targets
    assert t1.agents == ("alpha-1", "alpha_2")
    assert t1.initial_estimate_m == (0.5, 0.5)
    assert t1.motion.gap_distribution == "uniform"
    assert t1.motion.extra_gap_mean_ticks == 10.0
    assert t1.motion.first_jump_tick == 5
    assert t2.agents == ("B3",)
    assert t2.motion == TargetParams()


def test_partial_file_keeps_paper_defaults(tmp_path: Path) -> None:
    path = tmp_path / "partial.toml"
    path.write_text("[estimator]\ngamma1 = 0.5\n", encoding="utf-8")
    cfg = load(path)
    assert cfg.estimator.gamma1 == 0.5
    assert cfg.estimator.gamma2 == 0.9
    assert cfg.agents == paper_scenario().agents
    assert cfg.targets == paper_scenario().targets


# --------------------------------------------------------------------------- errors name the key


def config_error(data: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as info:
        from_dict(data)
    return str(info.value)


@pytest.mark.parametrize(
    ("data", "key", "hint"),
    [
        ({"dt": 0.1}, "dt", "did you mean 'dt_s'"),
        ({"estimator": {"gama1": 0.3}}, "estimator.gama1", "did you mean 'gamma1'"),
        ({"controler": {}}, "controler", "did you mean 'controller'"),
        ({"agents": [{"idd": "a1"}], "targets": [team("a1")]}, "agents[0].idd", "did you mean 'id'"),
    ],
)
def test_unknown_key_with_did_you_mean(data, key: str, hint: str) -> None:
    msg = config_error(data)
    assert msg.startswith(key + ":")
    assert "unknown key" in msg
    assert hint in msg


def test_unknown_key_without_close_match_lists_known_keys() -> None:
    msg = config_error({"sim": {"zzzzzz": 1}})
    assert msg.startswith("sim.zzzzzz:")
    assert "known keys" in msg and "steps" in msg


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"dt_s": "fast"}, "dt_s"),
        ({"dt_s": True}, "dt_s"),
        ({"sim": {"steps": 1.5}}, "sim.steps"),
        ({"sim": {"steps": "300"}}, "sim.steps"),
        ({"service": {"accept_new_agents": 1}}, "service.accept_new_agents"),
        ({"zenoh": {"prefix": 5}}, "zenoh.prefix"),
        ({"limits": {"geofence_min_m": [0.0, 0.0]}}, "limits.geofence_min_m"),
        ({"limits": {"geofence_min_m": [0.0, "a", 0.0]}}, "limits.geofence_min_m[1]"),
        ({"estimator": "fast"}, "estimator"),
        ({"estimator": {"initial_information": "x"}}, "estimator.initial_information"),
        ({"zenoh": {"connect": "tcp/1.2.3.4:7447"}}, "zenoh.connect"),
    ],
)
def test_wrong_type_names_the_key(data, key: str) -> None:
    msg = config_error(data)
    assert msg.startswith(key + ":"), msg


@pytest.mark.parametrize("value", [0.0, -0.1, 1.5, math.inf])
def test_gamma1_out_of_range(value: float) -> None:
    msg = config_error({"estimator": {"gamma1": value}})
    assert msg.startswith("estimator.gamma1:")
    assert "(0, 1]" in msg


def test_gamma1_edges_accepted() -> None:
    assert from_dict({"estimator": {"gamma1": 1.0}}).estimator.gamma1 == 1.0
    assert from_dict({"estimator": {"gamma1": 1e-6}}).estimator.gamma1 == 1e-6


def test_nan_is_rejected() -> None:
    msg = config_error({"estimator": {"gamma2": math.nan}})
    assert msg.startswith("estimator.gamma2:")


def test_team_naming_an_unknown_agent() -> None:
    msg = config_error({"agents": agents("a1"), "targets": [team("a1", "ghost")]})
    assert msg.startswith("targets[0].agents[1]:")
    assert "ghost" in msg


def test_agent_in_two_teams() -> None:
    msg = config_error(
        {"agents": agents("a1", "a2"), "targets": [team("a1", target="t1"), team("a2", "a1", target="t2")]}
    )
    assert msg.startswith("targets[1].agents[1]:")
    assert "'t1'" in msg and "a1" in msg


def test_duplicate_agent_ids() -> None:
    msg = config_error({"agents": agents("a1", "a2", "a1"), "targets": [team("a1")]})
    assert msg.startswith("agents[2].id:")
    assert "duplicate" in msg


def test_duplicate_target_ids() -> None:
    msg = config_error({"agents": agents("a1", "a2"), "targets": [team("a1"), team("a2")]})
    assert msg.startswith("targets[1].id:")
    assert "duplicate" in msg


@pytest.mark.parametrize("bad", ["a 1", "a/1", "", "x" * 65, "agent\u00e9", "a.b"])
def test_bad_agent_id(bad: str) -> None:
    msg = config_error({"agents": agents(bad), "targets": [team(bad)]})
    assert msg.startswith("agents[0].id:")


def test_agent_id_with_trailing_newline_is_rejected() -> None:
    msg = config_error({"agents": agents("a1\n"), "targets": [team("a1\n")]})
    assert msg.startswith("agents[0].id:")


def test_bad_target_id() -> None:
    msg = config_error({"agents": agents("a1"), "targets": [team("a1", target="t 1")]})
    assert msg.startswith("targets[0].id:")


def test_bad_service_mode() -> None:
    msg = config_error({"service": {"mode": "turbo"}})
    assert msg.startswith("service.mode:")
    assert "turbo" in msg


@pytest.mark.parametrize("value", [-0.1, 0.0, math.inf])
def test_non_positive_dt(value: float) -> None:
    msg = config_error({"dt_s": value})
    assert msg.startswith("dt_s:")


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"controller": {"alpha": 0.5}}, "controller.alpha"),
        ({"controller": {"max_step_m": 0.0}}, "controller.max_step_m"),
        ({"zenoh": {"mode": "router"}}, "zenoh.mode"),
        ({"zenoh": {"listen": ["localhost"]}}, "zenoh.listen[0]"),
        ({"service": {"cmd_ttl_s": 11.0}}, "service.cmd_ttl_s"),
        ({"service": {"stale_after_s": 0.0}}, "service.stale_after_s"),
        ({"limits": {"max_axis_speed_mps": -1.0}}, "limits.max_axis_speed_mps"),
        ({"limits": {"geofence_min_m": [0.0, 0.0, 30.0]}}, "limits.geofence_min_m[2]"),
        ({"limits": {"altitude_m": 50.0}}, "limits.altitude_m"),
        ({"sim": {"dropout_probability": 1.5}}, "sim.dropout_probability"),
        ({"sim": {"substeps": 0}}, "sim.substeps"),
        ({"estimator": {"initial_information": [[1.0, 2.0], [0.0, 1.0]]}}, "estimator.initial_information"),
        ({"estimator": {"initial_information": -1.0}}, "estimator.initial_information"),
        (
            {"agents": agents("a1"), "targets": [{**team("a1"), "motion": {"gap_distribution": "poisson"}}]},
            "targets[0].motion.gap_distribution",
        ),
        ({"agents": [{"id": "a1", "driver": "warp"}], "targets": [team("a1")]}, "agents[0].driver"),
        ({"agents": agents("a1")}, "targets"),
        ({"agents": [{"link": "sitl"}], "targets": [team("a1")]}, "agents[0]"),
        ({"agents": [{"id": "a1", "options": {}}], "targets": [team("a1")]}, "agents[0].options"),
        ({"agents": [{"id": "a1", "link": "nowhere"}], "targets": [team("a1")]}, "agents[0].link"),
        ({"agents": [{"id": "a1", "frame": {"convention": "xyz"}}], "targets": [team("a1")]}, "agents[0].frame"),
        ({"agents": [{"id": "a1", "limits": {"max_axis_speed_mps": -1.0}}], "targets": [team("a1")]},
         "agents[0].limits.max_axis_speed_mps"),
        ({"links": [{"id": "x", "uri": "no-scheme"}]}, "links[0].uri"),
        ({"flight": {"on_failure": "panic"}}, "flight.on_failure"),
    ],
)
def test_other_cross_checks_name_the_key(data, key: str) -> None:
    msg = config_error(data)
    assert msg.startswith(key + ":"), msg


# --------------------------------------------------------------------------- files


def test_unreadable_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="cannot read config file") as info:
        load(missing)
    assert "nope.toml" in str(info.value)
    with pytest.raises(ConfigError, match="cannot read config file"):
        load(tmp_path)  # a directory


def test_invalid_toml(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("dt_s = = 0.1\n[estimator\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid TOML") as info:
        load(path)
    assert "bad.toml" in str(info.value)


def test_non_utf8_file(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(b"# caf\xe9\ndt_s = 0.1\n")
    with pytest.raises(ConfigError, match=r"latin1\.toml"):
        load(path)


def test_file_errors_name_the_file_and_the_key(tmp_path: Path) -> None:
    path = tmp_path / "my.toml"
    path.write_text("[service]\nrate_hz = -5.0\n", encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load(path)
    msg = str(info.value)
    assert "my.toml" in msg
    assert "service.rate_hz:" in msg
    assert "-5.0" in msg
