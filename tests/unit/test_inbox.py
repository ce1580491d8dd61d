"""The real-time service's inbox (groundstation/service/inbox.py): arrival stamps, order, the bound, closing."""

from __future__ import annotations

import logging
import threading
import time

import pytest

from groundstation.service.inbox import Inbox


def test_work_comes_out_in_order_with_its_arrival_time() -> None:
    now = [10.0]
    box = Inbox(lambda: now[0])
    done: list[int] = []
    for i in range(3):
        box.put(lambda i=i: done.append(i))
        now[0] += 0.5
    assert box.wait(0.0)
    items = box.take()
    assert [t for t, _w in items] == [10.0, 10.5, 11.0]
    for _t, work in items:
        work()
    assert done == [0, 1, 2]
    assert box.take() == [] and not box.wait(0.01)


def test_a_full_inbox_makes_the_producer_wait_for_room() -> None:
    box = Inbox(time.monotonic, max_items=2, full_wait_s=5.0)
    box.put(lambda: None)
    box.put(lambda: None)
    third = threading.Thread(target=box.put, args=(lambda: None,))
    third.start()
    time.sleep(0.2)
    assert third.is_alive()  # waiting for room, not dropping
    assert len(box.take()) == 2
    third.join(2.0)
    assert not third.is_alive() and len(box.take()) == 1 and box.dropped == 0


def test_a_producer_waits_only_so_long_then_drops_counts_and_says_so(caplog: pytest.LogCaptureFixture) -> None:
    box = Inbox(time.monotonic, max_items=1, full_wait_s=0.05)
    box.put(lambda: None)
    with caplog.at_level(logging.WARNING, logger="groundstation.service.inbox"):
        box.put(lambda: None)
    assert box.dropped == 1 and len(box.take()) == 1
    assert "telemetry inbox full" in caplog.text and "1 dropped so far" in caplog.text


def test_closing_drops_what_waits_and_what_comes_and_wakes_the_waiters() -> None:
    box = Inbox(time.monotonic, max_items=1, full_wait_s=30.0)
    box.put(lambda: None)
    blocked = threading.Thread(target=box.put, args=(lambda: None,))
    blocked.start()
    waiter_result: list[bool] = []
    time.sleep(0.1)
    box.close()
    blocked.join(2.0)
    assert not blocked.is_alive()
    waiter = threading.Thread(target=lambda: waiter_result.append(box.wait(30.0)))
    waiter.start()
    waiter.join(2.0)
    assert not waiter.is_alive() and waiter_result == [False]
    box.put(lambda: None)
    assert box.take() == [] and box.dropped == 3


def test_the_inbox_is_bounded_in_bytes_too_but_always_takes_one_sample() -> None:
    """A flood of large samples (a stranger's 1 MiB batches) waits for room by bytes, not only by count; a
    sample larger than the whole bound still goes in when the inbox is empty (it is at most a batch's 1 MiB)."""
    box = Inbox(time.monotonic, max_items=100, full_wait_s=0.05, max_bytes=1000)
    box.put(lambda: None, 600)
    box.put(lambda: None, 600)  # 1200 > 1000 bytes: no room within 0.05 s, dropped
    assert box.dropped == 1
    assert len(box.take()) == 1
    box.put(lambda: None, 5000)  # empty: taken whatever its size
    assert box.dropped == 1 and len(box.take()) == 1
    box.put(lambda: None, 400)
    box.put(lambda: None, 600)  # exactly 1000: fits
    assert box.dropped == 1 and len(box.take()) == 2
