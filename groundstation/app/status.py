"""Snapshots of a run for the live view and the final report. Plain data, no I/O.

Frames and units: positions [m, world xy], velocities [m/s, world], errors [m].
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class AgentStatus:
    """One agent as the recorder last saw it."""

    id: str
    target: str | None
    x_m: float
    y_m: float
    range_m: float | None
    """Last range to its target [m]; None when the reading dropped out."""
    cmd_vx_mps: float | None
    cmd_vy_mps: float | None
    cmd_mode: str | None
    """``velocity``, ``hold``, ``land`` or None before the first command."""


@dataclass(frozen=True)
class TargetStatus:
    """One target: truth (SITL only), estimate and errors."""

    id: str
    true_x_m: float | None
    true_y_m: float | None
    est_x_m: float | None
    est_y_m: float | None
    est_err_m: float | None
    """|e_hat| = |s - s_hat| [m]; None without ground truth."""
    as_err_m: float | None
    """|e_s| anti-synchronization error [m]; None without ground truth."""
    health: str | None
    """Estimator health: ``ok``, ``unexcited``, ``no_baseline``, ``no_data``."""
    min_info_eig: float | None
    n_agents: int


@dataclass(frozen=True)
class StatusSnapshot:
    """Everything the live view shows at one instant."""

    tick: int
    steps: int | None
    """Total ticks of the run, None when open-ended."""
    t_s: float
    mode: str
    """``lockstep`` or ``realtime``."""
    wall_s: float
    targets: tuple[TargetStatus, ...] = ()
    agents: tuple[AgentStatus, ...] = ()
    events: tuple[str, ...] = ()
    """Most recent events, oldest first, e.g. ``"tick 45: target 'target' jumped"``."""
    published: int = 0
    received: int = 0
    rejected: int = 0
    realtime_factor: float | None = None
    extra: dict[str, str] = field(default_factory=dict)
