"""The paper's stochastic escaping target, eq. (3) and its numerical example. Pure, seeded.

``s(k+1) = s(k) + h(k)`` with ``h(k) = nu(k) + theta(k) delta(k - k_m)``:

- drift ``nu(k) = drift_m [cos(drift_rad_per_tick k), sin(drift_rad_per_tick k)]``
  (paper: 0.02 m and 0.01 rad/tick);
- impulsive jumps ``theta = jump_m [rand, rand]`` with ``rand`` uniform on [0, 1)
  (paper: 1.5 m) at instants ``k_1 = first_jump_tick`` (paper: 0) and
  ``k_m = k_{m-1} + min_gap_ticks + extra``, where ``extra`` is drawn from
  ``gap_distribution``: ``"geometric"`` on {0, 1, ...} with mean
  ``extra_gap_mean_ticks``, ``"fixed"`` (always ``extra_gap_mean_ticks``) or
  ``"uniform"`` on {0, ..., 2 * extra_gap_mean_ticks}. The paper gives only the
  minimum ``ell = 20``; the distribution is ours and a parameter.

Units: metres and ticks, world frame (x east, y north).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

GAP_DISTRIBUTIONS = ("geometric", "fixed", "uniform")


def target_seed(seed: int, index: int) -> np.random.SeedSequence:
    """The seed of the run's ``index``-th target (config order) for a run seeded ``seed``.

    The one derivation of a target's path: the SITL world (``sitl/world.py``) and the service's
    virtual targets (:mod:`groundstation.core.virtual_target`) both use it, so a target of the
    same config follows the same path in either. ``SeedSequence(seed)``'s first child is the
    targets' branch, its ``index``-th child this target (``spawn`` numbers children by position,
    so the count of targets does not change the seed of the first ones).
    """
    return np.random.SeedSequence(seed).spawn(1)[0].spawn(index + 1)[index]


@dataclass(frozen=True)
class TargetParams:
    """Parameters of the escaping target (defaults: the paper's example)."""

    initial_m: tuple[float, float] = (0.0, 0.0)
    drift_m: float = 0.02
    drift_rad_per_tick: float = 0.01
    jump_m: float = 1.5
    first_jump_tick: int = 0
    min_gap_ticks: int = 20
    extra_gap_mean_ticks: float = 20.0
    gap_distribution: str = "geometric"
    jumps_enabled: bool = True


class EscapingTarget:
    """Seeded target trajectory generator; ``step(k)`` returns ``h(k)`` and advances."""

    def __init__(self, params: TargetParams, rng: np.random.Generator) -> None:
        if params.gap_distribution not in GAP_DISTRIBUTIONS:
            raise ValueError(f"gap_distribution must be one of {GAP_DISTRIBUTIONS}, got {params.gap_distribution!r}")
        self.params = params
        self._rng = rng
        self.position_m: FloatArray = np.array(params.initial_m, dtype=float)
        self.next_jump_tick: int | None = params.first_jump_tick if params.jumps_enabled else None
        self.jump_ticks: list[int] = []

    def _extra_gap(self) -> int:
        p = self.params
        mean = float(p.extra_gap_mean_ticks)
        if mean <= 0.0 or p.gap_distribution == "fixed":
            return round(max(mean, 0.0))
        if p.gap_distribution == "uniform":
            return int(self._rng.integers(0, round(2 * mean) + 1))
        # geometric on {0, 1, ...} with mean m: success probability 1 / (1 + m)
        return int(self._rng.geometric(1.0 / (1.0 + mean))) - 1

    def displacement(self, k: int) -> tuple[FloatArray, bool]:
        """``h(k)`` [m] and whether tick ``k`` is a jump instant; draws the jump if it is."""
        p = self.params
        a = p.drift_rad_per_tick * k
        h = p.drift_m * np.array([math.cos(a), math.sin(a)])
        jumped = self.next_jump_tick is not None and k == self.next_jump_tick
        if jumped:
            h = h + p.jump_m * self._rng.random(2)
            self.jump_ticks.append(k)
            self.next_jump_tick = k + p.min_gap_ticks + self._extra_gap()
        return h, jumped

    def step(self, k: int) -> tuple[FloatArray, bool]:
        """Advance from ``s(k)`` to ``s(k+1)``; returns the new position and the jump flag of ``k``."""
        h, jumped = self.displacement(k)
        self.position_m = self.position_m + h
        return self.position_m.copy(), jumped
