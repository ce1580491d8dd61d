"""README's Quick start works on a fresh clone, in the order written and in the reverse order.

Each test clones this repository's committed HEAD (so only committed files count: a file left
uncommitted, or a set-up step done by hand, fails here) into ``tmp_path`` and runs the commands
of README.md's "Quick start" code blocks, parsed from README so that this test follows README:
the dry run (``groundstation --sitl``, 30 s of real time, no TTY so the live view goes headless)
and the tests (``make test``, which installs the dev and hardware extras and runs ruff and the
packaging and layering tests in the clone; the outer suite runs the rest). The inner
``make test`` would run this file again: ``GS_IN_FRESH_CLONE=1`` skips it there. pip's cache is
used as usual, so a warm machine installs without downloading.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GUARD = "GS_IN_FRESH_CLONE"
INNER = pytest.mark.skipif(os.environ.get(GUARD) == "1", reason=f"{GUARD}=1: already inside a fresh-clone run")


def quick_start_commands(readme: str) -> list[str]:
    """The shell commands of the Quick start section's code blocks, in the order written."""
    m = re.search(r"^## Quick start\n(.*?)(?=^## |\Z)", readme, re.S | re.M)
    assert m, "README.md has no '## Quick start' section"
    blocks = re.findall(r"^```(?:sh|bash|shell|console)?\n(.*?)^```", m.group(1), re.S | re.M)
    return [line.strip() for b in blocks for line in b.splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


def split_commands() -> tuple[str, str]:
    """(the dry-run command, the tests command) of README's Quick start."""
    cmds = quick_start_commands((ROOT / "README.md").read_text())
    assert len(cmds) == 2, f"the Quick start should be exactly two commands, found {cmds}"
    dry = [c for c in cmds if "groundstation --sitl" in c]
    assert len(dry) == 1, cmds
    return dry[0], next(c for c in cmds if c != dry[0])


def test_quick_start_is_two_commands_and_ci_runs_the_tests_one() -> None:
    dry, tests = split_commands()
    assert quick_start_commands((ROOT / "README.md").read_text()).index(dry) == 0, "README: dry run first"
    ci = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert tests in ci, f"{tests!r} is not a line of .ci/run"


def _env(tmp: Path) -> dict[str, str]:
    """This environment as a person's shell would have it: not inside our venv, make or pytest."""
    outer_bin = (Path(sys.prefix) / "bin").resolve()
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PYTEST_", "MAKE", "MFLAGS", "VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME"))}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep)
                                  if p and Path(p).resolve() != outer_bin)
    tmp.mkdir(parents=True, exist_ok=True)
    env["TMPDIR"] = str(tmp)  # the inner runs' temporary files (pytest's too) stay under tmp_path
    env[GUARD] = "1"
    # The inner `make test` runs as written (the install, ruff over the whole clone, then pytest), but
    # pytest selects the packaging checks (what the install put in the venv: extras, entry point, the
    # opencv stand-in) and the layering check (import-linter, a dev extra, on the installed tree): the
    # outer suite, itself on a clean checkout in CI, runs everything else, and the point here is that
    # the two commands set up a clean clone. (The whole non-slow suite twice more took 2 x 210 s, over
    # half of CI's time; the unit and protocol levels 2 x 80 s.)
    env["PYTEST_ADDOPTS"] = "-m 'not slow' -k 'test_packaging or test_layering'"
    return env


def _clone(dest: Path) -> str:
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        pytest.skip(f"{ROOT} is not a git checkout")
    sha = head.stdout.strip()
    subprocess.run(["git", "clone", "--quiet", "--no-checkout", str(ROOT), str(dest)], check=True, timeout=120)
    subprocess.run(["git", "-C", str(dest), "checkout", "--quiet", "--detach", sha], check=True, timeout=120)
    return sha


def _run(cmd: str, cwd: Path, env: dict[str, str], log: Path) -> tuple[float, str]:
    """Run one README command as written (sh, no TTY, no stdin); returns (seconds, output)."""
    t0 = time.monotonic()
    with log.open("w") as f:
        p = subprocess.run(["sh", "-c", cmd], cwd=cwd, env=env, stdin=subprocess.DEVNULL, stdout=f,
                           stderr=subprocess.STDOUT, timeout=420)
    took = time.monotonic() - t0
    out = log.read_text(errors="replace")
    assert p.returncode == 0, f"`{cmd}` exited {p.returncode} after {took:.0f} s in {cwd}:\n{out[-6000:]}"
    return took, out


def _check_dry_run(clone: Path, out: str) -> None:
    assert "run summary" in out, out[-3000:]
    m = re.search(r"^run folder: (\S+)", out, re.M)
    assert m, out[-3000:]
    summary = json.loads((clone / m.group(1) / "summary.json").read_text())
    assert summary["steps"] == 300, summary
    assert (clone / m.group(1) / "errors.png").is_file()


def _check_tests(clone: Path, out: str) -> None:
    tail = out.strip().splitlines()[-1]
    assert re.search(r"\d+ passed", tail) and "failed" not in tail and "error" not in tail, out[-6000:]
    assert (clone / ".venv" / ".installed-dev-hardware").is_file()


ORDERS = ("as-written", "reversed")


def _quick_start(order: str, base: Path, say: Callable[[str, str], None]) -> None:
    """README's two commands on a fresh clone under ``base``, in ``order``; raises on the first failure."""
    dry, tests = split_commands()
    steps = [("dry run", dry, _check_dry_run), ("tests", tests, _check_tests)]
    if order == "reversed":
        steps.reverse()
    clone = base / "clone"
    t0 = time.monotonic()
    _clone(clone)
    env = _env(base / "tmp")
    say(order, f"cloned in {time.monotonic() - t0:.1f} s")
    for i, (what, cmd, check) in enumerate(steps):
        took, out = _run(cmd, clone, env, base / f"{i}-{what.replace(' ', '-')}.log")
        check(clone, out)
        say(order, f"{what}: {took:.0f} s")
    say(order, f"total {time.monotonic() - t0:.0f} s")
    shutil.rmtree(clone, ignore_errors=True)  # ~0.7 GB of venv; kept when the test fails


@INNER
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_readme_quick_start_on_a_fresh_clone_in_both_orders(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Both orders at once, each in its own clone and venv (two threads: the commands mostly wait on pip and
    on the dry run's 30 s of real time, so together they take about as long as one; each dry run's service
    takes a free loopback port when the other holds 7447)."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short=10", "HEAD"], capture_output=True,
                         text=True).stdout.strip()
    if not sha:
        pytest.skip(f"{ROOT} is not a git checkout")
    lock = threading.Lock()

    def say(order: str, msg: str) -> None:
        with lock, capsys.disabled():
            print(f"\n[fresh clone {sha}, {order}] {msg}", end="", flush=True)

    with ThreadPoolExecutor(max_workers=len(ORDERS)) as pool:
        futures = {order: pool.submit(_quick_start, order, tmp_path / order, say) for order in ORDERS}
        failures = []
        for order, fut in futures.items():
            try:
                fut.result()
            except BaseException as exc:  # noqa: BLE001 - report both orders' failures, not the first only
                failures.append(f"{order}: {exc}")
    with capsys.disabled():
        print(flush=True)
    assert not failures, "\n\n".join(failures)
