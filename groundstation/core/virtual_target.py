"""A virtual target: the paper's escaping target run by the service itself, and ranges to it. Pure, seeded.

With ``[[targets]] virtual = true`` the service simulates the target's motion
(``targets[i].motion``, :class:`groundstation.core.target.EscapingTarget`) and gives each
agent of its team the range from the agent's own odometry, so that real vehicles can
encircle a simulated target with no range sensor, and an agent in another process or
language can take part in a run with a moving target.

Time: the model advances one tick per ``dt_s``. Tick ``k`` is the paper's ``s(k)``: in
lockstep the clock's tick; in real time ``floor((t - t0) / dt_s)`` of the service's clock
from the instant ``t0`` the run started (:meth:`VirtualTarget.tick_at`). Between two ticks
the target stands at ``s(k)``, as the SITL world's target does. A short history of
positions (``history_ticks``) lets a range be computed for an odometry sample's own time:
``range = |x_agent(t) - s(k(t))| + noise``.

Randomness, all derived from ``sim.seed`` and the target's index in the config:

- the path: :func:`groundstation.core.target.target_seed`, the SITL world's derivation, so a
  virtual target and a SITL-world target of the same config follow the same path;
- range noise and dropouts: two streams of their own (:func:`virtual_sensor_seeds`), distinct
  from the SITL world's sensor streams, one pair per target. Noise is drawn first, then the
  dropout, for every range computed (as ``SimWorld.sense`` does), so enabling dropouts does not
  change the noise of the readings that remain.

Units: metres, seconds, ticks; world frame (x east, y north).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from groundstation.core.target import EscapingTarget, TargetParams, target_seed

FloatArray = NDArray[np.float64]

MAX_ADVANCE_TICKS = 1_000_000
"""A request this many ticks past the newest computed one is refused (None), not computed: a
garbage tick must not stall the service."""


def virtual_sensor_seeds(seed: int, index: int) -> tuple[np.random.SeedSequence, np.random.SeedSequence]:
    """The (noise, dropout) seeds of the ``index``-th target's virtual ranges for a run seeded ``seed``.

    Children 3 and 4 of ``SeedSequence(seed)`` (the SITL world uses 0, 1 and 2), then the
    target's index, so they never coincide with the SITL world's streams.
    """
    branches = np.random.SeedSequence(seed).spawn(5)
    return branches[3].spawn(index + 1)[index], branches[4].spawn(index + 1)[index]


@dataclass(frozen=True)
class VirtualRange:
    """One range to the virtual target. ``range_m`` is None when the reading dropped out."""

    range_m: float | None
    sigma_m: float
    tick: int
    """The model tick whose target position was used."""
    true_range_m: float
    """The noise-free range [m]."""


class VirtualTarget:
    """The escaping target of one ``[[targets]]`` entry, advanced on demand, with a short history."""

    def __init__(self, params: TargetParams, dt_s: float, seed: int, index: int, range_noise_m: float = 0.0,
                 dropout_probability: float = 0.0, history_ticks: int = 600) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        self.params = params
        self.dt_s = dt_s
        self.range_noise_m = range_noise_m
        self.dropout_probability = dropout_probability
        self._target = EscapingTarget(params, np.random.default_rng(target_seed(seed, index)))
        noise_seq, drop_seq = virtual_sensor_seeds(seed, index)
        self._noise_rng = np.random.default_rng(noise_seq)
        self._drop_rng = np.random.default_rng(drop_seq)
        self.tick = 0
        """The newest tick computed; ``position(k)`` for a later ``k`` advances the model."""
        self._first = 0
        self._pos: deque[FloatArray] = deque(maxlen=max(2, int(history_ticks)))
        self._jumped: deque[bool] = deque(maxlen=self._pos.maxlen)
        self._record()

    def _record(self) -> None:
        if len(self._pos) == self._pos.maxlen:
            self._first += 1
        self._pos.append(self._target.position_m.copy())
        # the displacement of this tick includes a jump (the paper's k_m), as SimWorld.jumping_now
        self._jumped.append(self._target.next_jump_tick == self.tick)

    @property
    def oldest_tick(self) -> int:
        """The oldest tick still in the history."""
        return self._first

    def tick_at(self, t_s: float, t0_s: float) -> int:
        """The model tick at time ``t_s`` of a clock on which the run started at ``t0_s`` (0 before it)."""
        return max(0, math.floor((t_s - t0_s) / self.dt_s + 1e-9))

    def advance_to(self, k: int) -> bool:
        """Advance the model up to tick ``k``; False (nothing done) when ``k`` is unreasonably far ahead."""
        if k - self.tick > MAX_ADVANCE_TICKS:
            return False
        while self.tick < k:
            self._target.step(self.tick)
            self.tick += 1
            self._record()
        return True

    def position(self, k: int) -> FloatArray | None:
        """``s(k)`` [m, world xy], or None when ``k`` is older than the history or too far ahead."""
        if k < self._first or not self.advance_to(k):
            return None
        return self._pos[k - self._first].copy()

    def jumped(self, k: int) -> bool:
        """Whether the displacement of tick ``k`` includes a jump (so ``s(k + 1)`` jumped)."""
        if k < self._first or not self.advance_to(k):
            return False
        return self._jumped[k - self._first]

    @property
    def jump_ticks(self) -> list[int]:
        """Jump instants ``k_m`` drawn so far."""
        return list(self._target.jump_ticks)

    def measure(self, agent_xy: tuple[float, float] | FloatArray, k: int) -> VirtualRange | None:
        """The range from ``agent_xy`` [m, world] to ``s(k)``, with noise and dropout drawn.

        None (and nothing drawn) when ``k`` is outside what the model can tell.
        """
        s = self.position(k)
        if s is None:
            return None
        d = float(np.linalg.norm(np.array([float(agent_xy[0]), float(agent_xy[1])]) - s))  # as SimWorld.sense
        noise = float(self._noise_rng.normal(0.0, self.range_noise_m)) if self.range_noise_m > 0 else 0.0
        dropped = self.dropout_probability > 0 and float(self._drop_rng.random()) < self.dropout_probability
        return VirtualRange(None if dropped else abs(d + noise), self.range_noise_m, k, d)
