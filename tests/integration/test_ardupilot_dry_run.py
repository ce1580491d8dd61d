"""``groundstation --sitl --driver ardupilot``: the default scenario through the pymavlink driver's ArduPilot path.

As the ``mavlink`` dry run of ``test_dry_run_drivers.py`` (its helpers and factor), against the emulator's
ArduCopter personality (GUIDED, the recommended failsafe parameters), ranges from its DISTANCE_SENSOR.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from groundstation.app.emulated import prepare
from groundstation.config import paper_scenario

from .test_dry_run_drivers import LOCKSTEP_AS_P95_M, REALTIME_EST_P95_M, _check_landed, _dry_run, config_file

__all__ = ["config_file"]  # the fixture, shared


@pytest.mark.slow
def test_ardupilot_dry_run_encircles_in_guided(config_file: Path, tmp_path: Path) -> None:
    """12 s through the ArduPilot path against emulated ArduCopters: the settled p95 estimation error within the
    paper's, the encirclement error within 4x lockstep's."""
    summary, out = _dry_run(config_file, tmp_path / "run", "--driver", "ardupilot", "--duration", "12")
    assert "ardupilot driver" in out and "mavlink+udpin://127.0.0.1:" in out
    assert summary["driver"] == "ardupilot" and summary["external_ranges"] == 0
    _check_landed(summary, {"a1", "a2"})
    assert summary["settled_ticks"] >= 20
    assert summary["estimation_error_m"]["settled_p95"] <= REALTIME_EST_P95_M, summary["estimation_error_m"]
    assert summary["as_error_m"]["settled_p95"] <= 4 * LOCKSTEP_AS_P95_M, summary["as_error_m"]
    assert summary["rejected_by_reason"] == {}


def test_prepare_for_ardupilot_insists_on_the_autopilot() -> None:
    new, emu = prepare(paper_scenario(), "ardupilot")
    a1 = new.agent("a1")
    assert a1 is not None and a1.vehicle["autopilot"] == "ardupilot" and emu.driver == "ardupilot"
    assert next(ln.uri for ln in new.links if ln.id == a1.link).startswith("mavlink+udpin://127.0.0.1:")
