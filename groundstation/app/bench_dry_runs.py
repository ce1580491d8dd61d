"""Benchmark: the dry runs through the real drivers, each scored two ways (issue 7's real-time cost).

Runs ``groundstation <args>`` in this process (e.g. ``--sitl --driver px4 --headless``) and, whenever the
run's ``summary.json`` is built, scores the same recorder again with the old pairing of estimates without a
tick (:attr:`groundstation.app.recorder.Recorder.estimate_pairing` ``"received"``: under the newest truth tick
when the estimate arrived) and with the estimate's publication time (``"published"``), beside the
default (``"time"``: the truth in force when its ranges were measured, docs/metrics.md). It prints one JSON
line: ``est_p95_m`` per pairing, ``as_p95_m`` (the same for all three: |e_s| pairs truths only) and
``settled_ticks``.

``--no-lag-compensation``: an all-Tello ``--driver tello`` dry run flies the config's controller (eq. 10 by default)
instead of :func:`groundstation.app.emulated.tello_lag_compensation`'s predictive DASC (the comparison of
docs/benchmarks.md's dry-run table).

``--offline-cm``: no dry run; the offline loop (lockstep-equal, :mod:`groundstation.app.offline`; paper scenario,
300 ticks, seed 0) with the world's ranges as they are and rounded to whole centimetres (the MAVLink
DISTANCE_SENSOR's resolution), settled p95 |e_hat| and |e_s| of each.

Run::

    .venv/bin/python -m groundstation.app.bench_dry_runs -- --sitl --driver px4 --headless --no-plots
    .venv/bin/python -m groundstation.app.bench_dry_runs --no-lag-compensation -- --sitl --driver tello --headless
    .venv/bin/python -m groundstation.app.bench_dry_runs --offline-cm
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def offline_cm(steps: int = 300) -> dict[str, dict[str, float]]:
    """Settled p95 |e_hat| / |e_s| [m] of the offline paper scenario with exact and with whole-cm ranges."""
    import dataclasses

    import numpy as np

    import groundstation.sitl.world as world_mod
    from groundstation.app.offline import simulate
    from groundstation.config import paper_scenario
    from groundstation.core.metrics import settled_mask

    cfg = paper_scenario()
    out: dict[str, dict[str, float]] = {}
    sense = world_mod.SimWorld.sense

    def sense_cm(self: Any, agent_id: str) -> list[Any]:
        return [dataclasses.replace(r, range_m=round(r.range_m * 100.0) / 100.0) if r.range_m is not None else r
                for r in sense(self, agent_id)]

    for name in ("exact", "whole_cm"):
        if name == "whole_cm":
            world_mod.SimWorld.sense = sense_cm  # type: ignore[method-assign]
        try:
            tr = simulate(cfg, steps)["target"]
        finally:
            world_mod.SimWorld.sense = sense  # type: ignore[method-assign]
        m = settled_mask(np.arange(steps), tr.jumps)
        out[name] = {"est_p95_m": float(np.nanpercentile(tr.est_err_m[m], 95)),
                     "as_p95_m": float(np.nanpercentile(tr.as_err_m[m], 95))}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_dry_runs", description=__doc__.split("\n\n")[0])
    ap.add_argument("--no-lag-compensation", action="store_true",
                    help="--driver tello: fly the config's controller, not the Tello lag compensation")
    ap.add_argument("--offline-cm", action="store_true",
                    help="no dry run: the offline scenario with exact and whole-centimetre ranges")
    ap.add_argument("args", nargs=argparse.REMAINDER, help="after --: the groundstation arguments")
    opts = ap.parse_args(argv)
    gs_args = opts.args[1:] if opts.args[:1] == ["--"] else opts.args
    if opts.offline_cm:
        print(json.dumps(offline_cm()))
        return 0
    if not gs_args:
        ap.error("give the groundstation arguments after --, e.g. -- --sitl --driver px4 --headless")
    import groundstation.app.run as run

    if opts.no_lag_compensation:
        import functools

        import groundstation.app.emulated as emulated

        emulated.prepare = functools.partial(emulated.prepare, lag_compensation=False)  # type: ignore[assignment]
    build = run.build_summary
    result: dict[str, Any] = {}

    def scored(cfg: Any, recorder: Any, *a: Any, **kw: Any) -> dict[str, Any]:
        summary = build(cfg, recorder, *a, **kw)
        est = {"time": summary["estimation_error_m"].get("settled_p95")}
        prev = recorder.estimate_pairing
        try:
            for pairing in ("received", "published"):
                recorder.estimate_pairing = pairing
                est[pairing] = build(cfg, recorder, *a, **kw)["estimation_error_m"].get("settled_p95")
        finally:
            recorder.estimate_pairing = prev
        result.update(est_p95_m=est, as_p95_m=summary["as_error_m"].get("settled_p95"),
                      settled_ticks=summary.get("settled_ticks"),
                      controller=summary.get("controller"), position_source=summary.get("position_source"))
        return summary

    run.build_summary = scored  # type: ignore[assignment]
    from groundstation.app.cli import main as gs_main

    try:
        rc = gs_main(gs_args)
    finally:
        run.build_summary = build  # type: ignore[assignment]
    print(json.dumps(result))
    return rc


if __name__ == "__main__":
    sys.exit(main())
