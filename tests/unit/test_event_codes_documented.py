"""docs/protocol.md's event table lists every code of ``EVENT_CODES``, and no code that is not one
(so the two cannot drift apart); the ``control`` actions are documented too."""

from __future__ import annotations

import re
from pathlib import Path

from groundstation.wire.protocol import CONTROL_ACTIONS, EVENT_CODES

PROTOCOL_MD = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"


def _section(title_start: str) -> str:
    text = PROTOCOL_MD.read_text()
    start = text.index(title_start)
    end = text.find("\n### ", start + 1)
    return text[start:end if end > 0 else len(text)]


def documented_event_codes() -> set[str]:
    """The codes in the first column of the tables of the ``event`` section."""
    codes: set[str] = set()
    for line in _section("### `event`").splitlines():
        if not line.startswith("| `"):
            continue
        first = line.split("|")[1]
        codes.update(re.findall(r"`([a-z_]+)`", first))
    return codes - {"code", "level", "source", "text", "tick", "agent", "target"}  # the field table's rows


def test_every_event_code_is_in_the_protocol_docs_event_table() -> None:
    documented = documented_event_codes()
    missing = sorted(set(EVENT_CODES) - documented)
    assert not missing, f"EVENT_CODES not in docs/protocol.md's event table: {missing}"
    unknown = sorted(documented - set(EVENT_CODES))
    assert not unknown, f"docs/protocol.md's event table lists codes that are not in EVENT_CODES: {unknown}"


def test_every_control_action_is_documented() -> None:
    section = _section("### `control` and `control_ack`")
    for action in CONTROL_ACTIONS:
        assert f'`"{action}"`' in section, action
        assert re.search(rf"^- `{action}`|^\| `{action}`|`{action}`[,:]", section, re.M), action
