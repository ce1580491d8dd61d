#!/usr/bin/env python3
"""Regenerate the "real output" excerpts of the docs from the code, instead of pasting them.

    .venv/bin/python docs/regen_outputs.py          # rewrite the excerpts in place
    .venv/bin/python docs/regen_outputs.py --check  # exit 1 if an excerpt drifted from what the code prints

Excerpts (each the first ```json block after its marker sentence):

- ``docs/metrics.md``: the ``summary.json`` of ``groundstation --sitl --speed max --headless --out /tmp/docrun``.
- ``docs/protocol.md`` and ``docs/safety.md``: the "Real log lines" blocks (the first plain ````` block after
  the marker), made by ``docs/log_lines.py`` from the real decoder and service.

Fields that change from run to run (``wall_s``, ``realtime_factor``, ``bus``) are written as this run
measured them, and ignored by ``--check``.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
METRICS = ROOT / "docs" / "metrics.md"
MARKER = "The real file of `groundstation --sitl --speed max --headless --out /tmp/docrun`"
RUN_DIR = Path("/tmp/docrun")
VARIABLE = ("wall_s", "realtime_factor", "bus")
LOG_MARKER = "Real log lines (made by the code: `docs/log_lines.py`"
SAFETY_LOG_MARKER = "Real log\nlines (made by the code: `docs/log_lines.py`"


def _log_blocks() -> list[tuple[Path, str, list[str]]]:
    """(doc, marker, the lines the code makes) of each log-line excerpt."""
    sys.path.insert(0, str(ROOT / "docs"))
    import log_lines

    return [(ROOT / "docs" / "protocol.md", LOG_MARKER, log_lines.protocol_lines()),
            (ROOT / "docs" / "safety.md", SAFETY_LOG_MARKER, log_lines.safety_lines())]


def _plain_block(text: str, marker: str, path: Path) -> tuple[int, int]:
    at = text.index(marker)
    m = re.compile(r"```\n(.*?)\n```", re.S).search(text, at)
    if m is None:
        raise SystemExit(f"no ``` block after the marker in {path}")
    return m.start(1), m.end(1)


def log_excerpts(check: bool) -> int:
    """Rewrite (or, ``check``, compare) the log-line excerpts; the number that drifted."""
    drifted = 0
    for path, marker, lines in _log_blocks():
        text = path.read_text(encoding="utf-8")
        start, end = _plain_block(text, marker, path)
        want = "\n".join(lines)
        if text[start:end] == want:
            continue
        drifted += 1
        if check:
            print(f"{path.relative_to(ROOT)}: the log-line excerpt drifted from what the code logs; "
                  "run docs/regen_outputs.py", file=sys.stderr)
        else:
            path.write_text(text[:start] + want + text[end:], encoding="utf-8")
            print(f"rewrote the log-line excerpt of {path.relative_to(ROOT)}")
    return drifted


def dumps(value: Any, indent: int = 0) -> str:
    """JSON as the docs show it: objects one key a line, lists and objects of integers on one line."""
    pad = "  " * (indent + 1)
    if isinstance(value, dict) and value and not all(isinstance(v, int) and not isinstance(v, bool)
                                                     for v in value.values()):
        body = ",\n".join(f"{pad}{json.dumps(k)}: {dumps(v, indent + 1)}" for k, v in value.items())
        return "{\n" + body + "\n" + "  " * indent + "}"
    return json.dumps(value)


def summary_of_the_dry_run() -> dict[str, Any]:
    """Run the documented command and return its summary.json."""
    shutil.rmtree(RUN_DIR, ignore_errors=True)
    exe = Path(sys.executable).with_name("groundstation")
    cmd = [str(exe) if exe.exists() else sys.executable, *([] if exe.exists() else ["-m", "groundstation"]),
           "--sitl", "--speed", "max", "--headless", "--out", str(RUN_DIR)]
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=300, cwd=ROOT)
    return json.loads((RUN_DIR / "summary.json").read_text())


def _block(text: str) -> tuple[int, int]:
    """(start, end) of the JSON text of the first ```json block after MARKER."""
    at = text.index(MARKER)
    m = re.compile(r"```json\n(.*?)\n```", re.S).search(text, at)
    if m is None:
        raise SystemExit(f"no ```json block after the marker in {METRICS}")
    return m.start(1), m.end(1)


def _stable(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary.items() if k not in VARIABLE}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true", help="compare only; exit 1 on drift")
    args = p.parse_args(argv)
    logs_drifted = log_excerpts(args.check)
    text = METRICS.read_text(encoding="utf-8")
    start, end = _block(text)
    summary = summary_of_the_dry_run()
    if args.check:
        shown = json.loads(text[start:end])
        if _stable(shown) != _stable(summary):
            diff = sorted(k for k in set(shown) | set(summary) if k not in VARIABLE and shown.get(k) != summary.get(k))
            print(f"{METRICS.relative_to(ROOT)}: the summary.json excerpt drifted in {diff}; "
                  "run docs/regen_outputs.py", file=sys.stderr)
            return 1
        return 1 if logs_drifted else 0
    METRICS.write_text(text[:start] + dumps(summary) + text[end:], encoding="utf-8")
    print(f"rewrote the summary.json excerpt of {METRICS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
