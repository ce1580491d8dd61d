"""``service.on_agent_lost = "hold"`` over loopback Zenoh, in real time, with a bus key file.

a1, a2 (SITL) and an outside agent x1 encircle ``target``. When x1's session closes (its token
goes), the service holds a1 and a2 (hold commands, event ``failsafe_agent_lost``) instead of
re-spacing them, and keeps holding them past ``failsafe.land_after_s`` without a landing; a signed
``groundstation control resume`` (``send_control``) releases them (the service's ack), and they
fly again, re-spaced for two.
"""

from __future__ import annotations

import dataclasses
import io
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from groundstation.app.control import send_control
from groundstation.app.run import peer_settings
from groundstation.bus import Bus
from groundstation.wire.auth import new_key, write_key_file
from groundstation.wire.protocol import Keys
from integration.stack_helpers import Stack, wait_until
from integration.test_presence import X1, ExternalAgent, realtime_config, running, target_of


class Commands:
    """The modes of the commands a1 and a2 get, in order (an unsigned observer session)."""

    def __init__(self, cfg: Any, opened: list[Bus]) -> None:
        self.bus = Bus(peer_settings(cfg.zenoh), Keys(cfg.zenoh.prefix), name="observer")
        opened.append(self.bus)
        self.bus.open()
        self.lock = threading.Lock()
        self.modes: dict[str, list[str]] = {"a1": [], "a2": []}
        for a in self.modes:
            self.bus.subscribe(self.bus.keys.cmd(a), self._on)

    def _on(self, kind: str, ids: dict[str, str], msg: dict[str, Any]) -> None:
        with self.lock:
            self.modes[ids["agent"]].append(msg["mode"])

    def since(self, n: dict[str, int]) -> dict[str, list[str]]:
        with self.lock:
            return {a: m[n[a]:] for a, m in self.modes.items()}

    def mark(self) -> dict[str, int]:
        with self.lock:
            return {a: len(m) for a, m in self.modes.items()}


def test_the_team_holds_when_an_agent_is_lost_until_an_operator_resumes(
        make_stack: Callable[..., Stack], buses: list[Bus], tmp_path: Path) -> None:
    key_file = tmp_path / "bus.key"
    write_key_file(key_file, new_key())
    cfg = realtime_config(accept=True, on_agent_lost="hold")
    cfg = cfg.replace(zenoh=dataclasses.replace(cfg.zenoh, bus_key_file=str(key_file)),
                      failsafe=dataclasses.replace(cfg.failsafe, land_after_s=1.0))
    st = running(make_stack, cfg)
    svc = st.service
    cmds = Commands(cfg, buses)
    x1 = ExternalAgent(cfg, target_of(st), buses)
    x1.start()
    assert wait_until(lambda: X1 in svc.teams["target"].members and x1.n_cmds() >= 5, 10.0)

    at = cmds.mark()
    assert wait_until(lambda: all(len(m) >= 5 for m in cmds.since(at).values()), 10.0)
    assert all(m[-1] == "velocity" for m in cmds.since(at).values()), cmds.since(at)

    x1.leave()
    assert wait_until(lambda: svc.teams["target"].lost_hold == {X1}, 10.0), svc.events[-5:]
    assert any("x1' lost: the rest of the team" in e for e in svc.events), svc.events[-5:]
    assert wait_until(lambda: all(m[-3:] == ["hold"] * 3 for m in cmds.since(at).values() if len(m) >= 3), 5.0)
    held = cmds.mark()
    assert wait_until(lambda: all(len(m) >= 15 for m in cmds.since(held).values()), 10.0)  # 1.5 s > land_after_s
    assert all(set(m) == {"hold"} for m in cmds.since(held).values()), cmds.since(held)
    assert not st.host.gate("a1").landed and not st.host.gate("a2").landed  # held, not landed

    code, acks = send_control(cfg, "resume", timeout_s=5.0, out=io.StringIO())
    by_source = {a["source"]: a for a in acks}
    assert code == 0 and by_source["service"]["ok"] and sorted(by_source["service"]["agents"]) == ["a1", "a2"], acks
    assert svc.teams["target"].lost_hold == set()
    freed = cmds.mark()
    assert wait_until(lambda: all(m[-5:] == ["velocity"] * 5 for m in cmds.since(freed).values()
                                  if len(m) >= 5) and all(len(m) >= 5 for m in cmds.since(freed).values()), 10.0)
    assert any("an operator resumed the team" in e for e in svc.events), svc.events[-5:]
