"""The Tello emulator (``groundstation.sitl.tello_emulator``) over real UDP on loopback, with plain sockets."""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest

from groundstation.sitl.tello_emulator import TelloEmulator, TelloEmulatorOptions, free_udp_port
from groundstation.sitl.world import SimVehicle
from groundstation.wire.tello import TelloProtocolError, parse_read_reply, parse_reply, parse_state


class Client:
    """A bare SDK client: one command socket, one state socket, both on 127.0.0.1."""

    def __init__(self, state_port: int) -> None:
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind(("127.0.0.1", 0))
        self.state = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.state.bind(("127.0.0.1", state_port))

    def send(self, addr: tuple[str, int], text: str) -> None:
        self.cmd.sendto(text.encode(), addr)

    def ask(self, addr: tuple[str, int], text: str, timeout_s: float = 2.0) -> str | None:
        """Send ``text`` and return the next reply from ``addr`` (None on timeout)."""
        self.send(addr, text)
        return self.reply(addr, timeout_s)

    def reply(self, addr: tuple[str, int], timeout_s: float = 2.0) -> str | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.cmd.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                data, src = self.cmd.recvfrom(2048)
            except TimeoutError:
                return None
            if src == addr:
                return data.decode()
        return None

    def states(self, seconds: float) -> list[tuple[str, bytes]]:
        """(source ip, datagram) of the state strings received over ``seconds``."""
        out = []
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.state.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                data, src = self.state.recvfrom(2048)
            except TimeoutError:
                break
            out.append((src[0], data))
        return out

    def drain_states(self) -> None:
        self.state.setblocking(False)
        try:
            while True:
                self.state.recvfrom(2048)
        except BlockingIOError:
            pass
        finally:
            self.state.setblocking(True)

    def close(self) -> None:
        self.cmd.close()
        self.state.close()


def make(n: int = 1, **opts: object) -> tuple[TelloEmulator, Client]:
    port, sport = free_udp_port(), free_udp_port()
    o = TelloEmulatorOptions(command_port=port, state_port=sport, **opts)  # type: ignore[arg-type]
    drones = {f"d{i}": (f"127.0.0.{i + 2}", SimVehicle(f"d{i}", np.array([2.0 * i, 0.0, 0.0]), yaw_rad=0.0))
              for i in range(n)}
    emu = TelloEmulator(drones, o)
    emu.start()
    return emu, Client(sport)


@pytest.fixture
def one() -> Iterator[tuple[TelloEmulator, Client, tuple[str, int]]]:
    emu, c = make(1, takeoff_s=0.5)
    try:
        yield emu, c, emu.drones["d0"].address
    finally:
        c.close()
        emu.close()


def test_nothing_before_command_then_ok_and_state_at_10_hz(one: tuple[TelloEmulator, Client, tuple]) -> None:
    _, c, a = one
    assert c.ask(a, "battery?", 0.3) is None  # not in SDK mode: ignored
    assert c.states(0.3) == []
    assert c.ask(a, "command") == "ok"
    got = c.states(1.05)
    assert 8 <= len(got) <= 12, len(got)
    assert {ip for ip, _ in got} == {"127.0.0.2"}
    s = parse_state(got[-1][1])
    assert s.sdk == "2.0" and s.mission_pad is None and s.height_m == 0.0 and s.battery_pct == 87


def test_read_replies_in_the_firmwares_formats(one: tuple[TelloEmulator, Client, tuple]) -> None:
    _, c, a = one
    assert c.ask(a, "command") == "ok"
    assert c.ask(a, "height?") == "0dm"
    assert c.ask(a, "tof?") == "100mm"
    assert c.ask(a, "temp?") == "85~88C"
    assert c.ask(a, "time?") == "0s"
    assert c.ask(a, "battery?") == "87"
    assert c.ask(a, "sdk?") == "20"
    assert c.ask(a, "fly to the moon") == "unknown command: fly to the moon"
    assert parse_reply(c.ask(a, "barrel roll") or "").kind == "unknown"
    assert parse_read_reply("tof?", c.ask(a, "tof?") or "") == pytest.approx(0.1)


def test_moves_on_the_ground_say_motor_stop_and_rc_is_never_answered(one: tuple[TelloEmulator, Client, tuple]) -> None:
    _, c, a = one
    assert c.ask(a, "command") == "ok"
    assert c.ask(a, "forward 50") == "error Motor stop"
    assert c.ask(a, "cw 90") == "error Motor stop"
    assert c.ask(a, "rc 10 20 30 40", 0.4) is None


def test_takeoff_answers_when_the_climb_is_done_then_rc_flies_body_frame(one: tuple[TelloEmulator, Client, tuple]
                                                                        ) -> None:
    emu, c, a = one
    assert c.ask(a, "command") == "ok"
    t0 = time.monotonic()
    assert c.ask(a, "takeoff", 3.0) == "ok"
    took = time.monotonic() - t0
    assert 0.45 <= took <= 1.0, took
    x, y, z, yaw = emu.truth("d0")
    assert z == pytest.approx(0.8, abs=0.02)
    assert c.ask(a, "height?") == "8dm"
    # rc 0 50 0 0 = forward at 0.5 m/s (0.01 m/s per unit); the drone faces world +x (yaw 0)
    end = time.monotonic() + 1.5
    while time.monotonic() < end:
        c.send(a, "rc 0 50 0 0")
        time.sleep(0.1)
    x2, y2, _, _ = emu.truth("d0")
    assert 0.5 <= x2 - x <= 0.8 and abs(y2 - y) < 0.02
    c.drain_states()
    s = parse_state(c.states(0.15)[-1][1])
    assert s.velocity_mps[0] == pytest.approx(0.5, abs=0.1) and s.height_m == pytest.approx(0.8, abs=0.02)
    # rc a > 0 is to the right: world -y when facing +x; d < 0 turns counter-clockwise
    for _ in range(10):
        c.send(a, "rc 30 0 0 -45")
        time.sleep(0.1)
    c.send(a, "rc 0 0 0 0")
    time.sleep(0.5)
    _, y3, _, yaw3 = emu.truth("d0")
    assert y3 < y2 - 0.1 and yaw3 > yaw + 0.5
    c.drain_states()
    s = parse_state(c.states(0.15)[-1][1])
    assert s.yaw_rad == pytest.approx(yaw3, abs=math.radians(3))  # ccw on our side of the wire
    assert c.ask(a, "land", 5.0) == "ok"
    assert emu.truth("d0")[2] == pytest.approx(0.0) and not emu.drones["d0"].flying


def test_emergency_cuts_the_motors_with_no_reply(one: tuple[TelloEmulator, Client, tuple]) -> None:
    emu, c, a = one
    assert c.ask(a, "command") == "ok"
    assert c.ask(a, "takeoff", 3.0) == "ok"
    assert c.ask(a, "emergency", 0.4) is None
    assert not emu.drones["d0"].flying and emu.truth("d0")[2] == 0.0


def test_auto_land_after_silence() -> None:
    emu, c = make(1, takeoff_s=0.2, auto_land_s=1.0)
    try:
        a = emu.drones["d0"].address
        assert c.ask(a, "command") == "ok" and c.ask(a, "takeoff") == "ok"
        c.send(a, "rc 0 30 0 0")
        time.sleep(0.8)
        assert emu.drones["d0"].flying and not emu.drones["d0"].vehicle.landing
        time.sleep(0.4)  # 1.2 s since the rc: landing by itself
        assert emu.drones["d0"].auto_landed
        time.sleep(2.0)
        assert not emu.drones["d0"].flying
    finally:
        c.close()
        emu.close()


def test_four_drones_answer_from_their_own_addresses() -> None:
    emu, c = make(4, takeoff_s=0.3)
    try:
        addrs = [d.address for d in emu.drones.values()]
        assert [ip for ip, _ in addrs] == ["127.0.0.2", "127.0.0.3", "127.0.0.4", "127.0.0.5"]
        for a in addrs:
            assert c.ask(a, "command") == "ok"
        got = c.states(0.5)
        assert {ip for ip, _ in got} == {ip for ip, _ in addrs}
        c.send(addrs[2], "takeoff")
        assert c.reply(addrs[2], 2.0) == "ok"
        assert [d.flying for d in emu.drones.values()] == [False, False, True, False]
    finally:
        c.close()
        emu.close()


def test_faults_loss_delay_and_silence(one: tuple[TelloEmulator, Client, tuple]) -> None:
    emu, c, a = one
    d = emu.drones["d0"]
    assert c.ask(a, "command") == "ok"
    d.set_faults(delay_s=0.3)
    t0 = time.monotonic()
    assert c.ask(a, "battery?") == "87"
    assert time.monotonic() - t0 >= 0.28
    d.set_faults(delay_s=0.0, loss=0.5)
    answered = sum(c.ask(a, "battery?", 0.15) is not None for _ in range(40))
    assert 3 <= answered <= 25, answered  # each way 50 %: about a quarter answered
    d.set_faults(loss=0.0, silent=True)
    c.drain_states()
    assert c.ask(a, "battery?", 0.3) is None
    assert c.states(0.3) == []
    d.set_faults(silent=False)
    assert c.ask(a, "battery?") == "87"


def test_only_loopback() -> None:
    with pytest.raises(ValueError, match="loopback"):
        TelloEmulator({"x": ("192.168.10.1", SimVehicle("x", np.zeros(3)))})
    with pytest.raises(TelloProtocolError):
        parse_state(b"ok")
