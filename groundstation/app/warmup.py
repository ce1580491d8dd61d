"""Start-up: load the window estimator's compiled kernel before the run, and say so when it is slow.

The window estimator's update is a numba kernel (:mod:`groundstation.core.window_kernel`). numba compiles it
the first time it runs on a machine (several seconds, more on a loaded machine) and caches the machine code;
later runs load it in well under a second. Without a word a first run would just seem to hang before its first
tick, so the commands that estimate (the dry runs, ``fly``, ``service``) load it here, first, and print one
line if that takes longer than :data:`NOTICE_AFTER_S`.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

NOTICE_AFTER_S = 1.0
"""Print the notice only when loading takes longer than this [s] (a warm cache takes ~0.4 s)."""


def warm_estimator_kernel(out: TextIO | None = None, notice_after_s: float = NOTICE_AFTER_S) -> float:
    """Load (or compile and cache) the window estimator's kernel; returns the seconds it took.

    out: where the notice goes (default stderr): one line when loading passes ``notice_after_s``, and one when
    it is done."""
    from groundstation.core import window_kernel

    stream = out if out is not None else sys.stderr
    done = threading.Event()
    said: list[bool] = []

    def notice() -> None:
        if not done.wait(notice_after_s):
            said.append(True)
            print("groundstation: compiling the window estimator's kernel (numba; once per machine, ~10 s: "
                  "later runs load it from numba's cache) ...", file=stream, flush=True)

    watcher = threading.Thread(target=notice, name="kernel-notice", daemon=True)
    t0 = time.perf_counter()
    watcher.start()
    try:
        window_kernel.kernel()
    finally:
        done.set()
        watcher.join()
    took_s = time.perf_counter() - t0
    if said:
        print(f"groundstation: the estimator's kernel is ready ({took_s:.1f} s)", file=stream, flush=True)
    return took_s
