"""What every estimator must do (issue 'Never lose the target'), for each estimator kind."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from groundstation.core.estimator import EstimateHealth, PaperTpe, TpeParams
from groundstation.core.track_estimator import TrackEstimator, TrackParams
from groundstation.core.window_estimator import WindowEstimator, WindowParams

DT = 0.1
Factory = Callable[[tuple[float, float]], PaperTpe | WindowEstimator | TrackEstimator]
ESTIMATORS: dict[str, Factory] = {
    "paper": lambda s0: PaperTpe(TpeParams(), s0),
    "window": lambda s0: WindowEstimator(WindowParams(), s0),
    "track": lambda s0: TrackEstimator(TrackParams(), WindowParams(), s0),
}
# the paper's TPE is a static-target RLS: it lags a drifting target (its known ~0.15 m floor)
DRIFT_TOL_M = {"paper": 0.2, "window": 0.01, "track": 0.01}


def formation(center: np.ndarray, k: int, r: float = 2.0) -> np.ndarray:
    a = k * math.pi / 24
    z = r * np.array([math.sin(a), math.cos(a)])
    return np.array([center - z, center + z])


def ranges(x: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x - s, axis=1)


@pytest.fixture(params=sorted(ESTIMATORS))
def kind(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def test_static_target_exact_ranges(kind: str) -> None:
    s = np.array([2.0, -3.0])
    est = ESTIMATORS[kind]((0.0, 0.0))
    for k in range(60):
        x = formation(s, k)
        e = est.update(x, ranges(x, s), k * DT)
    assert np.linalg.norm(e.position_m - s) < 1e-3


def test_drifting_target_exact_ranges(kind: str) -> None:
    est = ESTIMATORS[kind]((0.0, 0.0))
    errs = []
    for k in range(200):
        s = np.array([0.02 * k, -0.01 * k])
        x = formation(s, k)
        errs.append(float(np.linalg.norm(est.update(x, ranges(x, s), k * DT).position_m - s)))
    assert max(errs[60:]) < DRIFT_TOL_M[kind]


def test_recovers_from_a_jump(kind: str) -> None:
    s = np.array([0.0, 0.0])
    est = ESTIMATORS[kind]((0.0, 0.0))
    for k in range(40):
        x = formation(s, k)
        est.update(x, ranges(x, s), k * DT)
    s = s + np.array([1.3, 0.7])
    errs = []
    for k in range(40, 60):
        x = formation(np.zeros(2), k)  # the formation has not caught up: the worst case
        errs.append(float(np.linalg.norm(est.update(x, ranges(x, s), k * DT).position_m - s)))
    assert errs[0] > 0.1  # the jump was seen
    assert max(errs[8:]) < 0.01  # and the target re-acquired


def test_frozen_baseline_does_not_diverge(kind: str) -> None:
    s = np.array([1.0, 2.0])
    x = np.array([[-1.0, 2.0], [3.0, 2.0]])  # never moves; the baseline passes through the target
    est = ESTIMATORS[kind]((1.0, 2.4))
    for k in range(1000):
        e = est.update(x, ranges(x, s), k * DT)
        assert np.all(np.isfinite(e.position_m)) and np.all(np.isfinite(e.covariance))
    assert abs(float(e.position_m[0]) - 1.0) < 1e-3  # the observed axis is right
    assert np.linalg.norm(e.position_m - s) < 1.0  # the other has not run away
    assert e.health is not EstimateHealth.OK or kind == "window"


def test_mirror_image_start_does_not_capture_it(kind: str) -> None:
    s = np.array([0.6, 0.9])
    mirror = (-0.6, 0.9)  # s reflected across the initial baseline (the y axis)
    est = ESTIMATORS[kind](mirror)
    for k in range(40):
        x = formation(np.zeros(2), k)
        e = est.update(x, ranges(x, s), k * DT)
    assert np.linalg.norm(e.position_m - s) < 0.01


def test_dropouts_and_nan_are_skipped_and_the_health_figure_falls(kind: str) -> None:
    s = np.array([0.0, 0.0])
    est = ESTIMATORS[kind]((0.0, 0.0))
    for k in range(40):
        x = formation(s, k)
        full = est.update(x, ranges(x, s), k * DT)
    figures = []
    for k in range(40, 45):
        x = formation(s, k)
        e = est.update(x, np.array([np.nan, np.nan]), k * DT)
        assert np.all(np.isfinite(e.position_m))
        assert np.linalg.norm(e.position_m - s) < 0.05
        figures.append(e.min_information_eig)
    assert figures[-1] < full.min_information_eig  # no ranges: the excitation figure falls
    x = formation(s, 45)
    d = ranges(x, s)
    d[0] = np.nan
    e = est.update(x, d, 45 * DT)
    assert 0 not in e.agents_used and np.all(np.isfinite(e.position_m))
