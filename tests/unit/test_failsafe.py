"""CommandGate: command expiry, hold, land (pure, time as argument)."""

from __future__ import annotations

import pytest

from groundstation.core.failsafe import Action, Command, CommandGate


def cmd(received_s: float, ttl_s: float = 0.25, mode: str = "velocity", vx: float = 1.0) -> Command:
    return Command(mode=mode, vx_mps=vx, vy_mps=0.0, vz_mps=0.0, yaw_rad=None, ttl_s=ttl_s, received_s=received_s)


def test_fresh_command_is_flown_until_its_ttl_then_hold() -> None:
    g = CommandGate(land_after_s=3.0)
    g.arm(0.0)
    g.receive(cmd(1.0))
    assert g.decide(1.0).action is Action.VELOCITY
    assert g.decide(1.249).action is Action.VELOCITY
    d = g.decide(1.25)
    assert d.action is Action.HOLD and "expired" in d.reason


def test_no_command_for_land_after_s_lands_and_stays_landed() -> None:
    g = CommandGate(land_after_s=3.0)
    g.arm(0.0)
    g.receive(cmd(1.0))
    assert g.decide(1.25 + 2.99).action is Action.HOLD
    assert g.decide(1.25 + 3.0).action is Action.LAND
    g.receive(cmd(5.0))  # a later command does not take off again
    assert g.decide(5.0).action is Action.LAND


def test_never_commanded_vehicle_lands_after_land_after_s_from_arming() -> None:
    g = CommandGate(land_after_s=2.0)
    g.arm(10.0)
    assert g.decide(11.0).action is Action.HOLD
    assert g.decide(12.0).action is Action.LAND


def test_land_and_hold_commands() -> None:
    g = CommandGate(land_after_s=3.0)
    g.arm(0.0)
    g.receive(cmd(0.0, mode="hold"))
    assert g.decide(0.1).action is Action.HOLD
    g.receive(cmd(0.2, mode="land"))
    assert g.decide(0.2).action is Action.LAND


def test_service_loss_voids_the_current_command_at_once() -> None:
    g = CommandGate(land_after_s=3.0)
    g.arm(0.0)
    g.receive(cmd(1.0, ttl_s=1.0))
    g.service_lost(1.1)
    assert g.decide(1.1).action is Action.HOLD
    assert g.decide(4.0).action is Action.HOLD
    assert g.decide(4.11).action is Action.LAND  # 3 s after the loss


def test_service_back_with_new_commands_flies_again() -> None:
    g = CommandGate(land_after_s=3.0)
    g.arm(0.0)
    g.service_lost(0.5)
    g.service_back()
    g.receive(cmd(1.0))
    assert g.decide(1.1).action is Action.VELOCITY


def test_old_command_arriving_late_does_not_shorten_freshness() -> None:
    g = CommandGate(land_after_s=3.0)
    g.arm(0.0)
    g.receive(cmd(1.0, ttl_s=1.0))
    g.receive(cmd(1.1, ttl_s=0.1))
    # the newest command is what is flown, and it expires on its own ttl
    assert g.decide(1.15).action is Action.VELOCITY
    assert g.decide(1.21).action is Action.HOLD


def test_bad_land_after() -> None:
    with pytest.raises(ValueError, match="land_after_s"):
        CommandGate(land_after_s=0.0)
