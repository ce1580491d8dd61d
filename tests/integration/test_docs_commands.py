"""Every shell command shown in README.md, docs/*.md and docs/*/*.md is run (issue 12: docs that are run, not trusted).

The ``sh`` / ``bash`` blocks are extracted; each ``groundstation ...`` line is run in a scratch
folder (``docs`` and ``.venv`` linked in, so the documented relative paths work), made short
where a flag allows:

- dry runs (``--sitl``): ``--steps 20``, and ``--speed max --headless`` (real-time ones:
  ``--speed 4 --headless``);
- flights (``fly``): ``--duration 3 --headless``;
- ``--out`` and ``--summary-json`` into the scratch folder.

Everything stays on loopback: the documented configs listen on ``tcp/127.0.0.1`` (a dry run or
flight whose port is taken picks a free one) and scouting is off. Each command must exit 0; a
dry run or flight must write its ``summary.json``. The commands not run are in :data:`SKIPS`,
each with its reason. The ``summary.json`` excerpt of docs/metrics.md is checked against what the
code writes (``docs/regen_outputs.py --check``).
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "docs").glob("*/*.md"))]
BLOCK = re.compile(r"```(?:sh|bash|shell)\n(.*?)```", re.S)

SKIPS: dict[str, str] = {
    "python3 -m venv": "the Quick start's first command: tests/integration/test_fresh_clone.py runs it, fresh clone",
    "make test": "the test suite itself",
    ".venv/bin/python -m pytest": "a part of the test suite, which runs it",
    ".venv/bin/python docs/examples/plain_agent.py": "needs a running service: tests/integration/test_plain_agent.py "
                                                    "and test_virtual_target.py run it against one",
    "groundstation service": "runs until Ctrl-C: tests/integration/test_events.py runs it with an outside agent",
    "groundstation sim": "needs a running service: tests/integration/test_events.py runs it against one",
    "groundstation bench": "minutes long (tests/integration/test_bench_smoke.py runs `bench --quick`)",
    "GS_CONTRACT_FACTORIES=": "the unregistered emulator contract factories, minutes long (docs/drivers/*.md give "
                              "their figures)",
    "groundstation control": "needs driver hosts on a bus: tests/integration/test_command_auth.py runs it against them",
    "groundstation keygen": "writes a key file: tests/integration/test_command_auth.py runs it",
}
"""Command prefix -> why that command is not run here."""


@dataclass(frozen=True)
class DocCommand:
    source: str
    line: str

    @property
    def argv(self) -> list[str]:
        return shlex.split(self.line if "\n" in self.line else self.line.split(" #", 1)[0])


def _commands() -> list[DocCommand]:
    seen: set[str] = set()
    out: list[DocCommand] = []
    for path in DOCS:
        for block in BLOCK.findall(path.read_text(encoding="utf-8")):
            pending = ""
            for raw in block.splitlines():
                line = (pending + "\n" + raw) if pending else raw.strip()
                if not line or line.startswith("#"):
                    continue
                try:
                    key = " ".join(shlex.split(line.split(" #", 1)[0] if not pending else line))
                except ValueError:  # an open quote: the command goes on over the next lines
                    pending = line
                    continue
                pending = ""
                if key in seen:
                    continue  # the same command in two places: run once
                seen.add(key)
                out.append(DocCommand(str(path.relative_to(ROOT)), line))
    return out


COMMANDS = _commands()


def _skip_reason(cmd: DocCommand) -> str | None:
    joined = " ".join(cmd.argv)
    for prefix, why in SKIPS.items():
        if joined.startswith(prefix):
            return why
    return None


def _set(argv: list[str], flag: str, value: str | None) -> list[str]:
    """``argv`` with ``flag`` set to ``value`` (replaced if present, appended if not; None: a bare flag)."""
    if flag in argv:
        i = argv.index(flag)
        if value is not None:
            argv[i + 1] = value
        return argv
    return [*argv, flag] if value is None else [*argv, flag, value]


def shortened(argv: list[str], scratch: Path, n: int) -> list[str]:
    """The documented command as this test runs it: short, headless, writing into ``scratch``."""
    argv = list(argv)
    out = scratch / f"run{n}"
    if "--sitl" in argv:
        realtime = "--mode" in argv and argv[argv.index("--mode") + 1] == "realtime"
        cfg = argv[argv.index("--config") + 1] if "--config" in argv else ""
        realtime = realtime or "realtime" in cfg
        argv = _set(argv, "--steps", "20")
        argv = _set(argv, "--speed", "4" if realtime else "max")
        argv = _set(_set(argv, "--headless", None), "--out", str(out))
    elif len(argv) > 1 and argv[1] == "fly":
        argv = _set(_set(argv, "--duration", "3"), "--headless", None)
        argv = _set(argv, "--out", str(out))
    if "--summary-json" in argv:
        argv = _set(argv, "--summary-json", str(scratch / f"summary{n}.json"))
    return argv


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("docs")
    (d / "docs").symlink_to(ROOT / "docs")
    return d


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"  # `groundstation` of this venv
    return env


def test_the_docs_show_commands_and_every_skip_is_used() -> None:
    assert len(COMMANDS) >= 15, [c.line for c in COMMANDS]
    used = {p for p in SKIPS if any(" ".join(c.argv).startswith(p) for c in COMMANDS)}
    assert used == set(SKIPS), f"skips that match no documented command: {set(SKIPS) - used}"


@pytest.mark.slow
def test_every_documented_command_runs(scratch: Path) -> None:
    """Each command in document order (``config > my.toml`` comes before the commands that read it)."""
    failures: list[str] = []
    ran = 0
    for n, cmd in enumerate(COMMANDS):
        if _skip_reason(cmd) is not None:
            continue
        argv = cmd.argv
        redirect = None
        if ">" in argv:
            i = argv.index(">")
            argv, redirect = argv[:i], scratch / argv[i + 1]
        if argv[0] != "groundstation":
            failures.append(f"{cmd.source}: {cmd.line!r}: not a groundstation command and not in SKIPS")
            continue
        argv = shortened(argv, scratch, n)
        p = subprocess.run(argv, cwd=scratch, env=_env(), capture_output=True, text=True, timeout=120)
        ran += 1
        if redirect is not None:
            redirect.write_text(p.stdout)
        if p.returncode != 0:
            failures.append(f"{cmd.source}: {cmd.line!r} (run as {' '.join(argv)!r}) exited {p.returncode}:\n"
                            f"{p.stderr[-2000:]}")
            continue
        if "--out" in argv and not (Path(argv[argv.index("--out") + 1]) / "summary.json").is_file():
            failures.append(f"{cmd.source}: {cmd.line!r}: no summary.json in its run folder")
        if "--summary-json" in argv and not Path(argv[argv.index("--summary-json") + 1]).is_file():
            failures.append(f"{cmd.source}: {cmd.line!r}: no --summary-json file")
    assert ran >= 10
    assert not failures, "\n\n".join(failures)


@pytest.mark.slow
def test_the_summary_excerpt_is_what_the_code_writes() -> None:
    p = subprocess.run([sys.executable, str(ROOT / "docs" / "regen_outputs.py"), "--check"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stderr
