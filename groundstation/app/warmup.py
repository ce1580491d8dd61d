"""Start-up: load the compiled kernels before the run, and say so when it is slow.

The window estimator's update (:mod:`groundstation.core.window_kernel`) and the controller's common path
(:mod:`groundstation.core.control_kernel`) are numba kernels. numba compiles them the first time they run on
a machine (several seconds, more on a loaded machine) and caches the machine code; later runs load them in
well under a second. Without a word a first run would just seem to hang before its first tick, so the
commands that fly a service (the dry runs, ``fly``, ``service``) load them here, first, and print one line
if that takes longer than :data:`NOTICE_AFTER_S`.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

NOTICE_AFTER_S = 1.0
"""Print the notice only when loading takes longer than this [s] (a warm cache takes ~0.4 s)."""


def warm_kernels(out: TextIO | None = None, notice_after_s: float = NOTICE_AFTER_S,
                          estimator: bool = True) -> float:
    """Load (or compile and cache) the controller's kernel and (``estimator``) the window estimator's; returns
    the seconds it took.

    out: where the notice goes (default stderr): one line when loading passes ``notice_after_s``, and one when
    it is done."""
    from groundstation.core import control_kernel, window_kernel

    stream = out if out is not None else sys.stderr
    done = threading.Event()
    said: list[bool] = []

    def notice() -> None:
        if not done.wait(notice_after_s):
            said.append(True)
            print("groundstation: compiling the estimator's and the controller's kernels (numba; once per "
                  "machine, ~10 s: later runs load them from numba's cache) ...", file=stream, flush=True)

    watcher = threading.Thread(target=notice, name="kernel-notice", daemon=True)
    t0 = time.perf_counter()
    watcher.start()
    try:
        if estimator:
            window_kernel.kernel()
        control_kernel.kernel()
    finally:
        done.set()
        watcher.join()
    took_s = time.perf_counter() - t0
    if said:
        print(f"groundstation: the kernels are ready ({took_s:.1f} s)", file=stream, flush=True)
    return took_s
