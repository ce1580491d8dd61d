"""The connect-time telemetry rate check of the MAVLink/PX4 drivers (drivers/offboard.py: measured_rate_hz), on a
scripted clock: a link at rate passes at once, a burst of late callbacks in the first window is judged over the
second, a slow link fails on the second, and the deadline is kept."""

from __future__ import annotations

from groundstation.drivers.offboard import RATE_CHECK_WINDOWS_S, measured_rate_hz


class Link:
    """A counter that grows at ``rates_hz[i]`` during the i-th sleep (a scripted clock: sleeping advances it)."""

    def __init__(self, rates_hz: list[float]) -> None:
        self.t_s, self.n, self.rates_hz, self.sleeps = 0.0, 0.0, rates_hz, []

    def clock(self) -> float:
        return self.t_s

    def sleep(self, dt_s: float) -> None:
        rate = self.rates_hz[min(len(self.sleeps), len(self.rates_hz) - 1)]
        self.sleeps.append(dt_s)
        self.t_s += dt_s
        self.n += rate * dt_s

    def count(self) -> int:
        return int(self.n)


def test_a_link_at_its_rate_passes_in_the_first_window() -> None:
    link = Link([50.0])
    hz = measured_rate_hz(link.count, 25.0, 10.0, link.clock, link.sleep)
    assert hz >= 25.0 and link.sleeps == [RATE_CHECK_WINDOWS_S[0]]


def test_a_late_first_window_is_judged_over_the_second() -> None:
    link = Link([10.0, 50.0])  # callbacks held back for 0.3 s, then at rate
    hz = measured_rate_hz(link.count, 25.0, 10.0, link.clock, link.sleep)
    assert 45.0 <= hz <= 50.0 and link.sleeps == list(RATE_CHECK_WINDOWS_S)


def test_a_slow_link_fails_over_both_windows() -> None:
    link = Link([20.0])
    assert measured_rate_hz(link.count, 25.0, 10.0, link.clock, link.sleep) < 25.0
    assert link.sleeps == list(RATE_CHECK_WINDOWS_S)


def test_no_second_window_past_the_deadline() -> None:
    link = Link([10.0, 50.0])
    hz = measured_rate_hz(link.count, 25.0, 0.5, link.clock, link.sleep)  # 0.2 s left after the first window
    assert hz < 25.0 and link.sleeps == [RATE_CHECK_WINDOWS_S[0]]
