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


def test_service_back_is_not_flown_until_an_operator_resumes() -> None:
    g = CommandGate(land_after_s=3.0)
    g.arm(0.0)
    g.service_lost(0.5)
    g.service_back()
    g.receive(cmd(1.0))
    d = g.decide(1.1)
    assert d.action is Action.HOLD and "waiting for an operator" in d.reason
    assert g.lost is not None
    assert g.resume(1.15)
    g.receive(cmd(1.2))
    assert g.decide(1.3).action is Action.VELOCITY


def test_a_long_command_gap_counts_as_a_lost_service() -> None:
    g = CommandGate(land_after_s=3.0, lost_after_s=1.0)
    g.arm(0.0)
    g.receive(cmd(0.0, ttl_s=0.25))
    g.receive(cmd(1.0, ttl_s=0.25))  # 0.75 s after the last expiry: a late tick, still flown
    assert g.decide(1.1).action is Action.VELOCITY
    g.receive(cmd(2.5, ttl_s=0.25))  # 1.25 s after: a stalled, restarted or impostor service
    d = g.decide(2.6)
    assert d.action is Action.HOLD and "no command for 1.2 s" in d.reason
    assert g.decide(4.26).action is Action.LAND  # land_after_s after the last fresh command expired


def test_resume_after_landing_changes_nothing() -> None:
    g = CommandGate(land_after_s=3.0)
    g.arm(0.0)
    g.service_lost(0.5)
    assert g.decide(3.6).action is Action.LAND
    assert not g.resume(3.65)
    assert g.decide(3.7).action is Action.LAND
    g.arm(10.0)  # a new take-off clears both
    assert g.lost is None and not g.landed


def test_bad_lost_after() -> None:
    with pytest.raises(ValueError, match="lost_after_s"):
        CommandGate(land_after_s=3.0, lost_after_s=0.0)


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


def test_operator_hold_hovers_without_landing_until_resume() -> None:
    g = CommandGate(land_after_s=3.0)
    g.arm(0.0)
    g.receive(cmd(0.0, ttl_s=1.0))
    g.operator_hold()
    for t in (0.1, 2.0, 10.0, 60.0):
        g.receive(cmd(t, ttl_s=1.0))  # the service goes on commanding: not flown
        d = g.decide(t + 0.05)
        assert d.action is Action.HOLD and d.reason == "operator hold"
        assert d.command is not None and d.command.expires_s == pytest.approx(t + 0.55)  # for the link's watchdog
    assert g.resume(61.0) and not g.on_operator_hold
    g.receive(cmd(61.1, ttl_s=1.0))
    assert g.decide(61.2).action is Action.VELOCITY
