"""``groundstation tello setup``: put one Tello EDU into station mode and (SDK 3.0) set its state/video ports.

A swarm needs every drone on one Wi-Fi router with its own address (in its own access-point mode every
Tello is 192.168.10.1). This command talks to **exactly one drone, at the address given** (``--ip``,
required: there is no default and no discovery; it sends to nothing else and takes replies from nothing
else), over the SDK's UDP text protocol:

1. ``command`` -> ``ok`` (SDK mode), ``sdk?`` -> the SDK version;
2. with ``--state-port``/``--video-port``: ``port <state> <video>`` -> ``ok`` (SDK 3.0 firmware only; an older
   drone is refused before anything is sent), so that several drones' video streams can reach one laptop on
   different ports;
3. with ``--ssid``: ``ap <ssid> <password>`` -> ``OK,drone will reboot in 3s``; the drone reboots onto the
   router. ``--wait-ip`` (the address the router will give it, e.g. a DHCP reservation) then waits until
   ``command`` is answered there.

Each step prints what was sent and what came back; a reply other than the expected one stops the command
with exit code 1 and says which step. Exit code 2: bad arguments (no ``--ip``, an address that is not one
drone's). The password is never printed.

The wiring into ``groundstation``'s CLI is :func:`add_parser` (adds ``tello setup``) and :func:`main`.
"""

from __future__ import annotations

import argparse
import ipaddress
import socket
import sys
import time
from dataclasses import dataclass
from typing import TextIO

from groundstation.wire.tello import TelloProtocolError, parse_reply

SDK_PORT = 8889
"""A Tello's SDK command port [UDP]."""
AP_REPLY_PREFIX = "ok,drone will reboot"
"""How a Tello EDU answers ``ap <ssid> <password>`` (lower case; the firmware: ``OK,drone will reboot in 3s``)."""
MIN_PORT, MAX_PORT = 1025, 65535
"""``port`` takes ports in this range (the SDK 3.0 guide)."""


class SetupError(RuntimeError):
    """A step failed: the message names the step and what the drone said."""


def check_address(text: str, what: str = "--ip") -> str:
    """``text`` as one unicast IPv4 address, or ValueError saying why not (no names, no broadcast/multicast)."""
    try:
        ip = ipaddress.IPv4Address(text.strip())
    except ValueError:
        raise ValueError(f"{what}: {text!r} is not an IPv4 address (give the drone's address, like 192.168.10.1; "
                         f"names are not looked up)") from None
    if ip.is_unspecified or ip.is_multicast or ip == ipaddress.IPv4Address("255.255.255.255") or ip.is_reserved:
        raise ValueError(f"{what}: {text!r} is not one drone's address (unspecified, broadcast, multicast or "
                         f"reserved)")
    return str(ip)


def _port(text: str) -> int:
    try:
        p = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not MIN_PORT <= p <= MAX_PORT:
        raise argparse.ArgumentTypeError(f"{p} is outside {MIN_PORT}..{MAX_PORT} (what 'port' accepts)")
    return p


@dataclass
class Drone:
    """A command socket talking to one drone at ``(ip, port)``; replies from any other source are dropped."""

    ip: str
    port: int = SDK_PORT
    local_port: int = 0
    out: TextIO = sys.stdout

    def __post_init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # a drone on loopback (the emulator) is answered from loopback only; a real one on any interface
        self.sock.bind(("127.0.0.1" if ipaddress.IPv4Address(self.ip).is_loopback else "", self.local_port))
        self.ignored = 0
        """Datagrams from another address than the drone's (dropped)."""

    def close(self) -> None:
        self.sock.close()

    def ask(self, command: str, timeout_s: float, shown: str | None = None) -> str | None:
        """Send ``command``; the drone's first reply within ``timeout_s`` [s], or None."""
        self._drain()
        print(f"  > {shown or command}", file=self.out, flush=True)
        self.sock.sendto(command.encode("ascii"), (self.ip, self.port))
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                print("  < (no reply)", file=self.out, flush=True)
                return None
            self.sock.settimeout(left)
            try:
                data, src = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            if src != (self.ip, self.port):
                self.ignored += 1
                continue
            try:
                text = data.decode("ascii").strip()
            except UnicodeDecodeError:
                self.ignored += 1
                continue
            print(f"  < {text}", file=self.out, flush=True)
            return text

    def _drain(self) -> None:
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recvfrom(2048)
        except (BlockingIOError, OSError):
            pass
        finally:
            self.sock.setblocking(True)

    def expect_ok(self, command: str, timeout_s: float, step: str) -> None:
        reply = self.ask(command, timeout_s)
        if reply is None:
            raise SetupError(f"{step}: {self.ip} did not answer {command!r} within {timeout_s:g} s")
        try:
            r = parse_reply(reply)
        except TelloProtocolError as exc:
            raise SetupError(f"{step}: {exc}") from None
        if r.kind != "ok":
            raise SetupError(f"{step}: {self.ip} answered {command!r} with {reply!r}")


def setup(ip: str, *, ssid: str = "", password: str = "", state_port: int | None = None,
          video_port: int | None = None, wait_ip: str = "", port: int = SDK_PORT, local_port: int = 0,
          timeout_s: float = 5.0, wait_s: float = 60.0, out: TextIO = sys.stdout) -> None:
    """The steps of the module docstring against the drone at ``ip``. Raises SetupError naming the failed step."""
    ip = check_address(ip)
    if wait_ip:
        wait_ip = check_address(wait_ip, "--wait-ip")
    if (state_port is None) != (video_port is None):
        raise SetupError("port: give both --state-port and --video-port")
    if password and not ssid:
        raise SetupError("ap: --password without --ssid")
    if ssid and (" " in ssid or " " in password):
        raise SetupError("ap: the SDK's 'ap <ssid> <password>' cannot carry a space in either")
    drone = Drone(ip, port, local_port, out)
    try:
        print(f"Tello at {ip}:{port}", file=out, flush=True)
        drone.expect_ok("command", timeout_s, "command (SDK mode)")
        sdk = drone.ask("sdk?", timeout_s)
        version = int(sdk) if sdk is not None and sdk.strip().isdigit() else None
        print(f"  SDK {sdk if version is not None else '(unknown: ' + repr(sdk) + ')'}", file=out, flush=True)
        if state_port is not None:
            if version is None or version < 30:
                raise SetupError(f"port: needs SDK 3.0 firmware; {ip} reports SDK {sdk!r} (update the drone's "
                                 f"firmware, or leave the ports at 8890/11111)")
            drone.expect_ok(f"port {state_port} {video_port}", timeout_s, "port")
            print(f"  state now to port {state_port}, video to port {video_port}", file=out, flush=True)
        if ssid:
            reply = drone.ask(f"ap {ssid} {password}", timeout_s, shown=f"ap {ssid} {'*' * len(password)}")
            if reply is None:
                raise SetupError(f"ap: {ip} did not answer within {timeout_s:g} s")
            if not (reply.lower().startswith(AP_REPLY_PREFIX) or reply.lower() == "ok"):
                raise SetupError(f"ap: {ip} answered {reply!r} (a plain Tello has no station mode: it needs a "
                                 f"Tello EDU with current firmware)")
            print(f"  the drone reboots onto {ssid!r}", file=out, flush=True)
            if wait_ip:
                _wait_for(wait_ip, port, local_port, wait_s, out)
    finally:
        drone.close()


def _wait_for(ip: str, port: int, local_port: int, wait_s: float, out: TextIO) -> None:
    """Send ``command`` to ``ip`` every 2 s until it answers ``ok``, at most ``wait_s`` [s]."""
    print(f"waiting up to {wait_s:g} s for the drone at {ip} (its address on the router)", file=out, flush=True)
    deadline = time.monotonic() + wait_s
    drone = Drone(ip, port, local_port, out)
    try:
        while time.monotonic() < deadline:
            reply = drone.ask("command", min(2.0, max(0.1, deadline - time.monotonic())))
            if reply is not None and reply.lower() == "ok":
                print(f"  {ip} answers: station mode works", file=out, flush=True)
                return
        raise SetupError(f"ap: nothing answered at {ip} within {wait_s:g} s (is the router's SSID/password "
                         f"right, 2.4 GHz, and {ip} the address it gives the drone?)")
    finally:
        drone.close()


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:  # type: ignore[type-arg]
    """Add ``tello`` (with its ``setup`` subcommand) to a CLI's subparsers; returns the ``tello`` parser."""
    t = subparsers.add_parser("tello", help="Tello tools: 'tello setup' puts a Tello EDU into station mode",
                              description="Tello tools.")
    tsub = t.add_subparsers(dest="tello_command", metavar="TELLO_COMMAND")
    s = tsub.add_parser(
        "setup", help="station mode (ap) and SDK 3.0 ports (port) for one drone at --ip",
        description="Put one Tello EDU, at the address given, into station mode (join a Wi-Fi router: --ssid, "
                    "--password) and, on SDK 3.0, set where it sends state and video (--state-port, "
                    "--video-port). Sends only to --ip.",
        epilog="example (a drone in its own AP mode, the laptop joined to its Wi-Fi): groundstation tello setup "
               "--ip 192.168.10.1 --ssid lab-router --password secret --wait-ip 192.168.1.21")
    s.add_argument("--ip", required=True, help="the drone's address (required; no default, no discovery)")
    s.add_argument("--ssid", default="", help="the router's SSID (2.4 GHz; no spaces)")
    s.add_argument("--password", default="", help="the router's password (no spaces; never printed)")
    s.add_argument("--state-port", type=_port, default=None, help="SDK 3.0: the port it sends state to")
    s.add_argument("--video-port", type=_port, default=None, help="SDK 3.0: the port it sends video to")
    s.add_argument("--wait-ip", default="", help="after ap: wait until the drone answers at this address")
    s.add_argument("--port", type=int, default=SDK_PORT, help="the drone's SDK port (8889)")
    s.add_argument("--local-port", type=int, default=0, help="this host's command port (0: any free one)")
    s.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for each reply (5)")
    s.add_argument("--wait-s", type=float, default=60.0, help="seconds --wait-ip waits (60)")
    return t


def main(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    """Run ``tello setup``; 0 when every step was confirmed, 1 when one failed, 2 for bad arguments."""
    if getattr(args, "tello_command", None) != "setup":
        print("groundstation tello: give a subcommand: setup (groundstation tello setup --help)", file=sys.stderr)
        return 2
    try:
        check_address(args.ip)
        if args.wait_ip:
            check_address(args.wait_ip, "--wait-ip")
    except ValueError as exc:
        print(f"groundstation tello setup: {exc}", file=sys.stderr)
        return 2
    if not args.ssid and args.state_port is None and args.video_port is None:
        print("groundstation tello setup: nothing to do: give --ssid (station mode) and/or --state-port and "
              "--video-port (SDK 3.0)", file=sys.stderr)
        return 2
    try:
        setup(args.ip, ssid=args.ssid, password=args.password, state_port=args.state_port,
              video_port=args.video_port, wait_ip=args.wait_ip, port=args.port, local_port=args.local_port,
              timeout_s=args.timeout, wait_s=args.wait_s, out=out)
    except SetupError as exc:
        print(f"groundstation tello setup: {exc}", file=sys.stderr)
        return 1
    print("done", file=out)
    return 0


def _standalone(argv: list[str] | None = None) -> int:
    """``python -m groundstation.app.tello_setup setup --ip ...`` (until the CLI wires ``tello`` in)."""
    p = argparse.ArgumentParser(prog="groundstation")
    add_parser(p.add_subparsers(dest="command"))
    return main(p.parse_args(["tello", *(argv if argv is not None else sys.argv[1:])]))


if __name__ == "__main__":
    raise SystemExit(_standalone())
