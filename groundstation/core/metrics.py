"""Run metrics: settled error statistics and recovery after jumps. Pure, no I/O.

Definitions (also in ``docs/metrics.md``):

- ``|e_hat|(k) = |s(k) - s_hat(k)|`` [m], with ``s_hat(k)`` the estimate computed
  from the tick-k observations; an estimate without a tick (real time through a hardware driver) is
  scored against the truth in force at its own measurement time, :func:`truth_index_at`;
- ``|e_s|(k)`` the anti-synchronization error (see :func:`groundstation.core.controller.as_error`);
- a jump at tick ``k_m`` changes ``s(k_m + 1)``; tick ``k`` is *settled* when
  ``k >= 30`` and at least ``20`` ticks (the minimum jump interval) have passed since
  the latest jump ``k_m < k``;
- ``recovery_ticks``: for each jump ``k_m``, the first ``k > k_m`` with
  ``|e_s| <= 0.4`` m and ``|e_hat| <= 0.15`` m, minus ``k_m``; None if that does not
  happen before the next jump (or the end of the run). In ``summary.json`` (:func:`target_summary`)
  the last jump's None becomes ``"too_close_to_end"`` (:data:`TOO_CLOSE_TO_END`) when fewer than
  ``20`` ticks of the run follow it: too little time to judge, which is not a failure to recover.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

SETTLE_MIN_TICK = 30
SETTLE_AFTER_JUMP_TICKS = 20
RECOVERY_AS_M = 0.4
RECOVERY_EST_M = 0.15
LOST_TARGET_M = 5.0
TOO_CLOSE_TO_END = "too_close_to_end"
"""A jump's recovery in ``summary.json`` when the run ended too soon after it to judge (not null: never)."""


def truth_index_at(t_s: float, times_s: Sequence[float]) -> int:
    """The index of the truth in force at time ``t_s``: the newest sample at or before it (0 before the first).

    times_s: the truth samples' times [s, the same clock as ``t_s``], increasing. The truth is a step
    function, not interpolated: the SITL world's targets (and a virtual target) move in whole ticks, once
    per tick just before that tick's truth is published, so between two truths the earlier one is exact.
    """
    times = np.asarray(times_s, dtype=float)
    if times.size == 0:
        raise ValueError("truth_index_at: no truth samples")
    return max(int(np.searchsorted(times, t_s, side="right")) - 1, 0)


def settled_mask(ticks: Sequence[int], jumps: Sequence[int], min_tick: int = SETTLE_MIN_TICK,
                 after_jump: int = SETTLE_AFTER_JUMP_TICKS) -> np.ndarray:
    """Boolean mask over ``ticks``: True where the tick is settled."""
    t = np.asarray(ticks, dtype=int)
    j = np.sort(np.asarray(jumps, dtype=int))
    if j.size == 0:
        return t >= min_tick
    # latest jump strictly before each tick
    idx = np.searchsorted(j, t, side="left") - 1
    since = np.where(idx >= 0, t - j[np.clip(idx, 0, None)], np.iinfo(np.int64).max)
    return (t >= min_tick) & (since >= after_jump)


def error_stats(err_m: np.ndarray, settled: np.ndarray) -> dict[str, float | None]:
    """``settled_max``, ``settled_p95``, ``rms`` (all ticks) and ``peak`` of an error series [m]."""
    e = np.asarray(err_m, dtype=float)
    finite = np.isfinite(e)
    s = e[settled & finite]

    def f(x: float) -> float | None:
        return None if not math.isfinite(x) else float(x)

    return {
        "settled_max": f(float(s.max())) if s.size else None,
        "settled_p95": f(float(np.percentile(s, 95))) if s.size else None,
        "rms": f(float(np.sqrt(np.mean(e[finite] ** 2)))) if finite.any() else None,
        "peak": f(float(e[finite].max())) if finite.any() else None,
    }


def recovery_ticks(ticks: Sequence[int], est_err_m: np.ndarray, as_err_m: np.ndarray,
                   jumps: Sequence[int]) -> list[int | None]:
    """Ticks from each jump until both errors are back under the recovery thresholds."""
    t = np.asarray(ticks, dtype=int)
    ok = (np.asarray(est_err_m) <= RECOVERY_EST_M) & (np.asarray(as_err_m) <= RECOVERY_AS_M)
    js = sorted(int(j) for j in jumps)
    out: list[int | None] = []
    for n, km in enumerate(js):
        end = js[n + 1] if n + 1 < len(js) else int(t.max()) + 1 if t.size else km
        sel = (t > km) & (t <= end) & ok
        hit = t[sel]
        out.append(int(hit.min()) - km if hit.size else None)
    return out


def judge_recovery(ticks: Sequence[int], recovery: list[int | None], jumps: Sequence[int],
                   min_ticks: int = SETTLE_AFTER_JUMP_TICKS) -> list[int | str | None]:
    """``recovery`` with the last jump's None replaced by :data:`TOO_CLOSE_TO_END` when fewer than
    ``min_ticks`` ticks of data follow it (the run ended before it could recover or be judged)."""
    out: list[int | str | None] = list(recovery)
    t = np.asarray(ticks, dtype=int)
    js = sorted(int(j) for j in jumps)
    if js and out and out[-1] is None and (not t.size or int(t.max()) - js[-1] < min_ticks):
        out[-1] = TOO_CLOSE_TO_END
    return out


def target_summary(ticks: Sequence[int], est_err_m: np.ndarray, as_err_m: np.ndarray,
                   jumps: Sequence[int]) -> dict[str, Any]:
    """The per-target block of ``summary.json``."""
    settled = settled_mask(ticks, jumps)
    return {
        "jumps": [int(j) for j in jumps],
        "estimation_error_m": error_stats(est_err_m, settled),
        "as_error_m": error_stats(as_err_m, settled),
        "recovery_ticks": judge_recovery(ticks, recovery_ticks(ticks, est_err_m, as_err_m, jumps), jumps),
        "settled_ticks": int(settled.sum()),
        "lost_ticks": int(np.sum(np.asarray(est_err_m) > LOST_TARGET_M)),
    }


def worst_of(per_target: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The worst case over targets, for the top level of ``summary.json``."""
    if len(per_target) == 1:
        return dict(next(iter(per_target.values())))
    out: dict[str, Any] = {}
    for block in ("estimation_error_m", "as_error_m"):
        agg: dict[str, float | None] = {}
        for stat in ("settled_max", "settled_p95", "rms", "peak"):
            vals = [b[block][stat] for b in per_target.values() if b[block][stat] is not None]
            agg[stat] = max(vals) if vals else None
        out[block] = agg
    out["jumps"] = {tid: b["jumps"] for tid, b in per_target.items()}
    rec: list[int | str | None] = []
    for b in per_target.values():
        rec.extend(b["recovery_ticks"])
    out["recovery_ticks"] = rec
    out["settled_ticks"] = min(b["settled_ticks"] for b in per_target.values()) if per_target else 0
    out["lost_ticks"] = max(b["lost_ticks"] for b in per_target.values()) if per_target else 0
    return out
