"""Every JSON example of a message in docs/protocol.md is valid under the schema it illustrates.

A ``json`` block under a payload heading (``### `odom` — ...``; ``### `control` and
`control_ack` — ...``) must decode as one of the kinds that heading names, so an example cannot
drift from the schema the code enforces (issue 12: docs that are run, not trusted).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from groundstation.wire.protocol import SCHEMAS, ProtocolError, decode

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
HEADING = re.compile(r"^###\s+(.*)$")
KIND = re.compile(r"`([a-z_]+)`")


def _examples() -> list[tuple[tuple[str, ...], int, str]]:
    out: list[tuple[tuple[str, ...], int, str]] = []
    kinds: tuple[str, ...] = ()
    lines = DOC.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("## "):
            kinds = ()
        m = HEADING.match(line)
        if m:
            kinds = tuple(k for k in KIND.findall(m.group(1).split("—")[0]) if k in SCHEMAS)
        if line.strip() == "```json" and kinds:
            j = lines.index("```", i + 1)
            out.append((kinds, i + 1, "\n".join(lines[i + 1:j])))
            i = j
        i += 1
    return out


EXAMPLES = _examples()


def test_the_doc_has_examples_for_most_kinds() -> None:
    shown = {k for kinds, _, _ in EXAMPLES for k in kinds}
    assert len(EXAMPLES) >= 15 and {"odom", "range", "cmd", "estimate", "event", "control"} <= shown


@pytest.mark.parametrize(("kinds", "line", "text"), EXAMPLES, ids=[f"line{n}" for _, n, _ in EXAMPLES])
def test_each_example_decodes_as_its_kind(kinds: tuple[str, ...], line: int, text: str) -> None:
    errors = []
    for kind in kinds:
        try:
            decode(kind, text.encode("utf-8"))
            return
        except ProtocolError as exc:
            errors.append(f"{kind}: {exc}")
    pytest.fail(f"docs/protocol.md:{line}: the example is not a valid {' or '.join(kinds)}: {'; '.join(errors)}")
