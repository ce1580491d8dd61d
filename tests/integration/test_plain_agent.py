"""The external agent of ``docs/examples/plain_agent.py`` against a real-time dry run, over real Zenoh.

Loopback only: the service listens on a free ``tcp/127.0.0.1`` port, everything else
connects there, and multicast and gossip scouting are off.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from groundstation.app.run import RunOptions, peer_settings, run_sitl, with_loopback_port
from groundstation.bus import Bus
from groundstation.config import paper_scenario
from groundstation.wire.protocol import Keys

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "docs" / "examples" / "plain_agent.py"
AGENT = "ext1"
OUR_PACKAGES = {"groundstation", "drivers", "sitl"}


def _imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                names.add("." * node.level + (node.module or ""))
            elif node.module:
                names.add(node.module.split(".")[0])
    return names


def test_example_imports_nothing_of_ours() -> None:
    mods = _imported_modules(EXAMPLE)
    assert "zenoh" in mods
    assert not mods & OUR_PACKAGES, f"the example imports {sorted(mods & OUR_PACKAGES)}"
    assert not any(m.startswith(".") for m in mods)
    others = mods - {"zenoh"} - set(sys.stdlib_module_names)
    assert not others, f"non-stdlib imports: {sorted(others)}"


def _wait_listening(endpoint: str, timeout_s: float) -> None:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def test_plain_agent_joins_a_realtime_team() -> None:
    base = paper_scenario()
    target = base.targets[0]
    # a static target at the origin, which is where the example's simulated target is
    motion = dataclasses.replace(target.motion, drift_m=0.0, jumps_enabled=False)
    cfg = with_loopback_port(base.replace(
        service=dataclasses.replace(base.service, mode="realtime", accept_new_agents=True),
        targets=(dataclasses.replace(target, motion=motion),),
    ))
    endpoint = cfg.zenoh.listen[0]
    assert endpoint.startswith("tcp/127.0.0.1:")
    assert not cfg.zenoh.multicast_scouting and not cfg.zenoh.gossip_scouting
    keys = Keys(cfg.zenoh.prefix)

    result: dict[str, Any] = {}

    def dry_run() -> None:
        try:
            result["summary"] = run_sitl(cfg, RunOptions(steps=160, speed=2.0, headless=True, plots=False))
        except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
            result["error"] = exc

    run = threading.Thread(target=dry_run, name="dry-run", daemon=True)
    run.start()
    _wait_listening(endpoint, 10.0)

    teams: list[list[str]] = []
    cmds: list[dict[str, Any]] = []
    lock = threading.Lock()

    def on_estimate(kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        with lock:
            teams.append(list(msg.get("team", [])))

    def on_cmd(kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        with lock:
            cmds.append(msg)

    observer = Bus(peer_settings(cfg.zenoh), keys, name="observer").open()
    try:
        assert observer.wait_for_presence(keys.alive_service(), 10.0), "the service never appeared"
        observer.subscribe(keys.estimate(target.id), on_estimate)
        observer.subscribe(keys.cmd(AGENT), on_cmd)
        proc = subprocess.run(
            [sys.executable, str(EXAMPLE), "--connect", endpoint, "--id", AGENT, "--target", target.id,
             "--target-pos", "0", "0", "--start", "3", "0", "--seconds", "3"],
            capture_output=True, text=True, timeout=60, cwd=ROOT,
        )
        assert proc.returncode == 0, proc.stderr
        report = json.loads(proc.stdout.strip().splitlines()[-1])
        run.join(timeout=60)
        assert not run.is_alive(), "the dry run did not end"
    finally:
        observer.close()

    assert "error" not in result, repr(result.get("error"))
    assert result["summary"]["mode"] == "realtime"
    # the agent heard the service and flew its velocity commands
    assert report["agent"] == AGENT
    # docs/protocol.md shows this line: the same fields (its values are an example)
    doc = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    shown = json.loads(re.split(r"agent's last\s+line is, for example:", doc, maxsplit=1)[1]
                       .split("```json", 1)[1].split("```", 1)[0])
    assert set(shown) == set(report), (sorted(shown), sorted(report))
    assert report["commands"]["velocity"] >= 5, report
    assert report["rejected"] == 0, report
    assert not report["landed"], report
    # it was flown as a third member of the formation: 2 m from the static target
    assert abs(report["range_m"] - cfg.controller.radius_m) < 0.5, report
    with lock:
        assert any(AGENT in t for t in teams), f"no estimate listed {AGENT!r} in its team: {teams[-3:]}"
        assert any(set(t) == {"a1", "a2", AGENT} for t in teams)
        velocity = [c for c in cmds if c["mode"] == "velocity"]
    assert len(velocity) >= 5
    assert all(c["ttl_s"] == cfg.service.cmd_ttl_s for c in velocity)
