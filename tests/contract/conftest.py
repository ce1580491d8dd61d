"""Fixtures of the driver contract suite; the factories (and how to add one) are in ``factories.py``."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
from groundstation.drivers.base import Driver

from contract.factories import DRIVER_FACTORIES, Harness


def _fleet(factory: Callable[[int], tuple[list[Driver], Harness]], n: int) -> Iterator[tuple[list[Driver], Harness]]:
    drivers, harness = factory(n)
    try:
        yield drivers, harness
    finally:
        for d in drivers:
            d.close()
        harness.close()


@pytest.fixture(params=sorted(DRIVER_FACTORIES))
def driver_factory(request: pytest.FixtureRequest) -> Callable[[int], tuple[list[Driver], Harness]]:
    return DRIVER_FACTORIES[request.param]


@pytest.fixture
def driver_env(driver_factory: Callable[[int], tuple[list[Driver], Harness]]) -> Iterator[tuple[Driver, Harness]]:
    """One unconnected driver and its harness."""
    for drivers, harness in _fleet(driver_factory, 1):
        yield drivers[0], harness


@pytest.fixture
def fleet_env(driver_factory: Callable[[int], tuple[list[Driver], Harness]]) -> Iterator[
        tuple[list[Driver], Harness]]:
    """Two unconnected drivers of one kind and their harness."""
    yield from _fleet(driver_factory, 2)

