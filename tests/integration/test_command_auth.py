"""Nobody outside the swarm commands it (issue 9, findings 1, 2 and 7), over real Zenoh on loopback.

A driver host serving a SITL vehicle on a bus made with the swarm's key, and, each in its own
session: the service (signed, the same key), a stranger (no key, client mode, routed into every
key, as the attack on the project did it), a replayer (re-puts captured signed commands), and a
restarted service (the same key, a new session id). The host's clock is the world's simulated
time, advanced by hand, so every timing is exact.
"""

from __future__ import annotations

import dataclasses
import io
import threading
from typing import Any

import numpy as np
import pytest
import zenoh

from groundstation.app.control import send_control
from groundstation.bus import Bus, free_loopback_port
from groundstation.config import ZenohSettings, paper_scenario
from groundstation.core.target import TargetParams
from groundstation.drivers.fleet import fly_now, sitl_fleet
from groundstation.sitl.world import SimVehicle, SimWorld
from groundstation.wire.auth import new_key, write_key_file
from integration.stack_helpers import wait_until

LAND_AFTER_S = 1.0
LOST_AFTER_S = 0.5


class Scene:
    def __init__(self, ids: tuple[str, ...] = ("v1",)) -> None:
        self.key = new_key()
        self.ep = f"tcp/127.0.0.1:{free_loopback_port()}"
        self.world = SimWorld(dt_s=0.1, vehicles={a: SimVehicle(a, np.array([2.0 * i, 0.0, 0.0]))
                                                  for i, a in enumerate(ids)},
                              targets={"target": TargetParams(jumps_enabled=False)}, seed=0)
        self.hbus = Bus(ZenohSettings(listen=(self.ep,)), name="host", bus_key=self.key).open()
        self.buses: list[Bus] = [self.hbus]
        self.fleet = sitl_fleet(self.hbus, self.world, land_after_s=LAND_AFTER_S)
        self.host = self.fleet.host
        self.host.lost_after_s = LOST_AFTER_S
        for aid in self.host.agent_ids:
            self.host.gate(aid).lost_after_s = LOST_AFTER_S
        fly_now(self.fleet, 1.0)
        self.seq = 0

    def bus(self, name: str, key: bytes | None, mode: str = "peer", listen: tuple[str, ...] = (),
            connect: tuple[str, ...] = ()) -> Bus:
        b = Bus(ZenohSettings(mode=mode, listen=listen, connect=(self.ep, *connect)), name=name, bus_key=key).open()
        self.buses.append(b)
        assert b.wait_for_presence(b.keys.alive_agent("v1"), 10.0)
        return b

    def cmd(self, bus: Bus, vx_mps: float, mode: str = "velocity", seq: int | None = None,
            agent: str = "v1") -> dict[str, Any]:
        msg = {"v": 1, "t": self.world.t_s, "seq": self.seq if seq is None else seq, "mode": mode, "vx": vx_mps,
               "vy": 0.0, "vz": 0.0, "yaw": None, "ttl_s": 0.25}
        self.seq += 1
        bus.publish("cmd", bus.keys.cmd(agent), msg)
        return msg

    def send_until_received(self, bus: Bus, vx_mps: float, mode: str = "velocity") -> None:
        """Publish until the host's bus has taken one more sample off the wire (accepted or not)."""
        def delivered() -> bool:
            before = self.hbus.stats.received
            self.cmd(bus, vx_mps, mode)
            return wait_until(lambda: self.hbus.stats.received > before, 0.5)

        assert wait_until(delivered, 10.0, period_s=0.0)

    def step(self, seconds: float) -> None:
        for _ in range(round(seconds / self.world.dt_s)):
            self.host.tick(self.world.t_s)
            self.world.advance()
        self.host.tick(self.world.t_s)

    @property
    def vx_mps(self) -> float:
        return float(self.world.vehicles["v1"].commanded_mps[0])

    def vx_of(self, agent: str) -> float:
        return float(self.world.vehicles[agent].commanded_mps[0])

    def close(self) -> None:
        self.host.shutdown("test over")
        self.fleet.close()
        for b in reversed(self.buses):
            b.close()


@pytest.fixture()
def scene():
    s = Scene()
    yield s
    s.close()


def test_a_strangers_commands_are_refused_and_the_services_flown(scene: Scene) -> None:
    service = scene.bus("service", scene.key)
    service.declare_token(service.keys.alive_service())
    stranger = scene.bus("stranger", None, mode="client")
    scene.send_until_received(stranger, 4.0)
    scene.send_until_received(stranger, 0.0, mode="land")
    scene.step(0.1)
    assert scene.hbus.stats.rejected_by_reason["unsigned"] >= 2
    assert scene.host.commands_received == 0 and not scene.host.gate("v1").landed
    assert scene.vx_mps == 0.0

    scene.send_until_received(service, 1.0)
    scene.step(0.1)
    assert scene.host.commands_received == 1 and scene.vx_mps == pytest.approx(1.0)
    assert scene.host.bound_sid == service.sid

    # a message signed with another key is as good as unsigned
    impostor = scene.bus("impostor", new_key())
    scene.send_until_received(impostor, -3.0)
    assert scene.hbus.stats.rejected_by_reason["bad_signature"] >= 1
    assert scene.host.commands_received == 1


def test_a_replayed_signed_command_is_refused(scene: Scene) -> None:
    svc_ep = f"tcp/127.0.0.1:{free_loopback_port()}"  # the spy listens in on the service's own session
    service = scene.bus("service", scene.key, listen=(svc_ep,))
    service.declare_token(service.keys.alive_service())
    captured: list[tuple[bytes, bytes | None]] = []
    got = threading.Event()
    spy = scene.bus("spy", None, connect=(svc_ep,))

    def on_sample(sample: zenoh.Sample) -> None:
        att = sample.attachment
        captured.append((sample.payload.to_bytes(), att.to_bytes() if att is not None else None))
        got.set()

    sub = spy.session.declare_subscriber(spy.keys.cmd("v1"), on_sample)
    try:
        def captured_one() -> bool:
            scene.cmd(service, 2.0)
            return got.wait(0.5)

        assert wait_until(captured_one, 10.0, period_s=0.0)
        n = scene.seq
        assert wait_until(lambda: scene.host.commands_received >= n, 5.0)
        scene.cmd(service, 0.5)  # a newer one: the replay below is older than what was applied
        assert wait_until(lambda: scene.host.commands_received >= n + 1, 5.0)
        payload, att = captured[0]
        assert att is not None and att.startswith(b"gsauth1 ")
        before = scene.host.refused["replayed"]
        received = scene.host.commands_received

        def replayed() -> bool:
            spy.put_raw(spy.keys.cmd("v1"), payload, attachment=att)
            return wait_until(lambda: scene.host.refused["replayed"] > before, 0.5)

        assert wait_until(replayed, 10.0, period_s=0.0)
        assert scene.host.commands_received == received
        assert scene.host.gate("v1").command.vx_mps == pytest.approx(0.5)
        # the same bytes for another agent's key do not verify (the key expression is signed)
        spy.put_raw(spy.keys.cmd("v2"), payload, attachment=att)
    finally:
        sub.undeclare()


def test_a_wildcard_token_is_not_the_service(scene: Scene) -> None:
    service = scene.bus("service", scene.key)
    service.declare_token(service.keys.alive_service())
    scene.send_until_received(service, 1.0)
    scene.step(0.1)
    stranger = scene.bus("stranger", None, mode="client")
    before = scene.host.refused["foreign_token"]
    tok = stranger.session.liveliness().declare_token(f"{stranger.keys.prefix}/alive/**")
    assert wait_until(lambda: scene.host.refused["foreign_token"] > before, 5.0)
    tok.undeclare()
    assert wait_until(lambda: scene.host.refused["foreign_token"] > before + 1, 5.0)
    assert scene.host.gate("v1").lost is None
    scene.cmd(service, 1.5)
    assert wait_until(lambda: scene.host.commands_received >= 2, 5.0)
    scene.step(0.1)
    assert scene.vx_mps == pytest.approx(1.5)  # still flying the service's commands


def test_a_restarted_service_or_a_squatter_does_not_resume_motion(scene: Scene) -> None:
    first = scene.bus("service", scene.key)
    first.declare_token(first.keys.alive_service())
    scene.send_until_received(first, 1.0)
    scene.step(0.1)
    assert scene.vx_mps == pytest.approx(1.0)
    first.close()  # the service dies: its token goes
    assert wait_until(lambda: scene.host.gate("v1").lost is not None, 5.0)
    scene.step(0.1)
    assert scene.vx_mps == 0.0  # held at once

    # a squatter (no key) and a restarted service (the same key, a new session) both appear
    squatter = scene.bus("squatter", None)
    squatter.declare_token(squatter.keys.alive_service())
    restarted = scene.bus("restarted", scene.key)
    restarted.declare_token(restarted.keys.alive_service())
    assert restarted.sid != first.sid
    scene.send_until_received(squatter, 3.0)
    scene.send_until_received(restarted, 2.0)
    scene.step(0.2)
    assert scene.vx_mps == 0.0
    assert scene.host.refused["other_service"] >= 1
    assert "waiting for an operator" in scene.host.gate("v1").decide(scene.world.t_s).reason

    # an operator resumes: the next signing service is bound and flown
    assert scene.host.resume("test operator") == ["v1"]
    scene.send_until_received(restarted, 2.0)
    scene.step(0.1)
    assert scene.host.bound_sid == restarted.sid and scene.vx_mps == pytest.approx(2.0)


def test_without_an_operator_the_vehicle_lands(scene: Scene) -> None:
    first = scene.bus("service", scene.key)
    first.declare_token(first.keys.alive_service())
    scene.send_until_received(first, 1.0)
    scene.step(0.1)
    # the service stalls (SIGSTOP): its token stays, its commands stop; then it goes on
    scene.step(LOST_AFTER_S + 0.3)
    scene.send_until_received(first, 1.0)
    scene.step(0.1)
    assert scene.host.gate("v1").lost is not None and scene.vx_mps == 0.0
    for _ in range(20):
        scene.cmd(first, 1.0)  # commands keep coming, yet they neither fly nor put off the landing
        scene.step(0.1)
    assert scene.host.gate("v1").landed
    scene.step(3.0)  # the SITL descent: 1 m at 0.5 m/s
    assert scene.host.final_states() == {"v1": "landed"}
    assert scene.world.vehicles["v1"].position_m[2] == pytest.approx(0.0)


# --------------------------------------------------------------------------- operator control


@pytest.fixture()
def pair(tmp_path):
    s = Scene(("v1", "v2"))
    key_file = tmp_path / "bus.key"
    write_key_file(key_file, s.key)
    cfg = paper_scenario()
    s.cfg = cfg.replace(zenoh=dataclasses.replace(cfg.zenoh, listen=(s.ep,), bus_key_file=str(key_file)))
    yield s
    s.close()


def _fly_both(s: Scene, service: Bus, vx_mps: float) -> None:
    for a in ("v1", "v2"):
        s.cmd(service, vx_mps, agent=a)


def _flying_both(s: Scene, service: Bus, vx_mps: float) -> bool:
    _fly_both(s, service, vx_mps)
    s.step(0.1)
    return s.vx_of("v1") == pytest.approx(vx_mps) and s.vx_of("v2") == pytest.approx(vx_mps)


def test_operator_hold_resume_and_land_over_the_bus(pair: Scene) -> None:
    s = pair
    service = s.bus("service", s.key)
    service.declare_token(service.keys.alive_service())
    assert wait_until(lambda: _flying_both(s, service, 1.0), 10.0)

    code, acks = send_control(s.cfg, "hold", timeout_s=5.0, out=io.StringIO())
    assert code == 0 and sorted(acks[0]["agents"]) == ["v1", "v2"] and acks[0]["ok"]
    for _ in range(40):  # 4 s, beyond land_after_s: the service's commands are not flown, nobody lands
        _fly_both(s, service, 1.0)
        s.step(0.1)
        assert s.vx_of("v1") == 0.0 and s.vx_of("v2") == 0.0
    assert not s.host.gate("v1").landed and not s.host.gate("v2").landed

    code, acks = send_control(s.cfg, "resume", ["v1"], timeout_s=5.0, out=io.StringIO())
    assert code == 0 and acks[0]["agents"] == ["v1"]
    _fly_both(s, service, 1.0)
    assert wait_until(lambda: s.host.commands_received > 0 and s.host.gate("v1").command is not None, 5.0)
    assert wait_until(lambda: (s.cmd(service, 1.0, agent="v1"), s.step(0.1), s.vx_of("v1"))[2] == 1.0, 5.0)
    assert s.vx_of("v2") == 0.0  # still held

    code, acks = send_control(s.cfg, "land", ["v2"], reason="test", timeout_s=5.0, out=io.StringIO())
    assert code == 0 and acks[0]["agents"] == ["v2"]
    assert s.host.gate("v2").landed and not s.host.gate("v1").landed


def test_an_unsigned_control_request_is_ignored(pair: Scene) -> None:
    s = pair
    service = s.bus("service", s.key)
    service.declare_token(service.keys.alive_service())
    assert wait_until(lambda: _flying_both(s, service, 1.0), 10.0)
    stranger_cfg = s.cfg.replace(zenoh=dataclasses.replace(s.cfg.zenoh, bus_key_file=""))
    out = io.StringIO()
    code, acks = send_control(stranger_cfg, "land", timeout_s=2.0, out=out)
    assert code == 1 and acks == [] and "no acknowledgement" in out.getvalue()
    assert s.hbus.stats.rejected_by_reason["unsigned"] >= 1
    assert not s.host.gate("v1").landed and not s.host.gate("v2").landed


def test_keygen_writes_a_private_key_file_and_never_overwrites(tmp_path) -> None:
    import os
    import subprocess
    import sys

    from groundstation.wire.auth import read_key_file

    path = tmp_path / "lab.key"
    run = [sys.executable, "-m", "groundstation", "keygen", str(path)]
    first = subprocess.run(run, capture_output=True, text=True, timeout=60)
    assert first.returncode == 0 and "bus_key_file" in first.stdout
    assert (os.stat(path).st_mode & 0o777) == 0o600 and len(read_key_file(path)) == 32
    key = path.read_bytes()
    again = subprocess.run(run, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "not overwriting" in again.stderr and path.read_bytes() == key
