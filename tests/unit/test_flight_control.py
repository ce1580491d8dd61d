"""``FlightControl`` (groundstation/app/fly.py): which ``takeoff`` / ``start`` requests each phase of a
flight takes, and what it answers, without Zenoh (a recording stand-in for the host's bus)."""

from __future__ import annotations

from typing import Any

from groundstation.app.fly import TAKING_OFF, WAIT_START, WAIT_TAKEOFF, FlightControl
from groundstation.wire.protocol import Keys, validate


class FakeBus:
    def __init__(self) -> None:
        self.keys = Keys("gs")
        self.published: list[tuple[str, str, dict[str, Any]]] = []

    def publish(self, kind: str, key: str, msg: dict[str, Any]) -> None:
        validate(kind, msg)  # what a real bus would send
        self.published.append((kind, key, msg))


class FakeHost:
    def __init__(self) -> None:
        self.agent_ids = ["a1", "a2"]
        self.bus = FakeBus()


def acks(host: FakeHost) -> list[tuple[str, str, bool, str]]:
    return [(m["id"], m["action"], m["ok"], m["detail"]) for k, _, m in host.bus.published if k == "control_ack"]


def req(ctl: FlightControl, action: str, seq: int, **more: Any) -> None:
    ctl.on_control("control", {"sid": "op"}, {"v": 1, "t": 0.0, "seq": seq, "id": f"r{seq}", "action": action,
                                              **more})


def test_takeoff_and_start_only_in_their_phases_answered_with_the_outcome() -> None:
    host = FakeHost()
    ctl = FlightControl(host, operator=True, say=print)  # type: ignore[arg-type]
    ctl.set_phase("pre-flight")
    req(ctl, "takeoff", 1)
    assert acks(host)[-1][2:] == (False, "takeoff: not ready: pre-flight is not over")
    ctl.set_phase(WAIT_TAKEOFF)
    req(ctl, "start", 2)
    assert not acks(host)[-1][2] and "take off first" in acks(host)[-1][3]
    req(ctl, "takeoff", 3)
    assert ctl.takeoff.is_set() and len(acks(host)) == 2  # accepted: answered once done
    req(ctl, "takeoff", 4)
    assert acks(host)[-1][:3] == ("r4", "takeoff", False) and "already under way" in acks(host)[-1][3]
    ctl.set_phase(TAKING_OFF)
    ctl.finish("takeoff", True, ["a1", "a2"], "takeoff: a1, a2 flying")
    assert acks(host)[-1] == ("r3", "takeoff", True, "takeoff: a1, a2 flying")
    ctl.set_phase(WAIT_START)
    req(ctl, "start", 4)  # a replay of seq 4: ignored, not answered
    n = len(acks(host))
    req(ctl, "hold", 5)  # a host's: not answered here
    req(ctl, "start", 6, agents=["z9"])  # another flight's vehicles
    assert len(acks(host)) == n and not ctl.start.is_set()
    assert ctl.request("start") == "starting the encirclement"  # the key s
    req(ctl, "start", 7)
    assert acks(host)[-1][:3] == ("r7", "start", False)
    ctl.close("end of the flight")
    req(ctl, "takeoff", 8)
    assert acks(host)[-1][2] is False


def test_a_flight_that_is_not_operator_driven_says_so() -> None:
    host = FakeHost()
    ctl = FlightControl(host, operator=False, say=print)  # type: ignore[arg-type]
    ctl.set_phase("encircle")
    req(ctl, "takeoff", 1)
    assert acks(host) == [("r1", "takeoff", False, "takeoff: the flight is not operator-driven "
                                                   "(groundstation fly --operator); phase: encircle")]
    assert not ctl.takeoff.is_set()
    ctl.close("end of the flight")  # nothing pending: nothing more answered
    assert len(acks(host)) == 1
