"""The operator's keys (groundstation/app/keys.py): bindings, the emergency stop's confirmation."""

from __future__ import annotations

import io

from groundstation.app.keys import KeyAction, KeyReader, help_line


def test_keys_run_their_action_and_emergency_stop_needs_two_presses() -> None:
    calls: list[str] = []
    said: list[str] = []
    acts = [KeyAction("h", "hold", lambda: calls.append("hold") or ["a1"]),
            KeyAction("E", "emergency stop", lambda: calls.append("estop") or ["a1", "a2"], confirm=True)]
    kr = KeyReader(acts, said.append, stream=io.StringIO())
    kr.press("h", 0.0)
    kr.press("x", 0.1)  # unbound: nothing
    kr.press("E", 1.0)
    assert calls == ["hold"] and "press E again" in said[-1]
    kr.press("E", 3.5)  # too late: arms again
    assert calls == ["hold"]
    kr.press("E", 4.0)
    assert calls == ["hold", "estop"] and said[-1] == "emergency stop: a1, a2"
    assert help_line(acts) == "h hold · E E emergency stop"


def test_a_failing_action_is_reported_and_a_pipe_starts_nothing() -> None:
    said: list[str] = []
    kr = KeyReader([KeyAction("l", "land", lambda: 1 / 0)], said.append, stream=io.StringIO())
    kr.press("l", 0.0)
    assert said == ["land: failed: division by zero"]
    assert not kr.start() and not kr.active  # not a terminal
