"""An open stack holds the process's heap frozen for the garbage collector (groundstation/app/launcher.py:
_freeze_heap), and the last one to close thaws it."""

from __future__ import annotations

import gc

from groundstation.app.launcher import Stack
from groundstation.app.run import with_loopback_port
from groundstation.config import paper_scenario


def test_open_stacks_freeze_the_heap_and_the_last_to_close_thaws_it() -> None:
    gc.unfreeze()
    cfg = with_loopback_port(paper_scenario())
    first = Stack(cfg, record=False, role="service").open()
    try:
        assert gc.get_freeze_count() > 10_000  # the libraries, the service, the config
        second = Stack(with_loopback_port(paper_scenario()), record=False, role="service").open()
        second.close("test")
        assert gc.get_freeze_count() > 10_000  # the first still runs: still frozen
    finally:
        first.close("test")
    assert gc.get_freeze_count() == 0
