"""Every target estimator by name: ``estimator.kind``. Pure.

``paper`` (the paper's TPE, eqs. 6-8) and ``window`` (the sliding-window estimator, the default)
come from :func:`groundstation.core.encircle.make_estimator`; ``track`` is the tracking estimator
with memory (:mod:`groundstation.core.track_estimator`: a coordinated-turn EKF with the window
estimator for re-acquisition).
"""

from __future__ import annotations

from groundstation.core.encircle import ESTIMATORS as BASE_ESTIMATORS
from groundstation.core.encircle import make_estimator as base_make_estimator
from groundstation.core.estimator import PaperTpe, TpeParams
from groundstation.core.track_estimator import TrackEstimator, TrackParams
from groundstation.core.window_estimator import WindowEstimator, WindowParams

ESTIMATORS = (*BASE_ESTIMATORS, "track")

AnyEstimator = PaperTpe | WindowEstimator | TrackEstimator

TAKES_RANGE_TIMES = frozenset({"window", "track"})
"""The kinds whose ``update`` takes each range's measurement time (``range_t_s``) and estimates the target
at the update's own time; the paper's TPE has no time (its estimate is of where its ranges put the target)."""


def make_estimator(kind: str, tpe: TpeParams, window: WindowParams, initial_estimate_m: tuple[float, float],
                   track: TrackParams | None = None) -> AnyEstimator:
    """The estimator ``kind`` names (one of :data:`ESTIMATORS`) for one target, starting at ``initial_estimate_m``."""
    if kind == "track":
        return TrackEstimator(track or TrackParams(), window, initial_estimate_m, tpe=tpe)
    if kind not in ESTIMATORS:
        raise ValueError(f"unknown estimator kind {kind!r} (one of {list(ESTIMATORS)})")
    return base_make_estimator(kind, tpe, window, initial_estimate_m)
