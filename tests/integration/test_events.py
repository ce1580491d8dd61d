"""Events on the bus (issue 12): the service publishes its events on ``<prefix>/event`` and
``groundstation service`` / ``groundstation sim`` tell a person at a terminal what happens.

A plain subscriber (``zenoh`` + ``json``, nothing of ours but the schema check) hears an outside
agent (``docs/examples/plain_agent.py``) appear, join and leave a running ``groundstation service``,
the virtual target jump, and the hold-and-land at the end. Loopback only: a free
``tcp/127.0.0.1`` port, multicast and gossip scouting off.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from groundstation.bus import free_loopback_port
from groundstation.wire.protocol import EVENT_CODES, validate

ROOT = Path(__file__).resolve().parents[2]
EXE = [sys.executable, "-m", "groundstation"]
AGENT = ROOT / "docs" / "examples" / "plain_agent.py"


def _plain_session(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", json.dumps([]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(conf)


def _wait_for(pred: Any, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def _config(tmp_path: Path, port: int) -> Path:
    text = (ROOT / "docs" / "examples" / "virtual-target.toml").read_text()
    cfg = tmp_path / "vt.toml"
    cfg.write_text(text.replace("dt_s = 0.1", f'dt_s = 0.1\n[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n', 1))
    return cfg


def test_service_publishes_and_prints_join_leave_jump_and_land(tmp_path: Path) -> None:
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    svc = subprocess.Popen([*EXE, "service", "--config", str(_config(tmp_path, port))],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    got: list[dict[str, Any]] = []
    lock = threading.Lock()
    session = None
    try:
        deadline = time.monotonic() + 20
        while session is None:
            try:
                session = _plain_session(endpoint)
            except Exception:  # noqa: BLE001 - the service is not listening yet
                assert time.monotonic() < deadline and svc.poll() is None, "the service did not start"
                time.sleep(0.2)

        def on_sample(sample: zenoh.Sample) -> None:
            with lock:
                got.append(json.loads(sample.payload.to_bytes()))

        sub = session.declare_subscriber("gs/event", on_sample)
        # a liveliness query answered by the service comes after it has our subscription (one link, in order)
        assert _wait_for(lambda: any(r.ok is not None for r in session.liveliness().get("gs/alive/service",
                                                                                       timeout=1.0)), 10)

        def codes() -> list[str]:
            with lock:
                return [m.get("code", "") for m in got]

        agent = subprocess.run([sys.executable, str(AGENT), "--virtual", "--connect", endpoint, "--id", "ext1",
                                "--start", "0", "1.2", "--rate", "20", "--seconds", "3"],
                               capture_output=True, text=True, timeout=30, cwd=ROOT)
        assert agent.returncode == 0, agent.stderr
        assert _wait_for(lambda: "agent_left" in codes(), 10), codes()
        svc.send_signal(signal.SIGINT)
        _, err = svc.communicate(timeout=20)
        assert _wait_for(lambda: "failsafe_land" in codes(), 3), codes()
        sub.undeclare()
    finally:
        if svc.poll() is None:
            svc.kill()
            svc.wait()
        if session is not None:
            session.close()
    with lock:
        msgs = list(got)
    for m in msgs:
        clean = validate("event", m)  # the published schema, field for field
        assert clean["source"] == "service" and clean["code"] in EVENT_CODES, m
    by_code = {m["code"]: m for m in msgs}
    for code in ("agent_appeared", "agent_joined", "agent_left", "target_jumped", "failsafe_land"):
        assert code in by_code, (code, [m["code"] for m in msgs])
    assert by_code["agent_joined"]["agent"] == "ext1" and by_code["agent_joined"]["target"] == "target"
    assert by_code["agent_left"]["agent"] == "ext1"
    order = [m["code"] for m in msgs if m["code"].startswith("agent_")]
    assert order.index("agent_appeared") < order.index("agent_joined") < order.index("agent_left")
    assert all(isinstance(m["tick"], int) for m in msgs if m["code"] == "target_jumped")
    # and a person at the terminal sees the same, without --log-level INFO
    assert "agent 'ext1' joined the team of target 'target'" in err, err
    assert "agent 'ext1' left the team of target 'target'" in err, err
    assert "virtual target 'target' jumped" in err, err
    assert "service: stopped after" in err, err


def test_sim_against_a_service_ends_with_a_summary_line(tmp_path: Path) -> None:
    port = free_loopback_port()
    cfg = tmp_path / "c.toml"
    dump = subprocess.run([*EXE, "config"], capture_output=True, text=True, timeout=60, check=True).stdout
    cfg.write_text(dump.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}"))
    svc = subprocess.Popen([*EXE, "service", "--config", str(cfg)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, cwd=ROOT)
    try:
        sim = subprocess.run([*EXE, "sim", "--config", str(cfg), "--steps", "20", "--speed", "max"],
                             capture_output=True, text=True, timeout=60, cwd=ROOT)
        svc.send_signal(signal.SIGINT)
        _, svc_err = svc.communicate(timeout=20)
    finally:
        if svc.poll() is None:
            svc.kill()
            svc.wait()
    assert sim.returncode == 0, sim.stderr
    last = sim.stderr.strip().splitlines()[-1]
    assert last.startswith("sim: done: 20 ticks (2.0 s simulated)"), sim.stderr
    assert "lockstep timeouts 0" in last and "a1 landed" in last and "a2 landed" in last, last
    assert "agent 'a1' is present" in svc_err and "agent 'a1' left" in svc_err, svc_err
