"""Benchmark: the dry runs through the real drivers, each scored two ways (issue 7's real-time cost).

Runs ``groundstation <args>`` in this process (e.g. ``--sitl --driver px4 --headless``) and, whenever the
run's ``summary.json`` is built, scores the same recorder again with the old pairing of estimates without a
tick (:attr:`groundstation.app.recorder.Recorder.estimate_pairing` ``"received"``: under the newest truth tick
when the estimate arrived) and with the estimate's publication time (``"published"``), beside the
default (``"time"``: the truth in force when its ranges were measured, docs/metrics.md). It prints one JSON
line: ``est_p95_m`` per pairing, ``as_p95_m`` (the same for all three: |e_s| pairs truths only) and
``settled_ticks``.

``--range-times`` (an experiment, not the shipped service): the service tells its estimator each range's
measurement time on the service's clock (the range's ``t`` plus the clock offset its plausibility gate learnt),
``estimator.update(..., range_t_s=...)``, the change docs/architecture.md (Time alignment) leaves to the
service's owner; it patches :meth:`Service.step`'s source in this process and refuses to run when that source
no longer has the three lines it patches.

Run::

    .venv/bin/python -m groundstation.app.bench_dry_runs -- --sitl --driver px4 --headless --no-plots
    .venv/bin/python -m groundstation.app.bench_dry_runs --range-times -- --sitl --driver tello --mocap --headless
"""

from __future__ import annotations

import argparse
import inspect
import json
import re
import sys
import textwrap
from typing import Any


def _patch_range_times() -> None:
    """Make :meth:`Service.step` pass each range's measurement time to the estimator (this process only)."""
    import groundstation.service.service as svcmod

    src = textwrap.dedent(inspect.getsource(svcmod.Service.step))
    for pat, add in ((r"( *)rng = np\.full\(len\(active\), np\.nan\)\n", "rt = np.full(len(active), now)"),
                     (r"( *)rng\[i\] = msg\[\"range_m\"\]\n", "rt[i] = msg['t'] + (tr.clock_offset_s or 0.0)")):
        m = re.search(pat, src)
        if m is None:
            raise SystemExit(f"--range-times: Service.step no longer has the line {pat!r}; update this benchmark")
        src = src[:m.end()] + m.group(1) + add + "\n" + src[m.end():]
    call = "team.estimator.update(pos_at_range, rng, now, sigma)"
    if src.count(call) != 1:
        raise SystemExit(f"--range-times: Service.step no longer calls {call!r} once; update this benchmark")
    src = src.replace(call, "team.estimator.update(pos_at_range, rng, now, sigma, range_t_s=rt)")
    ns = dict(vars(svcmod))
    exec(compile(src, svcmod.__file__, "exec"), ns)  # the service's own source with one call changed
    svcmod.Service.step = ns["step"]  # type: ignore[method-assign]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_dry_runs", description=__doc__.split("\n\n")[0])
    ap.add_argument("--range-times", action="store_true",
                    help="experiment: the service tells the estimator each range's measurement time")
    ap.add_argument("args", nargs=argparse.REMAINDER, help="after --: the groundstation arguments")
    opts = ap.parse_args(argv)
    gs_args = opts.args[1:] if opts.args[:1] == ["--"] else opts.args
    if not gs_args:
        ap.error("give the groundstation arguments after --, e.g. -- --sitl --driver px4 --headless")
    import groundstation.app.run as run

    if opts.range_times:
        _patch_range_times()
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
                      settled_ticks=summary.get("settled_ticks"), range_times=opts.range_times)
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
