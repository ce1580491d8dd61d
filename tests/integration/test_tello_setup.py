"""``groundstation tello setup`` (groundstation/app/tello_setup.py) against emulated Tellos on 127.0.0.x only."""

from __future__ import annotations

import argparse
import io
import socket
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from groundstation.app import tello_setup
from groundstation.sitl.tello_emulator import TelloEmulator, TelloEmulatorOptions, free_udp_port
from groundstation.sitl.world import SimVehicle

IP = "127.0.0.5"


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="groundstation")
    tello_setup.add_parser(p.add_subparsers(dest="command"))
    return p.parse_args(["tello", "setup", *argv])


@pytest.fixture
def emu() -> Iterator[TelloEmulator]:
    e = TelloEmulator({"d": (IP, SimVehicle("d", np.array([0.0, 0.0, 0.0])))},
                      TelloEmulatorOptions(command_port=free_udp_port(IP), state_port=free_udp_port(), reboot_s=0.5))
    e.start()
    try:
        yield e
    finally:
        e.close()


def run(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    return tello_setup.main(parse(*argv), out=out), out.getvalue()


def test_station_mode_and_ports_on_sdk_30_each_reply_confirmed(emu: TelloEmulator) -> None:
    d = emu.drones["d"]
    d.sdk = "30"
    state_port, video_port = free_udp_port(), free_udp_port()
    code, out = run("--ip", IP, "--port", str(emu.options.command_port), "--ssid", "lab-router", "--password",
                    "s3cret", "--state-port", str(state_port), "--video-port", str(video_port), "--wait-ip", IP,
                    "--wait-s", "10", "--timeout", "2")
    assert code == 0, out
    assert "< OK,drone will reboot in 3s" in out and "station mode works" in out
    assert "s3cret" not in out and "> ap lab-router ******" in out
    assert d.received[:4] == ["command", "sdk?", f"port {state_port} {video_port}", "ap lab-router s3cret"]
    assert d.station == ("lab-router", "s3cret") and (d.state_port, d.video_port) == (state_port, video_port)
    # after the reboot: state goes to the new port
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as st, socket.socket(socket.AF_INET,
                                                                                socket.SOCK_DGRAM) as cmd:
        st.bind(("127.0.0.1", state_port))
        st.settimeout(2.0)
        cmd.bind(("127.0.0.1", 0))
        cmd.sendto(b"command", (IP, emu.options.command_port))
        data, src = st.recvfrom(2048)
        assert src[0] == IP and b"bat:" in data
        assert d.video_destination() == ("127.0.0.1", video_port)  # streamon would send there


def test_ports_on_sdk_20_are_refused_before_anything_is_set(emu: TelloEmulator,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    code, _ = run("--ip", IP, "--port", str(emu.options.command_port), "--ssid", "lab", "--password", "pw",
                    "--state-port", "9001", "--video-port", "9002", "--timeout", "2")
    assert code == 1
    assert "port: needs SDK 3.0 firmware; 127.0.0.5 reports SDK '20'" in capsys.readouterr().err
    d = emu.drones["d"]
    assert d.received == ["command", "sdk?"] and d.station is None
    # the emulator itself answers port as an SDK 2.0 firmware does
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.settimeout(2.0)
        s.sendto(b"port 9001 9002", (IP, emu.options.command_port))
        assert s.recvfrom(2048)[0] == b"unknown command: port 9001 9002"


def test_an_address_is_required_and_must_be_one_drones() -> None:
    with pytest.raises(SystemExit) as exc:
        parse("--ssid", "x")
    assert exc.value.code == 2
    for bad in ("0.0.0.0", "255.255.255.255", "224.0.0.1", "tello.local", "192.168.10"):
        code, _ = run("--ip", bad, "--ssid", "x", "--password", "y")
        assert code == 2, bad
    code, _ = run("--ip", IP)  # nothing to do
    assert code == 2


def test_replies_from_any_other_address_are_not_taken(emu: TelloEmulator) -> None:
    emu.drones["d"].set_faults(silent=True)
    local = free_udp_port()
    stop = threading.Event()

    def impostor() -> None:  # 127.0.0.1 keeps answering "ok" to the setup's socket
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            while not stop.wait(0.05):
                s.sendto(b"ok", ("127.0.0.1", local))

    th = threading.Thread(target=impostor, daemon=True)
    th.start()
    try:
        t0 = time.monotonic()
        code, out = run("--ip", IP, "--port", str(emu.options.command_port), "--local-port", str(local),
                        "--ssid", "lab", "--password", "pw", "--timeout", "1")
        assert code == 1 and time.monotonic() - t0 >= 1.0
        assert "< ok" not in out and "(no reply)" in out
    finally:
        stop.set()
        th.join()
