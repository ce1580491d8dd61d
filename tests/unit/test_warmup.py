"""The start-up notice of the window estimator's compiled kernel (groundstation/app/warmup.py)."""

from __future__ import annotations

import io

from groundstation.app.warmup import warm_kernels
from groundstation.core import control_kernel, window_kernel


def test_a_slow_load_is_announced_and_its_end_reported() -> None:
    out = io.StringIO()
    took_s = warm_kernels(out, notice_after_s=0.0)  # "slow": any load takes longer than 0 s
    lines = out.getvalue().splitlines()
    assert len(lines) == 2, lines
    assert "compiling the estimator's and the controller's kernels" in lines[0] and "numba" in lines[0]
    assert lines[1] == f"groundstation: the kernels are ready ({took_s:.1f} s)"
    assert window_kernel.kernel() is window_kernel.kernel()  # loaded once, kept
    assert control_kernel.kernel() is control_kernel.kernel()


def test_a_quick_load_says_nothing() -> None:
    window_kernel.kernel()  # loaded in this process (compiled, if this machine's cache is cold)
    control_kernel.kernel()
    out = io.StringIO()
    warm_kernels(out)
    warm_kernels(out, notice_after_s=60.0)
    assert out.getvalue() == ""
