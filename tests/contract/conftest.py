"""Fixtures of the driver contract suite; the factories (and how to add one) are in ``factories.py``.

Which factories the suite runs against: ``GS_CONTRACT_FACTORIES`` (unset or ``shipped``: the drivers
the project ships, :data:`contract.factories.SHIPPED`; ``mutants``: the deliberately wrong drivers of
``mutants.py``; ``all``; or a comma-separated list of names, which may also name the opt-in emulator
factories of :data:`OPT_IN`: ``tello``, ``mavlink``, ``mavsdk``, ``ardupilot``). ``test_mutants_are_caught.py``
runs the suite against the mutants in a subprocess and checks that every one of them fails.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Iterator

import pytest

from contract.factories import FACTORIES_ENV, LAND_AFTER_S, SHIPPED, Env, Factory, make_env
from contract.mutants import MUTANTS

ALL_FACTORIES: dict[str, Factory] = {**SHIPPED, **{name: m.factory for name, m in MUTANTS.items()}}

OPT_IN: dict[str, str] = {
    "tello": "contract.factories_tello:tello_factory",
    "mavlink": "contract.factories_mavlink:mavlink_factory",
    "mavsdk": "contract.factories_mavsdk:mavsdk_factory",
    "ardupilot": "contract.factories_ardupilot:ardupilot_factory",
}
"""Emulator factories on the wall clock, run only when ``GS_CONTRACT_FACTORIES`` names them (minutes each, over
the suite's budget in one process; ``all`` does not include them): name -> ``module:function``, imported then."""


def _opt_in(name: str) -> Factory:
    module, func = OPT_IN[name].split(":")
    factory: Factory = getattr(importlib.import_module(module), func)
    return factory


def selected_factories() -> list[str]:
    """The factory names ``GS_CONTRACT_FACTORIES`` selects (see the module docstring)."""
    sel = os.environ.get(FACTORIES_ENV, "shipped").strip() or "shipped"
    if sel == "shipped":
        return sorted(SHIPPED)
    if sel == "mutants":
        return sorted(MUTANTS)
    if sel == "all":
        return sorted(ALL_FACTORIES)
    names = [s.strip() for s in sel.split(",") if s.strip()]
    unknown = [s for s in names if s not in ALL_FACTORIES and s not in OPT_IN]
    if unknown:
        raise pytest.UsageError(f"{FACTORIES_ENV}: unknown factories {unknown} "
                                f"(known: {sorted(ALL_FACTORIES)}, opt-in: {sorted(OPT_IN)})")
    for name in names:
        if name not in ALL_FACTORIES:
            ALL_FACTORIES[name] = _opt_in(name)
    return names



@pytest.fixture(params=selected_factories())
def factory(request: pytest.FixtureRequest, record_property: pytest.RecordProperty) -> Factory:
    record_property("factory", request.param)  # the meta-test attributes each result to its factory
    return ALL_FACTORIES[request.param]


def _env(factory: Factory, n: int) -> Iterator[Env]:
    env = make_env(factory, n, LAND_AFTER_S)
    try:
        yield env
    finally:
        env.rig.close()


@pytest.fixture
def solo(factory: Factory) -> Iterator[Env]:
    """One vehicle on its link (link not opened, vehicle not connected)."""
    yield from _env(factory, 1)


@pytest.fixture
def pair(factory: Factory) -> Iterator[Env]:
    """Two vehicles on one link (link not opened, vehicles not connected)."""
    yield from _env(factory, 2)
