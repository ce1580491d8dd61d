"""Links by URI scheme: the registry, typed options, and config errors that name the key."""

from __future__ import annotations

import pytest

from groundstation.config import AgentConfig, ConfigError, LinkConfig, paper_scenario
from groundstation.drivers.base import LinkContext
from groundstation.drivers.registry import check_links, link_class, make_link, registered
from groundstation.drivers.sitl import SitlLink, SitlLinkOptions


def cfg_with(link_options: dict | None = None, vehicle: dict | None = None, uri: str = "sitl://"):
    base = paper_scenario()
    return base.replace(links=(LinkConfig("sim", uri, link_options or {}),),
                        agents=tuple(AgentConfig(a.id, link="sim", vehicle=vehicle or {},
                                                 initial_position_m=a.initial_position_m) for a in base.agents))


def test_the_sitl_scheme_is_built_in() -> None:
    assert link_class("sitl://") is SitlLink


def test_options_are_typed() -> None:
    class Sink:
        def odometry(self, *a: object) -> None: ...
        def ranges(self, *a: object) -> None: ...
        def status(self, *a: object) -> None: ...

    link = make_link("sitl://", {"control": "body_rate", "takeoff_s": 2}, LinkContext(clock=lambda: 0.0, sink=Sink()))
    assert isinstance(link.options, SitlLinkOptions)
    assert link.options.control == "body_rate" and link.options.takeoff_s == 2.0


@pytest.mark.parametrize(("cfg", "expected"), [
    (cfg_with({"takeof_s": 1.0}), "links[0].options.takeof_s: unknown key; did you mean 'takeoff_s'?"),
    (cfg_with({"takeoff_s": "slow"}), "links[0].options.takeoff_s: must be a number"),
    (cfg_with({"control": "joystick"}), "links[0].options: control must be 'velocity' or 'body_rate'"),
    (cfg_with(vehicle={"nmae": "x"}), "agents[0].vehicle.nmae: unknown key; did you mean 'name'?"),
    (cfg_with(vehicle={"native_frame": {"convention": "nwu"}}),
     "agents[0].vehicle.native_frame: FrameParams.convention must be one of"),
    (cfg_with(uri="warp://drive"), "links[0].uri: link 'warp://drive': unknown scheme 'warp' (known: "),
])
def test_bad_link_config_names_the_key(cfg, expected: str) -> None:
    with pytest.raises(ConfigError) as err:
        check_links(cfg)
    assert str(err.value).startswith(expected), str(err.value)


def test_a_registration_can_be_swapped_in_tests() -> None:
    class Other(SitlLink):
        pass

    with registered("sitl", Other):
        assert link_class("sitl://") is Other
    assert link_class("sitl://") is SitlLink


def test_the_default_config_passes() -> None:
    assert check_links(paper_scenario()) is not None
