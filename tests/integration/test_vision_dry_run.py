"""``groundstation --sitl --driver tello --ranging vision`` (issue 13 part 6), as a user runs it.

Each emulated Tello streams its SITL camera view of the default cube as H.264 on its own video port (the SDK 3.0
``port`` command), djitellopy decodes it, the marker pipeline ranges it and the ranges go on the bus stamped with
the frames' capture times; the real Tello driver flies on a motion-capture bridge's poses (``--mocap``: dead
reckoning's drift would hide what the camera costs). The run encircles the target, and the ranges published are
scored against the true distance at their stamps (``summary.json``'s ``vision_ranges``, from the emulator's own
record of every frame's capture time and true pose).

The default scenario, the target's jumps included (up to 2.1 m at the 2 m radius: one can throw it out of both
cameras' +-35 deg field of view). What keeps it in view: the driver's heading loop (the set-point's rate fed
forward; tests/unit/test_tello_heading.py), a formation that turns no faster than a Tello can yaw, and the search of
a team whose ranges are lost (hold, face the estimate or another agent's sighting, sweep; tests/unit/test_search.py).

The bounds, over the last 60 % of the encircle phase's ticks with an estimate: the median |e_hat| within
``TAIL_MEDIAN_M`` and at least ``TAIL_WITHIN_0_3_M`` of those ticks within 0.3 m, against a start 4-6 m off (the team
takes off and finds the target first); at least half of the jumps it could recover from recovered; each camera
ranging in at least ``RANGED_SHARE`` of its frames. Measured: ``BOUNDS_MEASURED``; 30 s runs in docs/benchmarks.md.
The ranges: their median error within the pipeline's 2 % + 2 cm at 2 m and at least half of
them within 2 % + 2 cm of the true distance at their stamps (the rest are the stamps' error times the range's rate
of change while the formation turns, up to 2 m/s: the video's lag grows when the machine is loaded, and the stamps
subtract a fixed 1/fps + 20 ms).

The config errors of ``--ranging`` are checked without sockets at the end.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from groundstation.app.emulated import VISION_SEARCH_YAW_RATE_RAD_S, prepare, ranging_settings
from groundstation.bus import free_loopback_port
from groundstation.config import ConfigError, paper_scenario

EXE = [sys.executable, "-m", "groundstation"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}

TAIL_MEDIAN_M = 0.5
TAIL_WITHIN_0_3_M = 0.4
RANGED_SHARE = 0.25
BOUNDS_MEASURED = """20 s runs, 2026-12-15, load 3.3-7.9 (4 bench runs, groundstation.app.bench_vision_dry_run --runs 4
--duration 20, and this test 3 times, passed, 29 s each): tail median |e_hat| 0.056-0.184 m, 66-82 % of the tail
within 0.3 m, each camera ranging 45-63 % of its frames, 4 or 5 of the 5 judged jumps recovered, the ranges'
median error 4-28 mm and 74-97 % within 2 % + 2 cm (the worse figures at the higher loads)."""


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
def test_vision_dry_run_keeps_the_jumping_target_on_camera_ranges(config_file: Path, tmp_path: Path) -> None:
    pytest.importorskip("av")
    pytest.importorskip("djitellopy")
    assert "jumps_enabled = true" in config_file.read_text()  # the default scenario, jumps and all
    summary, _ = _dry_run(config_file, tmp_path / "run", "--driver", "tello", "--ranging", "vision", "--mocap",
                          "--duration", "20")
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
        assert v["frames"] > 150, (aid, v)  # 15 fps decoded and ranged (the encircling alone is 20 s)
        # the marker is in the picture much of the time, and nothing is published for the other frames
        assert RANGED_SHARE * v["frames"] <= v["ranges"] < v["frames"], (aid, v)
        assert v["scored"] >= 0.9 * v["ranges"], (aid, v)  # the stamps fall among the frames' capture times
        assert v["err_p50_m"] <= 0.02 * 2.0 + 0.02, (aid, v)
        assert v["within_2pct_2cm"] >= 0.5, (aid, v)
    # it keeps the target: over the last 60 % of the encircle phase's ticks with an estimate, the median error and
    # the share within 0.3 m; and the estimate recovers from the jumps (null: never; "too_close_to_end": not judged)
    k0, k1 = summary["scored_ticks"]
    rows = [r for r in csv.DictReader((tmp_path / "run" / "ticks.csv").open())
            if r["est_err_m"] and k0 <= int(r["tick"]) < k1]
    tail = [float(r["est_err_m"]) for r in rows[int(0.4 * len(rows)):]]
    assert len(tail) >= 60, len(tail)
    assert statistics.median(tail) <= TAIL_MEDIAN_M, sorted(tail)
    assert sum(e <= 0.3 for e in tail) >= TAIL_WITHIN_0_3_M * len(tail), sorted(tail)
    judged = [r for r in summary["recovery_ticks"] if r != "too_close_to_end"]
    assert sum(r is not None for r in judged) >= 0.5 * len(judged), summary["recovery_ticks"]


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
    # the ranges-lost failsafe stays on, and a camera team that lost its marker holds and turns to find it again
    assert new.service.ranges_lost_hold_s == cfg.service.ranges_lost_hold_s > 0
    assert new.service.search_yaw_rate_rad_s == VISION_SEARCH_YAW_RATE_RAD_S
    own = cfg.replace(service=dataclasses.replace(cfg.service, search_yaw_rate_rad_s=-0.3))
    assert prepare(own, "tello", ranging="vision")[0].service.search_yaw_rate_rad_s == -0.3  # the config's own
    assert prepare(cfg, "tello", ranging="sensor")[0].service.search_yaw_rate_rad_s == 0.0
    # the formation never turns faster than 85 % of a Tello's 90 deg/s yaw: the default's 75 deg/s leaves the boost
    # (75 deg/s more) 1.5 deg/s
    slow = cfg.replace(controller=dataclasses.replace(cfg.controller, omega_rad_per_tick=0.05))
    for c in (cfg, slow):
        turn = prepare(c, "tello", ranging="vision")[0].controller
        assert turn.omega_rad_per_tick + turn.excitation_boost_rad_per_tick == pytest.approx(
            0.85 * math.radians(90.0) * cfg.dt_s)
    assert prepare(cfg, "tello", ranging="sensor")[0].controller.excitation_boost_rad_per_tick == (
        cfg.controller.excitation_boost_rad_per_tick)


def test_vision_refuses_a_tello_without_the_port_command() -> None:
    """An SDK 2.0 Tello cannot move its video off port 11111, so two could not stream at once: the start is refused
    naming the drone and its answer, over real UDP against the emulator, and the emulator is stopped."""
    import threading
    from types import SimpleNamespace

    _, emu = prepare(paper_scenario(), "tello", ranging="vision")
    emu.emulator_options = {"sdk": "20"}
    world = SimpleNamespace(targets={}, tick_listeners=[], dt_s=0.1)
    with pytest.raises(RuntimeError, match=r"a1: the Tello at 127\.0\.0\.2 answered 'unknown command: port .*SDK 3\.0"):
        emu.start(world, SimpleNamespace())
    assert emu.emulator is None and emu.vision == {}
    assert not [t.name for t in threading.enumerate() if t.name.startswith(("tello-emu", "vision-open", "ranging-"))]
