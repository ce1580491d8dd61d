"""``groundstation --sitl --driver tello --ranging vision`` (issue 13 part 6), as a user runs it.

Each emulated Tello streams its SITL camera view of the default cube as H.264 on its own video port (the SDK 3.0
``port`` command), djitellopy decodes it, the marker pipeline ranges it and the ranges go on the bus stamped with
the frames' capture times; the real Tello driver flies on a motion-capture bridge's poses (``--mocap``: dead
reckoning's drift would hide what the camera costs). The run encircles the target, and the ranges published are
scored against the true distance at their stamps (``summary.json``'s ``vision_ranges``, from the emulator's own
record of every frame's capture time and true pose).

The bounds (docs/ranging.md, "The vision dry run"): settled p95 |e_hat| within 1.0 m and |e_s| within 3.0 m (measured
in 30 s runs: see docs/benchmarks.md; the starting error is about 6 m: the target escapes during the take-off, and
a camera sees it only while it lies inside the +-35 degree field of view); the ranges' median error within the
pipeline's 2 % + 2 cm at 2 m and 80 % of them within 2 % + 2 cm of the true distance (measured 92-97 %: the rest
are the stamps' jitter times the range's rate of change, up to 2 m/s while the formation turns).

The config errors of ``--ranging`` are checked without sockets at the end.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from groundstation.app.emulated import prepare, ranging_settings
from groundstation.bus import free_loopback_port
from groundstation.config import ConfigError, paper_scenario

EXE = [sys.executable, "-m", "groundstation"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}

SETTLED_EST_P95_M = 1.0
SETTLED_AS_P95_M = 3.0


@pytest.fixture(scope="module")
def config_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The built-in default, its service on a free loopback port."""
    dump = subprocess.run([*EXE, "config"], capture_output=True, text=True, timeout=60, check=True).stdout
    path = tmp_path_factory.mktemp("cfg") / "c.toml"
    path.write_text(dump.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{free_loopback_port()}"))
    return path


def _dry_run(config: Path, out: Path, *flags: str, timeout_s: float = 120.0) -> tuple[dict[str, Any], str]:
    p = subprocess.run([*EXE, "--sitl", "--config", str(config), "--headless", "--no-plots", "--out", str(out), *flags],
                       capture_output=True, text=True, timeout=timeout_s, env=ENV)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return json.loads((out / "summary.json").read_text()), p.stdout


@pytest.mark.slow
def test_vision_dry_run_encircles_on_camera_ranges(config_file: Path, tmp_path: Path) -> None:
    pytest.importorskip("av")
    pytest.importorskip("djitellopy")
    summary, _ = _dry_run(config_file, tmp_path / "run", "--driver", "tello", "--ranging", "vision", "--mocap",
                          "--duration", "15")
    assert summary["driver"] == "tello" and summary["ranging"] == "vision"
    assert summary["external_ranges"] == 0  # no simulated range source: only the camera's
    assert set(summary["final_state"].values()) == {"landed"}, summary["final_state"]
    for p in summary["phases"]:
        assert p["ok"], p
    vr = summary["vision_ranges"]
    assert set(vr) == {"a1", "a2"}
    assert vr["a1"]["video_port"] != vr["a2"]["video_port"]  # each drone streams to its own port
    for aid, v in vr.items():
        assert "error" not in v, (aid, v)
        assert v["frames"] > 100, (aid, v)  # 15 fps decoded and ranged (the encircling alone is 15 s)
        # the marker is seen only part of the time, and nothing is published for the other frames
        assert 20 <= v["ranges"] < v["frames"], (aid, v)
        assert v["scored"] >= 0.9 * v["ranges"], (aid, v)  # the stamps fall among the frames' capture times
        assert v["err_p50_m"] <= 0.02 * 2.0 + 0.02, (aid, v)
        assert v["within_2pct_2cm"] >= 0.8, (aid, v)
    est = summary["estimation_error_m"]["settled_p95"]
    anti = summary["as_error_m"]["settled_p95"]
    assert est <= SETTLED_EST_P95_M, (est, anti)
    assert anti <= SETTLED_AS_P95_M, (est, anti)


def test_ranging_option_errors() -> None:
    cfg = paper_scenario()
    with pytest.raises(ConfigError, match="--ranging vision: only for --driver tello"):
        prepare(cfg, "mavlink", ranging="vision")
    with pytest.raises(ConfigError, match="--ranging 'radar'"):
        prepare(cfg, "tello", ranging="radar")
    body = {"target": "target", "shape": "cube", "size_m": 0.28, "marker_length_m": 0.2, "marker_ids": [0, 1, 2, 3]}
    bad = cfg.replace(ranging={"video_fps": 20, "bodies": [body]})
    with pytest.raises(ConfigError, match=r"ranging\.video_fps: must be one of the Tello's 5, 15, 30, got 20"):
        prepare(bad, "tello", ranging="vision")
    other = cfg.replace(ranging={"bodies": [{**body, "target": "elsewhere"}]})
    with pytest.raises(ConfigError, match=r"ranging\.bodies: no marker body for target 'target'"):
        prepare(other, "tello", ranging="vision")
    # no table: the default cube on the team's target, at 15 fps; sensor ranging ignores the table
    s = ranging_settings(cfg)
    assert [b.target_id for b in s.layout.bodies] == ["target"] and s.video_fps == 15
    new, emu = prepare(bad, "tello", ranging="sensor")
    assert emu.ranging == "sensor" and emu.ranging_settings is None
    new, emu = prepare(cfg, "tello", ranging="vision")
    assert emu.ranging == "vision" and emu.ranging_settings is not None
    assert new.service.ranges_lost_hold_s == 0.0  # a camera team circles its estimate to find the marker again
