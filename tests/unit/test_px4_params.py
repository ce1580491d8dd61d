"""The PX4 failsafe parameter policy (drivers/px4_params.py)."""

from __future__ import annotations

import math

import pytest

from groundstation.drivers.px4_params import judge


@pytest.mark.parametrize(("name", "value", "safe"), [
    ("COM_OF_LOSS_T", 1.0, True), ("COM_OF_LOSS_T", 3.0, True), ("COM_OF_LOSS_T", 0.0, False),
    ("COM_OF_LOSS_T", 10.0, False), ("COM_OBL_RC_ACT", 0, True), ("COM_OBL_RC_ACT", 4, True),
    ("COM_OBL_RC_ACT", 6, False), ("COM_OBL_RC_ACT", 7, False), ("NAV_DLL_ACT", 0, True),
    ("NAV_DLL_ACT", 3, True), ("NAV_DLL_ACT", 5, False), ("NAV_DLL_ACT", 6, False), ("GF_ACTION", 2, True),
    ("GF_ACTION", 4, False), ("GF_ACTION", None, False), ("COM_OF_LOSS_T", math.nan, False),
])
def test_judge(name: str, value: float | None, safe: bool) -> None:
    ok, why = judge(name, value)
    assert ok is safe and why
    if not ok and value is not None and math.isfinite(value) and name != "COM_OF_LOSS_T":
        assert "falls" in why
