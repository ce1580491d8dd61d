"""PoseHistory: positions at a range's timestamp."""

from __future__ import annotations

import pytest

from groundstation.core.timealign import PoseHistory


def test_interpolates_between_samples() -> None:
    h = PoseHistory()
    h.add(0.0, 0.0, 0.0)
    h.add(1.0, 2.0, -4.0)
    assert h.at(0.25) == pytest.approx((0.5, -1.0))
    assert h.at(0.0) == pytest.approx((0.0, 0.0))


def test_extrapolates_a_little_with_the_last_velocity_and_no_further() -> None:
    h = PoseHistory(max_extrapolation_s=0.2)
    h.add(1.0, 1.0, 1.0, vx_mps=1.0, vy_mps=-1.0)
    assert h.at(1.1) == pytest.approx((1.1, 0.9))
    assert h.at(1.3) is None
    assert h.at(0.5) is None  # older than the history
    assert PoseHistory().at(0.0) is None


def test_out_of_order_samples_are_inserted_in_time_order_and_equal_times_replace() -> None:
    h = PoseHistory()
    h.add(1.0, 1.0, 0.0)
    h.add(0.5, 9.0, 9.0)
    assert len(h) == 2
    assert h.at(0.75) == pytest.approx((5.0, 4.5))
    h.add(1.0, 2.0, 0.0)
    assert h.at(1.0) == pytest.approx((2.0, 0.0))
    assert len(h) == 2


def test_a_future_stamped_sample_does_not_hide_the_honest_ones_after_it() -> None:
    h = PoseHistory(maxlen=8)
    h.add(0.0, 0.0, 0.0)
    h.add(1e12, 99.0, 99.0)  # forged (the service's gate keeps it out; the history copes anyway)
    for k in range(1, 20):
        h.add(0.1 * k, 0.1 * k, 0.0)
    assert len(h) == 8
    assert h.at(1.85) == pytest.approx((1.85, 0.0))


def test_an_out_of_order_sample_older_than_a_full_history_is_dropped() -> None:
    h = PoseHistory(maxlen=3)
    for k in range(3):
        h.add(float(k), float(k), 0.0)
    h.add(-1.0, 5.0, 5.0)
    assert len(h) == 3 and h.at(-0.5) is None


def test_bounded_length() -> None:
    h = PoseHistory(maxlen=3)
    for k in range(10):
        h.add(float(k), float(k), 0.0)
    assert len(h) == 3
    assert h.at(6.5) is None
    assert h.at(8.5) == pytest.approx((8.5, 0.0))
