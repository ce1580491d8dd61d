"""``DriverHost.land_all`` holds, then waits while the vehicle still moves, then lands.

Against a real PX4 the landing that followed the hold at once flew on 15-25 m from 5 m/s
(tests/integration/test_px4_sitl.py's two-PX4 flight): the autopilot's LAND brakes slowly. The wait
(``_settle``) ends as soon as fresh odometry shows the vehicle at most ``SETTLED_MPS``, after
``HOLD_SETTLE_S`` at the most, and at once without fresh odometry (a stopped world or a silent link must
not delay a landing).
"""

from __future__ import annotations

import threading
import time

from groundstation.core.failsafe import CommandGate
from groundstation.core.frames import IDENTITY
from groundstation.drivers import host as host_mod
from groundstation.drivers.host import DriverHost, _Slot


def slot() -> _Slot:
    return _Slot(vehicle=None, frame=IDENTITY, gate=CommandGate(3.0))  # type: ignore[arg-type]


def test_waits_while_moving_and_lands_once_slow() -> None:
    s = slot()
    s.speed_mps, s.speed_wall_s = 3.0, time.monotonic()
    slowed = threading.Event()

    def brake() -> None:  # odometry keeps coming: still fast, then slow
        for _ in range(10):
            s.speed_wall_s = time.monotonic()
            time.sleep(0.02)
        s.speed_mps, s.speed_wall_s = 0.2, time.monotonic()
        slowed.set()

    t = threading.Thread(target=brake)
    t.start()
    DriverHost._settle(s, 5.0)
    assert slowed.is_set(), "landed while the vehicle was still moving"
    t.join()


def test_no_fresh_odometry_no_wait() -> None:
    s = slot()
    s.speed_mps, s.speed_wall_s = 3.0, time.monotonic() - 1.0  # the last odometry is a second old
    t0 = time.monotonic()
    DriverHost._settle(s, 5.0)
    assert time.monotonic() - t0 < host_mod.HOLD_SETTLE_S


def test_still_moving_the_wait_is_bounded() -> None:
    s = slot()
    stop = threading.Event()

    def keep_fresh() -> None:
        while not stop.is_set():
            s.speed_mps, s.speed_wall_s = 3.0, time.monotonic()
            time.sleep(0.02)

    t = threading.Thread(target=keep_fresh)
    t.start()
    t0 = time.monotonic()
    DriverHost._settle(s, 0.3)
    stop.set()
    t.join()
    assert 0.3 <= time.monotonic() - t0 < 5.0
