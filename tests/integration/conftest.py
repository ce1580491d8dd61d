"""Fixtures of the integration tests (helpers live in ``stack_helpers``)."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from groundstation.bus import Bus
from groundstation.config import Config
from integration.stack_helpers import Stack, build_stack


@pytest.fixture
def make_stack() -> Iterator[Callable[..., Stack]]:
    """``make_stack(cfg, speed=1.0)``: a :class:`Stack` (loops not started), torn down after the test."""
    stacks: list[Stack] = []
    opened: list[Bus] = []

    def make(cfg: Config, speed: float = 1.0) -> Stack:
        st = build_stack(cfg, speed, opened)
        stacks.append(st)
        return st

    yield make
    errors: list[BaseException] = []
    for st in stacks:
        try:
            st.close()
        finally:
            errors.extend(st.errors)
    for b in reversed(opened):
        b.close()
    if errors:
        raise errors[0]


@pytest.fixture
def buses() -> Iterator[list[Bus]]:
    """A list to append extra Bus objects to; every one is closed at teardown."""
    opened: list[Bus] = []
    yield opened
    for b in reversed(opened):
        b.close()
