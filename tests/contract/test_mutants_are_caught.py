"""The contract suite catches wrong drivers, and passes the right ones.

The suite (``test_driver_contract.py``) runs in subprocesses against every mutant of ``mutants.py``
and every shipped factory (``GS_CONTRACT_FACTORIES`` selects them; a few subprocesses run at once,
each on a share of the factories, since the suite mostly waits: Zenoh, a stalled host). From their
JUnit reports (each result carries its factory as a property) this test asserts that

- every factory, mutant or shipped, ran the whole suite;
- every mutant fails at least one contract test, and at least the tests it names (``Mutant.caught_by``);
- every shipped factory fails none;

and prints, per mutant, the tests that caught it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from contract.factories import FACTORIES_ENV, SHIPPED
from contract.mutants import MUTANTS

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
SUITE = HERE / "test_driver_contract.py"
PROCESSES = 6
TIMEOUT_S = 240.0

pytestmark = [pytest.mark.skipif(bool(os.environ.get(FACTORIES_ENV)),
                                 reason="runs the suite itself; not inside a run on chosen factories"),
              pytest.mark.slow]


@dataclass
class Results:
    """Per factory: the tests run, and those that failed or errored (with the first line of why)."""

    ran: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    failed: dict[str, dict[str, str]] = field(default_factory=lambda: defaultdict(dict))


def short_name(case: ET.Element) -> str:
    """``test_x[factory-param]`` -> ``test_x[param]`` (the factory is in the properties)."""
    name = case.get("name", "?")
    factory = factory_of(case)
    if "[" in name and factory:
        base, params = name.split("[", 1)
        rest = [p for p in params.rstrip("]").split("-") if p != factory]
        return f"{base}[{'-'.join(rest)}]" if rest else base
    return name


def factory_of(case: ET.Element) -> str | None:
    for prop in case.iter("property"):
        if prop.get("name") == "factory":
            return prop.get("value")
    return None


def parse(xml: Path, into: Results) -> None:
    for case in ET.parse(xml).getroot().iter("testcase"):
        factory = factory_of(case)
        if factory is None:
            continue
        if case.find("skipped") is not None:
            continue
        into.ran[factory] += 1
        bad = case.find("failure")
        if bad is None:
            bad = case.find("error")
        if bad is not None:
            why = (bad.get("message") or bad.text or "").strip().splitlines()
            into.failed[factory][short_name(case)] = why[0][:160] if why else ""


def run_jobs(jobs: list[tuple[str, list[str]]], tmp: Path, timeout_s: float, extra: tuple[str, ...] = ()
             ) -> tuple[Results, list[str]]:
    """Run pytest subprocesses at once, one per job ``(factories, pytest args)`` (``factories`` in
    ``GS_CONTRACT_FACTORIES``), each writing a JUnit report: their results merged, and each one's output.
    A subprocess that does not finish within ``timeout_s`` is killed and fails the calling test."""
    procs = []
    for i, (factories, args) in enumerate(jobs):
        xml = tmp / f"contract-{i}.xml"
        log = (tmp / f"contract-{i}.log").open("w")
        env = {**os.environ, FACTORIES_ENV: factories}
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *extra,
               "-o", "junit_family=xunit1", f"--junitxml={xml}", *args]
        procs.append((subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT), xml, log,
                      factories))
    results = Results()
    logs = []
    for proc, xml, log, factories in procs:
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            rc = -1
        log.close()
        out = Path(log.name).read_text()
        logs.append(out)
        assert rc in (0, 1) and xml.is_file(), f"the suite did not run for {factories} (exit {rc}):\n{out[-3000:]}"
        parse(xml, results)
    return results, logs


def run_suite(factories: list[str], tmp: Path) -> Results:
    """The contract suite against ``factories``, in ``PROCESSES`` subprocesses at once."""
    groups = [factories[i::PROCESSES] for i in range(PROCESSES) if factories[i::PROCESSES]]
    results, _logs = run_jobs([(",".join(g), [str(SUITE)]) for g in groups], tmp, TIMEOUT_S)
    return results


def test_the_suite_catches_every_mutant_and_passes_every_shipped_driver(tmp_path: Path) -> None:
    names = sorted(MUTANTS) + sorted(SHIPPED)
    res = run_suite(names, tmp_path)

    report = ["mutant -> the contract tests that caught it"]
    for name in sorted(MUTANTS):
        caught = sorted(res.failed.get(name, {}))
        report.append(f"{name} ({MUTANTS[name].what}): {len(caught)}/{res.ran.get(name, 0)}")
        report += [f"    {t}" for t in caught]
    print("\n".join(report))

    full = min(res.ran.get(n, 0) for n in SHIPPED)
    assert full > 0 and all(res.ran.get(n, 0) >= full for n in names), \
        ("every factory runs the whole suite", {n: res.ran.get(n, 0) for n in names})
    shipped_failures = {n: res.failed[n] for n in SHIPPED if res.failed.get(n)}
    assert not shipped_failures, f"shipped drivers fail the contract: {shipped_failures}"
    missed = [n for n in MUTANTS if not res.failed.get(n)]
    assert not missed, f"mutants that pass the whole contract suite: {missed}"
    for name, m in MUTANTS.items():
        caught = {t.split("[", 1)[0] for t in res.failed.get(name, {})}
        lacking = [t for t in m.caught_by if t not in caught]
        assert not lacking, f"{name}: not caught by {lacking} (caught by {sorted(caught)})"
