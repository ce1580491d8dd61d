"""The ``mavsdk`` contract factory: the MAVSDK driver (``drivers/px4_mavsdk.py``, libmavsdk in-process) against the
MAVLink emulator, in real time on loopback.

The same emulated world as the ``mavlink`` factory (:mod:`contract.factories_mavlink`): vehicles ``v0 .. v{n-1}``
(system ids 1..n) 3 m apart, each a PX4-like emulated autopilot with its own UDP socket on 127.0.0.1, all
streaming to one ``px4+mavsdk://udpin://127.0.0.1:<port>`` link; each vehicle's local NED frame has its origin
(home) where it stands. Each vehicle's DISTANCE_SENSOR measures the horizontal distance to target ``t1``.

Tolerances: the watchdog wakes at every deadline and MAVSDK sends a new set-point at once, so a command or a
deadline acts within a few ms plus MAVSDK's 20 Hz re-sending; odometry (position_velocity_ned at 50 Hz) is
stamped when it reaches the link's loop (MAVSDK drops the vehicle's own stamp), so it trails the truth by a
sample plus the hop. Range readings are stamped the same way. Discovery and the OFFBOARD confirmation wait
for PX4's 1 Hz heartbeat.

Not in ``factories.SHIPPED``: like the ``mavlink`` factory it takes minutes of wall time against the suite.
"""

from __future__ import annotations

from dataclasses import dataclass

from contract.factories import LIMITS, Rig
from contract.factories_mavlink import MavlinkHarness, free_udp_port
from groundstation.drivers.base import Link, LinkContext, TelemetrySink, Vehicle
from groundstation.drivers.px4_mavsdk import Px4MavsdkLink, Px4MavsdkLinkOptions, Px4MavsdkVehicleOptions


@dataclass
class MavsdkHarness(MavlinkHarness):
    """The emulator of ``n`` PX4-like vehicles for a MAVSDK link (see :class:`MavlinkHarness`)."""

    name: str = "mavsdk"
    lifecycle_timeout_s: float = 8.0

    def unreachable(self, sink: TelemetrySink, land_after_s: float) -> tuple[Link, Vehicle]:
        ctx = LinkContext(clock=self.clock, sink=sink, land_after_s=land_after_s)
        link = Px4MavsdkLink(f"px4+mavsdk://udpin://127.0.0.1:{free_udp_port()}", Px4MavsdkLinkOptions(), ctx)
        return link, link.add_vehicle("ghost", Px4MavsdkVehicleOptions(system_id=99), LIMITS)


def mavsdk_factory(n: int, sink: TelemetrySink, land_after_s: float) -> Rig:
    """``n`` emulated PX4 vehicles on one ``px4+mavsdk://udpin://127.0.0.1:<port>`` link (not opened)."""
    port = free_udp_port()
    h = MavsdkHarness(n, port)
    ctx = LinkContext(clock=h.clock, sink=sink, land_after_s=land_after_s)
    link = Px4MavsdkLink(f"px4+mavsdk://udpin://127.0.0.1:{port}", Px4MavsdkLinkOptions(), ctx)
    vehicles = [link.add_vehicle(aid, Px4MavsdkVehicleOptions(system_id=i + 1, position_source="simulation",
                                                              range_target="t1"), LIMITS)
                for i, aid in enumerate(h.world.vehicles)]
    return Rig(link, vehicles, h, LIMITS)
