"""The real-time service steps at about ``rate_hz``, whatever rate the agents' odometry comes at."""

from __future__ import annotations

import dataclasses
import threading
import time

import pytest

from groundstation.app.launcher import Stack, peer_settings
from groundstation.app.run import with_loopback_port
from groundstation.bus import Bus
from groundstation.config import AgentConfig, LinkConfig, paper_scenario


@pytest.mark.parametrize(("odom_hz", "tokens"), [(10.0, True), (40.0, True), (10.0, False)])
def test_service_steps_at_its_rate_with_faster_odometry(odom_hz: float, tokens: bool) -> None:
    """With liveliness tokens the service waits for each round of odometry (at most every 0.9 period);
    without, it steps on a fixed period."""
    base = paper_scenario()
    agents = tuple(AgentConfig(id=a.id, link="ext") for a in base.agents)  # served elsewhere: plain publishers
    cfg = with_loopback_port(base.replace(
        links=(LinkConfig("ext", "sitl://"),), agents=agents,
        service=dataclasses.replace(base.service, mode="realtime", rate_hz=5.0)))
    stack = Stack(cfg, record=False, role="service").open()
    stop = threading.Event()
    try:
        with Bus(peer_settings(cfg.zenoh), stack.keys, name="agents") as bus:
            assert bus.wait_for_presence(stack.keys.alive_service(), 10.0)
            if tokens:
                for a in agents:
                    bus.declare_token(stack.keys.alive_agent(a.id))

            def agents_main() -> None:
                seq = 0
                while not stop.is_set():
                    for i, a in enumerate(agents):
                        bus.publish("odom", stack.keys.odom(a.id), {
                            "v": 1, "t": time.monotonic(), "seq": seq, "x": 0.0, "y": 1.2 * (i + 1), "z": 1.0,
                            "yaw": 0.0, "vx": 0.0, "vy": 0.0, "vz": 0.0})
                    seq += 1
                    stop.wait(1.0 / odom_hz)

            th = threading.Thread(target=agents_main, daemon=True)
            th.start()
            time.sleep(0.5)
            stack.start_service()
            time.sleep(0.3)
            n0, t0 = stack.service.ticks_done, time.monotonic()  # type: ignore[union-attr]
            time.sleep(3.0)
            rate = (stack.service.ticks_done - n0) / (time.monotonic() - t0)  # type: ignore[union-attr]
            stop.set()
            th.join(2.0)
    finally:
        stop.set()
        stack.close("test over")
    assert 4.0 <= rate <= 6.0, f"{rate:.1f} steps/s at rate_hz 5 with odometry at {odom_hz} Hz"
