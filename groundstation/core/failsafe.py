"""Command expiry and the hold-then-land failsafe, shared by every driver. Pure, time as argument.

A command is valid from the instant the driver *received* it (its own clock, so
no clock sync across machines is needed) for ``ttl_s`` seconds. Then:

- fresh ``velocity`` command and the service present  -> fly it;
- no fresh command (expired, never received, or the service's liveliness token
  gone)                                                  -> hold (zero velocity);
- no fresh command for ``land_after_s`` (counted from when the last one expired,
  or from when the gate was armed if none ever came), or a ``land`` command,
  or :meth:`CommandGate.request_land`                    -> land, and stay landed.

**The service lost, then back: no motion without an operator.** The service counts as *lost*
when its liveliness token disappears, or when a command arrives more than ``lost_after_s``
after the last fresh one expired (a stalled, restarted or impostor service). From then on the
gate holds (and lands after ``land_after_s``) whatever commands arrive, until
:meth:`CommandGate.resume`, an operator's decision, clears the latch. A short gap (a late tick,
under ``lost_after_s``) is not a loss: the next fresh command is flown.

**Operator hold.** :meth:`CommandGate.operator_hold` makes the vehicle hover whatever the service
commands, and without landing: each decision carries a zero-velocity hold with a short deadline
(``OPERATOR_HOLD_TTL_S``) for the link's watchdog, renewed at every decision. :meth:`resume` ends it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

OPERATOR_HOLD_TTL_S = 0.5
"""The deadline of each zero-velocity hold an operator hold hands the link [s] (the host decides at
its loop's rate, far more often)."""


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

    def __init__(self, land_after_s: float, lost_after_s: float = 1.0) -> None:
        if land_after_s <= 0:
            raise ValueError(f"land_after_s must be > 0, got {land_after_s}")
        if lost_after_s <= 0:
            raise ValueError(f"lost_after_s must be > 0, got {lost_after_s}")
        self.land_after_s = land_after_s
        self.lost_after_s = lost_after_s
        self._lost_reason: str | None = None
        self._operator_hold = False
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
        self._lost_reason = None
        self._operator_hold = False
        self._cmd = None

    def receive(self, cmd: Command) -> None:
        """A valid command arrived (``cmd.received_s`` is the driver's clock)."""
        if cmd.mode == "land":
            self._landed_reason = "land command"
        if (self._lost_reason is None and self._armed_s is not None and self._cmd is not None
                and self._fresh_until_s is not None and cmd.received_s - self._fresh_until_s > self.lost_after_s):
            self._lost_reason = (f"no command for {cmd.received_s - self._fresh_until_s:.1f} s "
                                 f"(over {self.lost_after_s:g} s)")
        self._cmd = cmd
        if self._lost_reason is not None:
            return  # commands of a lost service are not fresh: they neither fly nor put off the landing
        self._fresh_until_s = max(self._fresh_until_s or cmd.expires_s, cmd.expires_s)

    def service_lost(self, now_s: float, reason: str = "the service's liveliness token is gone") -> None:
        """The service is gone: the current command is void, and the gate flies nothing more until
        :meth:`resume`."""
        self._service_present = False
        if self._lost_reason is None:
            self._lost_reason = reason
        if self._cmd is not None and self._cmd.expires_s > now_s:
            self._cmd = None
            self._fresh_until_s = now_s

    def service_back(self) -> None:
        """The service's token is back. Commands are still not flown until :meth:`resume`."""
        self._service_present = True

    def operator_hold(self) -> None:
        """An operator's hold: hover, fly no command, do not land, until :meth:`resume`."""
        self._operator_hold = True

    @property
    def on_operator_hold(self) -> bool:
        return self._operator_hold

    @property
    def lost(self) -> str | None:
        """Why the service counts as lost (commands are not flown), or None."""
        return self._lost_reason

    def resume(self, now_s: float) -> bool:
        """An operator's decision at ``now_s``: fly fresh commands again after a loss of the service
        (the land timer restarts from now). Returns False (and changes nothing) when the gate has
        landed: a landed vehicle takes off again only through a new take-off (:meth:`arm`)."""
        if self._landed_reason is not None:
            return False
        self._lost_reason = None
        self._operator_hold = False
        self._cmd = None
        self._fresh_until_s = now_s
        return True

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
        if self._operator_hold:
            self._fresh_until_s = now_s  # the land timer does not run while an operator holds
            stay = Command("hold", 0.0, 0.0, 0.0, None, OPERATOR_HOLD_TTL_S, now_s)
            return Decision(Action.HOLD, stay, "operator hold")
        cmd = self._cmd
        if cmd is not None and now_s < cmd.expires_s and self._service_present and self._lost_reason is None:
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
        if self._lost_reason is not None:
            return Decision(Action.HOLD, reason=f"the service was lost ({self._lost_reason}): waiting for an operator")
        return Decision(Action.HOLD, reason="command expired" if cmd is not None else "no command yet")
