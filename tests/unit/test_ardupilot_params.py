"""The ArduCopter failsafe parameter policy (drivers/ardupilot_params.py)."""

from __future__ import annotations

import math

import pytest

from groundstation.drivers.ardupilot_params import PARAMS, RECOMMENDED, judge


@pytest.mark.parametrize(("name", "value", "safe"), [
    ("FS_GCS_ENABLE", 0, False), ("FS_GCS_ENABLE", 1, True), ("FS_GCS_ENABLE", 5, True), ("FS_GCS_ENABLE", 7, True),
    ("FS_GCS_ENABLE", 8, False), ("FS_GCS_ENABLE", 1.5, False), ("GUID_TIMEOUT", 3.0, True),
    ("GUID_TIMEOUT", 0.1, True), ("GUID_TIMEOUT", 0.0, False), ("GUID_TIMEOUT", 5.0, False),
    ("FENCE_ENABLE", 0, False), ("FENCE_ENABLE", 1, True), ("FENCE_ENABLE", None, False),
    ("GUID_TIMEOUT", math.inf, False), ("FS_GCS_ENABLE", math.nan, False),
])
def test_judge(name: str, value: float | None, safe: bool) -> None:
    ok, why = judge(name, value)
    assert ok is safe and why


def test_the_recommended_values_pass() -> None:
    assert set(RECOMMENDED) == set(PARAMS)
    assert all(judge(n, v)[0] for n, v in RECOMMENDED.items())
