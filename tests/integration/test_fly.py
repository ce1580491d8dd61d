"""``groundstation fly``: the hardware path (links, host loop, phases), flown on SITL links in real time."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from groundstation.app.fly import FlyOptions, run_fly
from groundstation.app.run import with_loopback_port
from groundstation.bus import free_loopback_port
from groundstation.config import AgentConfig, LinkConfig, TargetConfig, paper_scenario

EXE = [sys.executable, "-m", "groundstation"]

pytestmark = pytest.mark.slow  # real-time flights: about 50 s in all


def test_fly_on_sitl_links_encircles_and_lands(tmp_path: Path) -> None:
    """The built-in default flown as hardware is: settled errors within twice the lockstep figures
    (window estimator: |e_hat| 0.021 m, |e_s| 0.046 m), every vehicle landed at the end."""
    cfg = with_loopback_port(paper_scenario())
    summary, code = run_fly(cfg, FlyOptions(duration_s=22.0, out_dir=tmp_path / "run", headless=True, plots=False))
    assert code == 0, summary.get("end_reason")
    assert summary["final_state"] == {"a1": "landed", "a2": "landed"}
    assert summary["estimation_error_m"]["settled_max"] <= 2 * 0.021, summary["estimation_error_m"]
    assert summary["as_error_m"]["settled_max"] <= 2 * 0.046, summary["as_error_m"]
    assert summary["settled_ticks"] > 50
    phases = {(p["agent_id"], p["phase"]): p["ok"] for p in summary["phases"]}
    for aid in ("a1", "a2"):
        for ph in ("connect", "preflight", "takeoff", "land"):
            assert phases[(aid, ph)] is True, (aid, ph)
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk["final_state"] == summary["final_state"]
    assert (tmp_path / "run" / "ticks.csv").exists()


def test_slow_takeoffs_run_at_once_and_no_vehicle_lands_before_it_is_commanded(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """4 vehicles, each take-off 5 s, land_after_s = 3: all airborne in about 5 s (not 20 s), and no
    failsafe landing: each vehicle's gate starts when its own take-off ends."""
    base = paper_scenario()
    agents = tuple(AgentConfig(id=f"a{i}", link="slow", initial_position_m=(0.0, 1.2 * (i + 1))) for i in range(4))
    cfg = with_loopback_port(base.replace(
        links=(LinkConfig(id="slow", uri="sitl://", options={"takeoff_s": 5.0}),),
        agents=agents,
        targets=(dataclasses.replace(base.targets[0], agents=tuple(a.id for a in agents)),),
        failsafe=dataclasses.replace(base.failsafe, land_after_s=3.0)))
    t0 = time.monotonic()
    with caplog.at_level(logging.INFO, logger="groundstation"):
        summary, code = run_fly(cfg, FlyOptions(duration_s=4.0, headless=True, plots=False))
    assert code == 0, summary.get("end_reason")
    takeoffs = [p for p in summary["phases"] if p["phase"] == "takeoff"]
    assert len(takeoffs) == 4 and all(p["ok"] for p in takeoffs)
    assert all(4.0 <= p["duration_s"] <= 7.5 for p in takeoffs), takeoffs
    lands = [p for p in summary["phases"] if p["phase"] == "land"]
    assert len(lands) == 4
    # take-offs at once (5 s) + encircle (4 s) + landing from 1 m (2 s) + start-up; one after another: >= 26 s
    assert time.monotonic() - t0 < 18.0
    failsafe = [r.getMessage() for r in caplog.records if "no fresh command" in r.getMessage()
                or ("link watchdog" in r.getMessage() and "landing" in r.getMessage())]
    assert failsafe == [], failsafe
    assert summary["final_state"] == {a.id: "landed" for a in agents}


def test_a_failed_connect_aborts_and_lands_the_rest(tmp_path: Path) -> None:
    base = paper_scenario()
    cfg = with_loopback_port(base.replace(agents=(
        base.agents[0], dataclasses.replace(base.agents[1], vehicle={"name": "no-such-vehicle"}))))
    summary, code = run_fly(cfg, FlyOptions(duration_s=5.0, headless=True, plots=False))
    assert code == 1
    assert "connect failed for a2" in summary["end_reason"]
    assert summary["final_state"]["a1"] == "landed"


def test_on_failure_continue_flies_without_the_failed_vehicle(tmp_path: Path) -> None:
    base = paper_scenario()
    a3 = AgentConfig(id="a3", vehicle={"name": "no-such-vehicle"}, initial_position_m=(1.0, 1.0))
    cfg = with_loopback_port(base.replace(
        agents=(*base.agents, a3),
        targets=(TargetConfig(id="target", agents=("a1", "a2")),),
        flight=dataclasses.replace(base.flight, on_failure="continue")))
    summary, code = run_fly(cfg, FlyOptions(duration_s=6.0, headless=True, plots=False))
    assert summary["end_reason"] == "end of the flight"
    assert summary["final_state"]["a1"] == "landed" and summary["final_state"]["a2"] == "landed"
    assert any(p["agent_id"] == "a3" and p["phase"] == "connect" and not p["ok"] for p in summary["phases"])
    assert code == 1  # a3 never reports landed: it was never reached


def test_ctrl_c_mid_flight_lands_every_vehicle_and_writes_the_run_folder(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    dump = subprocess.run([*EXE, "config"], capture_output=True, text=True, timeout=60, check=True).stdout
    cfg.write_text(dump.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{free_loopback_port()}"))
    out = tmp_path / "run"
    p = subprocess.Popen([*EXE, "fly", "--config", str(cfg), "--duration", "60", "--headless", "--no-plots",
                          "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 30.0
        seen = ""
        while time.monotonic() < deadline and "encircle" not in seen:
            line = p.stdout.readline() if p.stdout else ""
            seen += line
            if not line and p.poll() is not None:
                break
        assert "encircle" in seen, seen
        time.sleep(3.0)
        p.send_signal(signal.SIGINT)
        rest, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    text = seen + rest
    assert "landing every vehicle" in text, text + err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_state"] == {"a1": "landed", "a2": "landed"}
    assert summary["end_reason"].startswith("interrupted")
    assert (out / "ticks.csv").exists() and (out / "agents.csv").exists()
