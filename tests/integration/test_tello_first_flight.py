"""The first flight of docs/drivers/tello.md, against emulated Tellos: ``groundstation fly`` (in-process) with
docs/examples/tellos-room.toml (three Tello EDUs around a virtual target), its addresses and ports pointed at
emulated drones on 127.0.0.2-4 standing where the config's frames say. The whole path runs: Fleet.from_config ->
the Tello link (djitellopy) -> the host -> the real-time service with its virtual target -> rc -> the emulator."""

from __future__ import annotations

import dataclasses
import math
import threading
from pathlib import Path

import numpy as np
import pytest
from contract.factories_tello import process_ports

from groundstation.app.fly import FlyOptions, run_fly
from groundstation.app.run import with_loopback_port
from groundstation.config import load
from groundstation.sitl.tello_emulator import TelloEmulator, TelloEmulatorOptions, free_udp_port
from groundstation.sitl.world import SimVehicle
from integration.stack_helpers import wait_until

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow  # a 15 s real-time flight of three drones: about 25 s


def test_the_documented_room_config_flies_three_emulated_tellos_around_the_virtual_target(tmp_path: Path) -> None:
    cfg = load(ROOT / "docs" / "examples" / "tellos-room.toml")
    local, state = process_ports()
    port = free_udp_port("127.0.0.2")
    ips = {a.id: f"127.0.0.{i + 2}" for i, a in enumerate(cfg.agents)}
    emu = TelloEmulator({a.id: (ips[a.id], SimVehicle(a.id, np.array([*a.frame.origin_m[:2], 0.0]),
                                                      yaw_rad=a.frame.yaw_rad)) for a in cfg.agents},
                        TelloEmulatorOptions(command_port=port, state_port=state, takeoff_s=1.0))
    emu.start()
    links = tuple(dataclasses.replace(ln, uri="tello://127.0.0.2", options={
        **ln.options, "command_port": port, "local_command_port": local, "state_port": state}) for ln in cfg.links)
    agents = tuple(dataclasses.replace(a, vehicle={"ip": ips[a.id]}) for a in cfg.agents)
    cfg = with_loopback_port(cfg.replace(links=links, agents=agents))
    angles: dict[str, list[float]] = {a.id: [] for a in cfg.agents}
    stop = threading.Event()

    def watch() -> None:  # where the drones really are: their bearing from the target's start (0, 0)
        while not stop.wait(0.2):
            for aid in angles:
                x, y, z, _ = emu.truth(aid)
                if z > 0.5:
                    angles[aid].append(math.atan2(y, x))

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    try:
        summary, code = run_fly(cfg, FlyOptions(duration_s=15.0, headless=True, plots=False, out_dir=tmp_path / "r"))
        # the driver calls a drone on the ground at h <= LANDED_HEIGHT_M (5 cm); the emulated one touches down
        # ~0.1 s later (0.5 m/s): give it that (under load, longer) before the emulator stops stepping it
        touched_down = wait_until(lambda: all(not d.flying for d in emu.drones.values()), 3.0)
    finally:
        stop.set()
        th.join()
        emu.close()
    assert code == 0, summary.get("end_reason")
    assert summary["final_state"] == {"t1": "landed", "t2": "landed", "t3": "landed"}
    assert all(p["ok"] for p in summary["phases"]), [p for p in summary["phases"] if not p["ok"]]
    assert summary["as_error_m"]["settled_p95"] < 0.5, summary["as_error_m"]  # 0.26 m measured once
    assert touched_down, {n: emu.truth(n) for n, d in emu.drones.items() if d.flying}
    for aid, a in angles.items():  # each really went round: more than a quarter turn (0.4 rad/s for ~15 s)
        swept = float(np.sum(np.abs(np.diff(np.unwrap(a)))))
        assert swept > math.pi / 2, (aid, swept)
