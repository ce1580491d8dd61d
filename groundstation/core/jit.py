"""Compiling the core's numba kernels (:mod:`groundstation.core.window_kernel`,
:mod:`groundstation.core.control_kernel`). Pure: no I/O but numba's own cache of machine code.

Each kernel module keeps its functions as plain Python (importing it imports no numba) and, on its first
``kernel()`` call, has :func:`compile_in_place` replace them in its namespace by their compiled versions, so
the kernel's functions call each other compiled.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any


def compile_in_place(namespace: dict[str, Any], names: Sequence[str], what: str) -> dict[str, Any]:
    """``numba.njit(cache=True, error_model="numpy")`` each function ``names`` of ``namespace`` (a module's
    ``globals()``) and put the compiled ones in their place; returns them by name. numba is imported here.

    ``cache=True`` keeps the machine code next to the source (``__pycache__``) or, where that is not writable,
    in numba's user-wide cache (``NUMBA_CACHE_DIR``, else ``~/.cache/numba``). With no writable place at all
    the functions compile in memory, in each process, and a warning naming ``what`` says so."""
    import numba

    try:
        jitted = {n: numba.njit(cache=True, error_model="numpy")(namespace[n]) for n in names}
    except RuntimeError as exc:  # no writable cache location at all (source tree and home read-only)
        warnings.warn(f"{what}: numba cannot cache ({exc}); compiling in memory: set NUMBA_CACHE_DIR to a "
                      "writable folder to keep the compiled code", stacklevel=3)
        jitted = {n: numba.njit(cache=False, error_model="numpy")(namespace[n]) for n in names}
    namespace.update(jitted)
    return jitted
