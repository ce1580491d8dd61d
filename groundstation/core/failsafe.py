"""Command expiry and the hold-then-land failsafe, shared by every driver. Pure, time as argument.

A command is valid from the instant the driver *received* it (its own clock, so
no clock sync across machines is needed) for ``ttl_s`` seconds. Then:

- fresh ``velocity`` command and the service present  -> fly it;
- no fresh command (expired, never received, or the service's liveliness token
  gone)                                                  -> hold (zero velocity);
- no fresh command for ``land_after_s`` (counted from when the last one expired,
  or from when the gate was armed if none ever came), or a ``land`` command,
  or :meth:`CommandGate.request_land`                    -> land, and stay landed.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Action(enum.StrEnum):
    VELOCITY = "velocity"
    HOLD = "hold"
    LAND = "land"


@dataclass(frozen=True)
class Command:
    """A velocity command as received [m/s, world frame; yaw rad]."""

    mode: str
    vx_mps: float
    vy_mps: float
    vz_mps: float
    yaw_rad: float | None
    ttl_s: float
    received_s: float
    tick: int | None = None

    @property
    def expires_s(self) -> float:
        return self.received_s + self.ttl_s


@dataclass(frozen=True)
class Decision:
    action: Action
    command: Command | None = None
    reason: str = ""


class CommandGate:
    """Decides, at each instant, what the vehicle should do."""

    def __init__(self, land_after_s: float) -> None:
        if land_after_s <= 0:
            raise ValueError(f"land_after_s must be > 0, got {land_after_s}")
        self.land_after_s = land_after_s
        self._cmd: Command | None = None
        self._armed_s: float | None = None
        self._fresh_until_s: float | None = None
        self._service_present = True
        self._landed_reason: str | None = None

    def arm(self, now_s: float) -> None:
        """Start the failsafe clock (call at take-off)."""
        self._armed_s = now_s
        self._fresh_until_s = now_s
        self._landed_reason = None

    def receive(self, cmd: Command) -> None:
        """A valid command arrived (``cmd.received_s`` is the driver's clock)."""
        if cmd.mode == "land":
            self._landed_reason = "land command"
        self._cmd = cmd
        self._fresh_until_s = max(self._fresh_until_s or cmd.expires_s, cmd.expires_s)

    def service_lost(self, now_s: float) -> None:
        """The service's liveliness token disappeared: the current command is void."""
        self._service_present = False
        if self._cmd is not None and self._cmd.expires_s > now_s:
            self._cmd = None
            self._fresh_until_s = now_s

    def service_back(self) -> None:
        self._service_present = True

    def request_land(self, reason: str) -> None:
        self._landed_reason = reason

    @property
    def command(self) -> Command | None:
        """The last command received (fresh or not)."""
        return self._cmd

    @property
    def landed(self) -> bool:
        return self._landed_reason is not None

    def decide(self, now_s: float) -> Decision:
        if self._landed_reason is not None:
            return Decision(Action.LAND, reason=self._landed_reason)
        cmd = self._cmd
        if cmd is not None and now_s < cmd.expires_s and self._service_present:
            if cmd.mode == "velocity":
                return Decision(Action.VELOCITY, cmd)
            if cmd.mode == "hold":
                return Decision(Action.HOLD, cmd, "hold command")
        since = self._fresh_until_s if self._fresh_until_s is not None else self._armed_s
        if since is not None and now_s - since >= self.land_after_s:
            self._landed_reason = f"no fresh command for {now_s - since:.1f} s"
            return Decision(Action.LAND, reason=self._landed_reason)
        if not self._service_present:
            return Decision(Action.HOLD, reason="service gone")
        return Decision(Action.HOLD, reason="command expired" if cmd is not None else "no command yet")
