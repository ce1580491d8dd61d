"""Admission of outside agents (``groundstation/core/admission.py``) on a fake clock [s]."""

from __future__ import annotations

from groundstation.core.admission import AdmissionPolicy, Seen, decide, to_forget

CONFIGURED = frozenset({"a1", "a2"})


def test_configured_agents_only_by_default() -> None:
    p = AdmissionPolicy(CONFIGURED)
    assert decide(p, "a1", True, {}).admit
    d = decide(p, "ghost", True, {})
    assert not d.admit and d.reason == "unknown_agent"


def test_an_allow_list_and_accept_any() -> None:
    p = AdmissionPolicy(CONFIGURED, allowed=frozenset({"ext1"}))
    assert decide(p, "ext1", False, {}).admit and not decide(p, "ext2", False, {}).admit
    assert decide(AdmissionPolicy(CONFIGURED, accept_any=True), "ext2", False, {}).admit


def test_the_cap_refuses_status_only_ids_but_makes_room_for_one_that_flies() -> None:
    p = AdmissionPolicy(CONFIGURED, accept_any=True, max_unknown=3)
    tracked = {"s1": Seen(False, False, 5.0), "s2": Seen(False, True, 1.0), "f1": Seen(True, False, 0.0)}
    d = decide(p, "s9", False, tracked)
    assert not d.admit and d.reason == "too_many_agents"
    d = decide(p, "f2", True, tracked)  # odometry: the token-less status-only agent goes first
    assert d.admit and d.evict == "s1"
    d = decide(p, "f2", True, {"s2": Seen(False, True, 1.0), "f1": Seen(True, False, 0.0),
                               "f3": Seen(True, True, 0.0)})
    assert d.admit and d.evict == "s2"
    full_of_fliers = {f"f{i}": Seen(True, True, 0.0, in_team=True) for i in range(3)}
    assert decide(p, "f9", True, full_of_fliers).reason == "too_many_agents"
    assert decide(p, "a1", True, full_of_fliers).admit  # configured agents never count
    # agents that flew and left (no team, no token) give their place too, the longest gone first
    came_and_went = {"f0": Seen(True, False, 5.0), "f1": Seen(True, False, 2.0), "f2": Seen(True, True, 0.0)}
    assert decide(p, "f9", True, came_and_went).evict == "f1"
    assert decide(p, "s9", False, came_and_went).reason == "too_many_agents"  # not for a status-only one


def test_idle_outside_agents_are_forgotten_after_the_silence() -> None:
    tracked = {"s1": Seen(False, False, 0.0), "s2": Seen(False, True, 0.0), "f1": Seen(True, False, 0.0),
               "s3": Seen(False, False, 9.0)}
    assert to_forget(tracked, 10.0, 2.0) == ["s1"]  # s2 holds a token, f1 flew, s3 spoke 1 s ago
    assert to_forget(tracked, 10.0, 2.0, keep={"s1"}) == []
