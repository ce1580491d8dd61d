"""Helpers of the integration tests: a hand-built service + SITL world over loopback Zenoh.

``run_sitl`` hides its sessions; tests that must act on the service or the world while they
run (crash the service, watch the driver host, add an agent) build the same stack here:
a listening service session, a connecting world session, the service and the world each
in its own thread. Everything is torn down (and every Bus closed) at the end of the test.
"""

from __future__ import annotations

import csv
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

from groundstation.app import launcher
from groundstation.bus import Bus
from groundstation.config import Config


def wait_until(pred: Callable[[], bool], timeout_s: float = 10.0, period_s: float = 0.005) -> bool:
    """Poll ``pred`` until it holds (True) or ``timeout_s`` of wall time passes (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period_s)
    return bool(pred())


class Stack(launcher.Stack):
    """The launcher's stack, with the tests' defaults: the world runs unpaced in lockstep."""

    def start_world(self, steps: int = 100_000, speed: float | None = None,  # type: ignore[override]
                    on_done: Callable[[], None] | None = None) -> threading.Thread:
        lockstep = self.cfg.service.mode == "lockstep"
        sp = (math.inf if lockstep else self.speed) if speed is None else speed
        return super().start_world(steps, sp, on_done)

    def stop_world(self, timeout_s: float = 10.0) -> None:
        super().stop_world(timeout_s)
        th = self.threads.get("world")
        assert th is None or not th.is_alive(), "the SITL world did not stop"

    def stop_service(self, timeout_s: float = 10.0) -> None:
        super().stop_service(timeout_s)
        th = self.threads.get("service")
        assert th is None or not th.is_alive(), "the service did not stop"


def build_stack(cfg: Config, speed: float = 1.0, opened: list[Bus] | None = None) -> Stack:
    """Service and world sessions open, the service started, the world taken off; loops not started.

    (``opened`` is kept for the fixture's signature; the stack closes its own sessions.)
    """
    st = Stack(cfg, speed=speed, record=False)
    try:
        st.open(takeoff=True)
    except BaseException:
        st.close()
        raise
    assert st.wait_agents_seen(), "the service did not see the SITL agents"
    return st


# Columns of the run folder's CSV files that come from the service's answer to a tick. The world
# publishes a final tick (tick == steps) after its loop; whether the service answers it before the
# dry run stops it is a race (see the report of the integration tests), so for that one tick these
# cells may be missing (ticks.csv) or hold the shutdown's hold/land (agents.csv) in one of two
# otherwise identical runs.
SERVICE_COLUMNS = {
    "ticks.csv": ("est_x_m", "est_y_m", "est_err_m", "health", "min_info_eig"),
    "agents.csv": ("cmd_vx_mps", "cmd_vy_mps", "cmd_mode"),
}


def _answered(row: dict[str, str]) -> bool:
    return row["cmd_mode"] == "velocity" if "cmd_mode" in row else row["est_x_m"] != ""


def assert_same_run_file(a: Path, b: Path, steps: int) -> None:
    """``a`` and ``b`` (ticks.csv or agents.csv of two runs) are identical, except the service's cells
    of the final tick ``steps`` when the service answered that tick in only one of the runs."""
    with a.open(newline="") as fa, b.open(newline="") as fb:
        ra, rb = list(csv.DictReader(fa)), list(csv.DictReader(fb))
    assert len(ra) == len(rb), (a.name, len(ra), len(rb))
    racy = SERVICE_COLUMNS[a.name]
    for x, y in zip(ra, rb, strict=True):
        if int(x["tick"]) == steps and not (_answered(x) and _answered(y)):
            x = {k: v for k, v in x.items() if k not in racy}
            y = {k: v for k, v in y.items() if k not in racy}
        assert x == y, (a.name, x, y)
