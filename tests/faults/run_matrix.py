"""Repeat every fault of tests/faults N times and print the table of docs/safety.md ("Fault injection: measured").

    .venv/bin/python tests/faults/run_matrix.py --runs 10          # from the repository's root
    .venv/bin/python tests/faults/run_matrix.py --runs 3 --only kill9,bus
    .venv/bin/python tests/faults/run_matrix.py --runs 3 --only px4,px4-mavsdk   # the real PX4 SITL
    .venv/bin/python tests/faults/run_matrix.py --runs 3 --only px4-sigstop,px4-mavsdk-sigstop

Each run uses its own seed (0 .. N-1: the proxy's faults and the SITL world) and its own ports; everything is
on 127.0.0.1. Columns: the worst time over all runs and vehicles from the fault to a hold and to the start of
the landing (the world's or host's clock), the commands lost in all runs, the commands that were flown or
applied that must never be (stale ones after a hold, replays, older than one already applied), and the runs
that failed a check (their notes are printed below the table).
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from faults import harness as h
from faults import links, px4
from faults.proxy import Faults

Scenario = Callable[[Path, int], h.Result]

SCENARIOS: dict[str, Scenario] = {
    "kill9": lambda tmp, seed: h.service_signal(tmp, signal.SIGKILL, seed),
    "sigstop": lambda tmp, seed: h.service_signal(tmp, signal.SIGSTOP, seed, stop_s=1.2),
    "kill9-mavsdk": lambda tmp, seed: h.service_signal(tmp, signal.SIGKILL, seed, kind="mavsdk"),
    "sigstop-mavsdk": lambda tmp, seed: h.service_signal(tmp, signal.SIGSTOP, seed, stop_s=1.2, kind="mavsdk"),
    "restart": lambda tmp, seed: h.service_restart(tmp, seed),
    "resume": lambda tmp, seed: h.service_restart_resume(tmp, seed),
    "driver": lambda tmp, seed: h.driver_kill(tmp, seed),
    "bus": lambda tmp, seed: h.bus_lossy(tmp, seed),
    "router": lambda tmp, seed: h.router_restart(tmp, seed),
    "tello": lambda tmp, seed: links.tello_link(seed),
    "tello-late": lambda tmp, seed: links.tello_link(seed, faults=links.LATE_RC, directions=("up",)),
    "mavlink": lambda tmp, seed: links.mavlink_link(seed),
    "tello-stall": lambda tmp, seed: links.tello_link(seed, faults=Faults(), cycles=3, stall_s=0.5),
    "mavlink-stall": lambda tmp, seed: links.mavlink_link(seed, faults=Faults(), cycles=3, stall_s=0.5),
    "px4": lambda tmp, seed: px4.px4_kill9(tmp, seed),
    "px4-mavsdk": lambda tmp, seed: px4.px4_kill9(tmp, seed, driver="mavsdk"),
    "px4-sigstop": lambda tmp, seed: px4.px4_kill9(tmp, seed, fault="sigstop"),
    "px4-mavsdk-sigstop": lambda tmp, seed: px4.px4_kill9(tmp, seed, driver="mavsdk", fault="sigstop"),
}
DEFAULT = [n for n in SCENARIOS if not n.startswith("px4")]
"""The real PX4 SITL takes about a core and half a minute per run: only with ``--only px4`` or ``px4-mavsdk``."""


def _fmt(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f} s"


def _span(xs: list[float | None], unit: str = " s") -> str:
    have = [x for x in xs if x is not None]
    missing = len(xs) - len(have)
    text = f"{min(have):.2f} to {max(have):.2f}{unit}" if have else "never"
    return text + (f" ({missing} run(s): never)" if missing and have else "")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=5, help="runs per fault (default 5)")
    p.add_argument("--only", default="", help=f"comma-separated subset of: {', '.join(SCENARIOS)}")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.only.split(",") if n.strip()] or DEFAULT
    bad = [n for n in names if n not in SCENARIOS]
    if bad:
        p.error(f"unknown fault {bad[0]!r}")
    rows: list[tuple[str, int, float | None, float | None, int, int, int, str]] = []
    notes: list[str] = []
    t0 = time.monotonic()
    for name in names:
        results: list[h.Result] = []
        for seed in range(args.runs):
            with tempfile.TemporaryDirectory(prefix=f"fault-{name}-") as tmp:
                try:
                    r = SCENARIOS[name](Path(tmp), seed)
                except px4.UnavailableError as exc:
                    print(f"{name}: skipped: {exc}", file=sys.stderr)
                    break
                except Exception as exc:  # noqa: BLE001 - a run that cannot even be set up counts as failed
                    r = h.Result(name, ok=False, notes=[f"{type(exc).__name__}: {exc}"[:300]])
            results.append(r)
            print(f"{name} run {seed}: {'ok' if r.ok else 'FAILED'} hold {_fmt(r.hold_s)} land {_fmt(r.land_s)} "
                  f"lost {r.lost} bad {r.bad} {r.extra}", file=sys.stderr, flush=True)
            notes += [f"{name} run {seed}: {n}" for n in r.notes]
        if not results:
            continue
        holds = [r.hold_s for r in results if r.hold_s is not None]
        lands = [r.land_s for r in results if r.land_s is not None]
        extra = ""
        if name == "driver":
            gaps = [r.extra.get("alpha_worst_zero_command_s", 0.0) for r in results]
            extra = f"the other team's longest zero command {max(gaps):.2f} s"
        elif name == "bus":
            longest = max(r.extra.get("longest_hold_under_loss_s", 0.0) for r in results)
            refused = sum(r.extra.get("replays_refused", 0) for r in results)
            sent = sum(r.extra.get("replays_sent", 0) for r in results)
            latched = sum(1 for r in results if r.extra.get("events_under_loss", {}).get("failsafe_service_lost"))
            extra = (f"longest hold under loss {longest:.2f} s; replays refused {refused} of {sent}; runs where "
                     f"the loss alone latched a vehicle (held, landed) {latched}")
        if name.endswith("-mavsdk") and not name.startswith("px4"):
            sp = [r.extra.get("setpoints_after_fault", {}) for r in results]
            extra = (f"set-points reaching the vehicle after the fault: zero {sum(x.get('zero', 0) for x in sp)}, "
                     f"stale {sum(x.get('stale', 0) for x in sp)}, after the landing began "
                     f"{sum(x.get('after_landing', 0) for x in sp)}")
        if name in ("px4-mavsdk", "px4-mavsdk-sigstop"):
            stops = [r.extra.get("stream_stopped_s") for r in results]
            spd = [r.extra.get("speed_1s_after_mps") for r in results]
            extra = (f"MAVSDK's stream stopped {_span(stops)} after the fault; PX4's speed 1 s after it "
                     f"{_span(spd, ' m/s')}")
        if name.endswith("-stall"):
            n_stale = sum(r.extra.get("replayed_after_return", 0) for r in results)
            lasted = max(r.extra.get("replay_lasted_s", 0.0) for r in results)
            extra = f"stale set-points applied after the link returned {n_stale}, within {lasted * 1000:.0f} ms"
        rows.append((results[0].fault, len(results), max(holds) if holds else None, max(lands) if lands else None,
                     sum(r.lost for r in results), sum(r.bad for r in results),
                     sum(1 for r in results if not r.ok), extra))
    print(f"\n{args.runs} run(s) per fault, {time.monotonic() - t0:.0f} s\n")
    print("| fault injected | runs | worst time to hold | worst time to land | commands lost | "
          "flown stale, replayed or out of order | runs failed | notes |")
    print("|---|---:|---:|---:|---:|---:|---:|---|")
    for fault, n, hold, land, lost, badn, failed, extra in rows:
        print(f"| {fault} | {n} | {_fmt(hold)} | {_fmt(land)} | {lost} | {badn} | {failed} | {extra} |")
    if notes:
        print("\nfailed checks:")
        for n in notes:
            print(f"- {n}")
    return 1 if any(r[6] for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
