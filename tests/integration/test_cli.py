"""The command line as a user runs it: --help, bad config, and SIGTERM mid-run."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from groundstation.bus import free_loopback_port

EXE = [sys.executable, "-m", "groundstation"]


def test_help_lists_the_dry_run_flags() -> None:
    out = subprocess.run([*EXE, "--help"], capture_output=True, text=True, timeout=60, check=True).stdout
    for flag in ("--sitl", "--config", "--steps", "--seed", "--speed", "--out", "--summary-json", "--headless",
                 "--estimator", "--range-noise", "--driver", "--driver-agents", "--mocap"):
        assert flag in out
    for driver in ("sitl", "tello", "mavlink", "px4"):  # --driver explains each choice
        assert driver in out.split("--driver {", 1)[1]
    assert "groundstation --sitl --driver tello" in out


def test_bad_config_names_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[service]\nrate_hz = -5\n")
    p = subprocess.run([*EXE, "--sitl", "--config", str(bad), "--steps", "1", "--speed", "max", "--headless"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "service.rate_hz" in p.stderr and "bad.toml" in p.stderr


def test_sigterm_mid_run_lands_and_keeps_the_recording(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    dump = subprocess.run([*EXE, "config"], capture_output=True, text=True, timeout=60, check=True).stdout
    cfg.write_text(dump.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{free_loopback_port()}"))
    out = tmp_path / "run"
    p = subprocess.Popen([*EXE, "--sitl", "--config", str(cfg), "--steps", "300", "--speed", "1", "--headless",
                          "--out", str(out), "--log-level", "INFO"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        time.sleep(4.0)  # start-up, then a few ticks of a 30 s run
        assert p.poll() is None, "the dry run ended before it was signalled"
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert "landing" in err  # the driver host landed the vehicles
    summary = json.loads((out / "summary.json").read_text())
    assert 0 < summary["steps"] < 300  # stopped early, and what was flown is recorded
    assert (out / "ticks.csv").exists()
