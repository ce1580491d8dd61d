"""``groundstation fly --operator``: the phases driven by an operator's requests on the bus, no TTY.

A real ``groundstation fly --operator`` subprocess on SITL links (loopback, a free port, a bus key
made by ``groundstation keygen``) is driven by ``control`` requests from this process (``send_control``,
signed with the same key file), while an observer session records the vehicles' odometry: nothing
takes off before ``takeoff``, the vehicles hover until ``start``, then encircle, then land.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from groundstation.app.control import send_control
from groundstation.app.launcher import bus_key_for, peer_settings
from groundstation.bus import Bus, free_loopback_port
from groundstation.config import Config, load
from groundstation.wire.protocol import Keys
from integration.stack_helpers import wait_until

EXE = [sys.executable, "-m", "groundstation"]
AGENTS = ("a1", "a2")

pytestmark = pytest.mark.slow  # a real-time flight: about 20 s


class Odometry:
    """Every agent's odometry as it arrives (wall time [s], x, y, z [m])."""

    def __init__(self, cfg: Config) -> None:
        settings = dataclasses.replace(peer_settings(cfg.zenoh), mode="client")
        self.bus = Bus(settings, Keys(cfg.zenoh.prefix), name="observer", bus_key=bus_key_for(cfg, "drivers")).open()
        self.lock = threading.Lock()
        self.samples: dict[str, list[tuple[float, float, float, float]]] = {a: [] for a in AGENTS}
        self.bus.subscribe(self.bus.keys.all_agents(), self._on, kinds=frozenset({"odom"}))

    def _on(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        with self.lock:
            self.samples.setdefault(ids["agent"], []).append((time.monotonic(), msg["x"], msg["y"], msg["z"]))

    def between(self, agent: str, t0: float, t1: float) -> list[tuple[float, float, float, float]]:
        with self.lock:
            return [s for s in self.samples[agent] if t0 <= s[0] <= t1]

    def close(self) -> None:
        self.bus.close()


class Lines:
    """The subprocess's stdout, read on a thread."""

    def __init__(self, stream: Any) -> None:
        self.text = ""
        self.lock = threading.Lock()
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: Any) -> None:
        for line in stream:
            with self.lock:
                self.text += line

    def has(self, s: str) -> bool:
        with self.lock:
            return s in self.text


def _spread_m(samples: list[tuple[float, float, float, float]]) -> float:
    """The largest horizontal distance of any sample from the first [m]."""
    x0, y0 = samples[0][1], samples[0][2]
    return max(((x - x0) ** 2 + (y - y0) ** 2) ** 0.5 for _, x, y, _ in samples)


def _control(cfg: Config, action: str) -> tuple[int, list[dict[str, Any]]]:
    return send_control(cfg, action, timeout_s=10.0, out=io.StringIO())


def test_operator_takes_off_hovers_until_start_encircles_and_lands(tmp_path: Path) -> None:
    key = tmp_path / "bus.key"
    subprocess.run([*EXE, "keygen", str(key)], capture_output=True, text=True, timeout=60, check=True)
    dump = subprocess.run([*EXE, "config"], capture_output=True, text=True, timeout=60, check=True).stdout
    assert 'bus_key_file = ""' in dump and "tcp/127.0.0.1:7447" in dump
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(dump.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{free_loopback_port()}")
                        .replace('bus_key_file = ""', f"bus_key_file = {json.dumps(str(key))}"))
    cfg = load(cfg_path)
    out = tmp_path / "run"
    p = subprocess.Popen([*EXE, "fly", "--operator", "--config", str(cfg_path), "--duration", "4", "--headless",
                          "--no-plots", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines = Lines(p.stdout)
    odom: Odometry | None = None
    try:
        assert wait_until(lambda: lines.has("waiting for take-off"), 30.0, 0.05), lines.text
        assert lines.has("groundstation control takeoff"), lines.text  # the status line says what to do
        odom = Odometry(cfg)
        t_ground = time.monotonic()
        code, acks = _control(cfg, "start")  # nothing hovers yet: refused, said so
        assert code == 1 and [(a["source"], a["ok"]) for a in acks] == [("fly", False)], acks
        assert "take off first" in acks[0]["detail"]
        time.sleep(1.0)
        t_req = time.monotonic()
        for a in AGENTS:  # nothing has taken off before the take-off request
            on_ground = odom.between(a, t_ground, t_req)
            assert len(on_ground) > 5 and max(s[3] for s in on_ground) < 0.05, (a, on_ground[-3:])

        code, acks = _control(cfg, "takeoff")
        assert code == 0, acks
        assert [(a["source"], a["ok"], sorted(a["agents"])) for a in acks] == [("fly", True, list(AGENTS))], acks
        assert wait_until(lambda: lines.has("waiting for start"), 10.0, 0.05), lines.text
        code, acks = _control(cfg, "takeoff")  # once only
        assert code == 1 and not acks[0]["ok"] and "already taken off" in acks[0]["detail"], acks
        t_up = time.monotonic()
        time.sleep(2.0)
        t_start = time.monotonic()
        for a in AGENTS:  # up, and hovering: the service's commands are not flown
            hover = odom.between(a, t_up, t_start)
            assert len(hover) > 10 and min(s[3] for s in hover) > 0.9, (a, hover[:3])
            assert _spread_m(hover) < 0.02, (a, _spread_m(hover))

        code, acks = _control(cfg, "start")
        assert code == 0 and [(a["source"], a["ok"], sorted(a["agents"])) for a in acks] == [
            ("fly", True, list(AGENTS))], acks
        time.sleep(2.0)
        for a in AGENTS:  # encircling
            moving = odom.between(a, t_start, time.monotonic())
            assert _spread_m(moving) > 0.3, (a, _spread_m(moving))
        p.wait(timeout=40)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        if odom is not None:
            odom.close()
    err = p.stderr.read() if p.stderr else ""
    assert p.returncode == 0, lines.text + err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_state"] == {"a1": "landed", "a2": "landed"}
    assert summary["end_reason"] == "end of the flight"
    op = summary["operator"]
    assert 0 < op["takeoff_after_s"] < op["start_after_s"], op
    assert 3.5 < summary["encircle_s"] < 6.0, summary["encircle_s"]
    kinds = [(e["agent"], e["trigger"], e["action"]) for e in summary["failsafe_events"]]
    for a in AGENTS:
        assert kinds.index((a, "operator", "hold")) < kinds.index((a, "operator", "resume")), kinds
    assert not any(k[2] == "land" and k[1] != "host_shutdown" for k in kinds), kinds  # no failsafe landing
