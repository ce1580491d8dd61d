"""Exit paths as a user meets them (issue 9, findings 6 and 9, part 3), on real subprocesses over loopback Zenoh.

- A second Ctrl-C never hangs: in every command (`--sitl` lockstep and real time, `fly`, `service`,
  `sim`) it cuts the motors of the vehicles the process drives, writes what it can (`summary.json`
  with `final_state`) and ends the process within 3 s with status 130. Before the fix it hung until
  SIGKILL, without `summary.json`.
- The run record is the process's own: a stranger publishing forged `truth`, `estimate` and
  failsafe `event`s on the dry run's port changes nothing in `summary.json`.
- Landing is observable: `summary.json` has each vehicle's touchdown (`landing`) and the failsafe
  actions taken (`failsafe_events`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from groundstation.app.run import RunOptions, peer_settings, run_sitl, with_loopback_port
from groundstation.bus import Bus, free_loopback_port
from groundstation.config import paper_scenario
from groundstation.wire.protocol import Keys

EXE = [sys.executable, "-m", "groundstation"]
EXIT_BOUND_S = 3.0


class Proc:
    """A ``groundstation`` subprocess whose stdout and stderr are read line by line as they come."""

    def __init__(self, args: list[str]) -> None:
        self.p = subprocess.Popen([*EXE, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._lock = threading.Lock()
        for stream in (self.p.stdout, self.p.stderr):
            threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: IO[str] | None) -> None:
        assert stream is not None
        for line in stream:
            with self._lock:
                self.lines.append(line)

    @property
    def text(self) -> str:
        with self._lock:
            return "".join(self.lines)

    def wait_for(self, marker: str, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while marker not in self.text:
            assert self.p.poll() is None, f"ended before {marker!r}:\n{self.text}"
            assert time.monotonic() < deadline, f"no {marker!r} within {timeout_s} s:\n{self.text}"
            time.sleep(0.05)

    def twice(self, sig: int = signal.SIGINT, gap_s: float = 0.3, must_outlast_first: bool = True,
              sig2: int | None = None) -> tuple[int | None, float]:
        """Send ``sig``, then ``sig2`` (default: ``sig``) ``gap_s`` later; (exit status or None if still running
        after the bound, seconds from the second signal to the end). ``must_outlast_first``: the first must not
        have ended it."""
        self.p.send_signal(sig)
        time.sleep(gap_s)
        if self.p.poll() is not None and not must_outlast_first:
            return self.p.returncode, 0.0
        assert self.p.poll() is None, f"the first signal ended it already (no second one to test):\n{self.text}"
        self.p.send_signal(sig if sig2 is None else sig2)
        t0 = time.monotonic()
        try:
            code = self.p.wait(timeout=EXIT_BOUND_S + 5.0)
        except subprocess.TimeoutExpired:
            return None, math.inf
        return code, time.monotonic() - t0

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(5)


def _config(tmp_path: Path, port: int, extra: str = "") -> Path:
    text = subprocess.run([*EXE, "config"], capture_output=True, text=True, timeout=60, check=True).stdout
    cfg = tmp_path / "c.toml"
    cfg.write_text(text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}") + extra)
    return cfg


def _second_ctrl_c(tmp_path: Path, args: list[str], marker: str, after_marker_s: float,
                   gap_s: float = 0.3) -> tuple[dict[str, Any], str, float]:
    """Run ``groundstation <args> --out <run>``, Ctrl-C it twice; it must end in time with status 130 and leave
    ``summary.json``. Returns (summary, output, seconds from the second Ctrl-C to the end)."""
    out = tmp_path / "run"
    proc = Proc([*args, "--config", str(_config(tmp_path, free_loopback_port())), "--out", str(out),
                 "--log-level", "INFO"])
    try:
        proc.wait_for(marker)
        time.sleep(after_marker_s)
        code, took_s = proc.twice(gap_s=gap_s)
    finally:
        proc.kill()
    print(f"{' '.join(args)}: second Ctrl-C to exit {took_s:.3f} s, status {code}")
    assert code is not None, f"still running {EXIT_BOUND_S + 5} s after the second Ctrl-C:\n{proc.text}"
    assert took_s < EXIT_BOUND_S, f"{took_s:.2f} s from the second Ctrl-C to the end"
    assert code == 130, proc.text
    assert "emergency stop" in proc.text
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["final_state"]) == {"a1", "a2"}
    assert summary["emergency_stop"] is True
    return summary, proc.text, took_s


def test_dry_run_lockstep_second_ctrl_c_exits_with_the_summary(tmp_path: Path) -> None:
    # the second Ctrl-C lands while the first one's orderly end draws the plots (where it used to hang)
    summary, _, _ = _second_ctrl_c(tmp_path, ["--sitl", "--steps", "3000", "--headless"],
                                   "is present (configured", 1.5, gap_s=0.3)
    assert 0 < summary["steps"] < 3000
    assert summary["final_state"] == {"a1": "landed", "a2": "landed"}
    landed = [e for e in summary["failsafe_events"] if e["trigger"] == "host_shutdown"]
    assert {e["agent"] for e in landed} == {"a1", "a2"}
    for rec in summary["landing"].values():
        assert rec["touchdown_t_s"] is not None and rec["z_m"] == 0.0


def test_dry_run_realtime_second_ctrl_c_exits_with_the_summary(tmp_path: Path) -> None:
    summary, _, _ = _second_ctrl_c(tmp_path, ["--sitl", "--mode", "realtime", "--steps", "3000", "--headless"],
                                   "is present (configured", 1.5, gap_s=0.3)
    assert summary["mode"] == "realtime" and summary["steps"] > 0


def test_fly_second_ctrl_c_while_landing_cuts_the_motors(tmp_path: Path) -> None:
    # the first Ctrl-C lands the vehicles in real time (2 s from 1 m); the second cuts their motors mid-descent
    summary, _, _ = _second_ctrl_c(tmp_path, ["fly", "--duration", "60", "--headless", "--no-plots"],
                                   "encircle", 1.0, gap_s=0.5)
    assert summary["final_state"] == {"a1": "landed", "a2": "landed"}  # as they report themselves: on the ground
    stops = {e["agent"] for e in summary["failsafe_events"] if e["action"] == "emergency_stop"}
    assert stops == {"a1", "a2"}, summary["failsafe_events"]
    for rec in summary["landing"].values():  # they had begun to land, and came down at the stop
        assert rec["landing_started_t_s"] is not None and rec["touchdown_t_s"] is not None
        assert rec["descent_s"] < 1.9 and rec["z_m"] == 0.0


def test_service_and_sim_second_ctrl_c_exit_promptly(tmp_path: Path) -> None:
    port = free_loopback_port()
    cfg = str(_config(tmp_path, port))
    svc = Proc(["service", "--config", cfg])
    sim: Proc | None = None
    try:
        svc.wait_for("(Ctrl-C to stop")
        sim = Proc(["sim", "--config", cfg, "--steps", "3000", "--speed", "1"])
        sim.wait_for("sim: 2 agent(s)")
        time.sleep(1.0)
        # their orderly end takes a few ms, and two SIGINTs sent at once are one by the time they arrive: a
        # Ctrl-C and a SIGTERM at once (counted together), so that the second comes before the first is over
        code, took_s = sim.twice(gap_s=0.0, sig2=signal.SIGTERM)
        print(f"sim: Ctrl-C + SIGTERM to exit {took_s:.3f} s, status {code}")
        assert code in (130, 143) and took_s < EXIT_BOUND_S, sim.text  # (either may arrive second)
        assert "emergency stop" in sim.text and "vehicles: a1 landed, a2 landed" in sim.text, sim.text
        code, took_s = svc.twice(gap_s=0.0, sig2=signal.SIGTERM)
        print(f"service: Ctrl-C + SIGTERM to exit {took_s:.3f} s, status {code}")
        assert code in (130, 143) and took_s < EXIT_BOUND_S, svc.text
        assert "emergency exit" in svc.text, svc.text
    finally:
        for p in (sim, svc):
            if p is not None:
                p.kill()


def _stranger(endpoint_cfg: Any, stop: threading.Event, sent: list[int]) -> None:
    """Publish forged truth, estimates and failsafe events on the dry run's port until ``stop``."""
    keys = Keys()
    bus: Bus | None = None
    while not stop.is_set() and bus is None:
        try:
            bus = Bus(endpoint_cfg, keys, name="stranger").open()
        except Exception:  # noqa: BLE001 - the service may not listen yet
            time.sleep(0.05)
    assert bus is not None
    try:
        seq = 0
        while not stop.is_set():
            for k in range(0, 121):
                far = {"x": 500.0 + k, "y": -300.0}
                bus.publish("truth", keys.truth(), {"v": 1, "t": k * 0.1, "seq": seq, "tick": k, "targets": {
                    "target": far}, "agents": {"a1": {**far, "z": 1.0}, "a2": {**far, "z": 1.0}},
                    "jumped": ["target"]})
                bus.publish("estimate", keys.estimate("target"), {
                    "v": 1, "t": k * 0.1, "seq": seq, "x": -200.0, "y": 400.0, "cov": [[1.0, 0.0], [0.0, 1.0]],
                    "min_info_eig": 1.0, "health": "ok", "agents": ["a1", "a2"], "team": ["a1", "a2"], "tick": k})
                if k % 20 == 0:
                    bus.publish("event", keys.event(), {"v": 1, "t": 0.0, "seq": seq, "level": "error",
                                                        "source": "drivers", "text": "forged", "code": "emergency_stop",
                                                        "agent": "a1"})
                seq += 1
            sent[0] += 1
            time.sleep(0.002)
    finally:
        bus.close()


def _run(cfg: Any, steps: int, on_tick: Callable[[int], None] | None = None) -> dict[str, Any]:
    return run_sitl(cfg, RunOptions(steps=steps, speed=math.inf, headless=True, plots=False, on_tick=on_tick))


def test_a_stranger_on_the_bus_cannot_forge_the_run_record() -> None:
    steps = 120
    clean = _run(with_loopback_port(paper_scenario()), steps)
    cfg = with_loopback_port(paper_scenario())
    stop = threading.Event()
    sent = [0]
    th = threading.Thread(target=_stranger, args=(peer_settings(cfg.zenoh), stop, sent), daemon=True)
    th.start()

    def on_tick(k: int) -> None:  # the forgery is on the bus before the ticks it targets
        if k == 0:
            deadline = time.monotonic() + 10.0
            while sent[0] < 3 and time.monotonic() < deadline:
                time.sleep(0.01)

    try:
        spoofed = _run(cfg, steps, on_tick)
    finally:
        stop.set()
        th.join(10.0)
    assert sent[0] >= 3, "the stranger never got on the bus"
    for key in ("jumps", "estimation_error_m", "as_error_m", "recovery_ticks", "lost_ticks", "settled_ticks",
                "final_state", "landing", "failsafe_events"):
        assert spoofed[key] == clean[key], key
    # and the record is the run's: each vehicle landed 2 s (1 m at 0.5 m/s) after the last tick
    for aid in ("a1", "a2"):
        rec = clean["landing"][aid]
        assert rec["landing_started_t_s"] == steps * 0.1 and abs(rec["descent_s"] - 2.0) < 1e-9
    assert [(e["agent"], e["trigger"]) for e in clean["failsafe_events"]] == [
        ("a1", "host_shutdown"), ("a2", "host_shutdown"), (None, "service_stopped")]


def test_a_lost_service_is_in_the_failsafe_events_with_the_landing() -> None:
    """The service's session dies mid-flight (real time, 4x): the host holds, lands land_after_s later, and the
    recorder lists both, on the world's clock, and each vehicle's touchdown."""
    from groundstation.app.launcher import Stack

    cfg = with_loopback_port(paper_scenario())
    cfg = cfg.replace(service=dataclasses.replace(cfg.service, mode="realtime"))
    stack = Stack(cfg, speed=4.0, sitl_only=True)
    try:
        stack.open(takeoff=True)
        assert stack.recorder is not None and stack.runner is not None and stack.svc_bus is not None
        stack.start_service()
        stack.start_world(10_000, 4.0)
        time.sleep(1.0)
        t_lost = stack.runner.world.t_s
        stack.svc_bus.close()  # the service's token goes with its session
        deadline = time.monotonic() + 10.0
        world = stack.runner.world
        while any(v.flying for v in world.vehicles.values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        events = list(stack.recorder.failsafe_events)
        landing = world.landing_report()
    finally:
        stack.close("test over")
    lost = {e["agent"]: e["t_s"] for e in events if e["trigger"] == "service_lost"}
    landed = {e["agent"]: e["t_s"] for e in events if e["trigger"] == "no_fresh_command"}
    assert set(lost) == set(landed) == {"a1", "a2"}, events
    for aid in ("a1", "a2"):
        assert lost[aid] >= t_lost - 0.2 and lost[aid] < t_lost + 1.0
        assert abs(landed[aid] - lost[aid] - cfg.failsafe.land_after_s) < 0.5, (lost, landed)
        assert [e["action"] for e in events if e["agent"] == aid][:2] == ["hold", "land"]
        rec = landing[aid]
        assert rec["touchdown_t_s"] is not None and abs(rec["landing_started_t_s"] - landed[aid]) < 0.3
