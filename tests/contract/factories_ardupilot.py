"""The ``ardupilot`` contract factory: the pymavlink driver's ArduPilot path against emulated ArduCopters, real time.

As the ``mavlink`` factory (``factories_mavlink.py``: vehicles ``v0 .. v{n-1}`` 3 m apart, each with its
local NED origin where it stands, one ``mavlink+udpin://127.0.0.1:<port>`` link, DISTANCE_SENSOR to
``t1``), but every emulated autopilot is the ArduPilot personality (``sitl/ardupilot_emulator.py``) with
the recommended failsafe parameters, and each vehicle insists on ``autopilot = "ardupilot"``. The vehicles
are flown in GUIDED. Not registered in ``SHIPPED`` (minutes of wall time, like ``mavlink``); run it as
docs/drivers/px4.md shows for ``mavlink``, with ``ardupilot_factory``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from contract.factories import LIMITS, TARGETS, Rig
from contract.factories_mavlink import MavlinkHarness, free_udp_port
from groundstation.core.frames import FrameParams, VehicleFrame
from groundstation.drivers.ardupilot_params import RECOMMENDED
from groundstation.drivers.base import Link, LinkContext, TelemetrySink, Vehicle
from groundstation.drivers.mavlink import MavlinkLink, MavlinkLinkOptions, MavlinkVehicleOptions
from groundstation.sitl.mavlink_emulator import EmulatedVehicle, MavlinkEmulator
from groundstation.sitl.world import SimVehicle, SimWorld


@dataclass
class ArduPilotHarness(MavlinkHarness):
    """The emulator of ``n`` ArduCopter-like vehicles and the truth about them, on the wall clock."""

    name: str = "ardupilot"

    def __post_init__(self) -> None:
        starts = {f"v{i}": (3.0 * i, 2.0, 0.0) for i in range(self.n)}
        self.world = SimWorld(dt_s=0.1, vehicles={aid: SimVehicle(aid, np.array(p)) for aid, p in starts.items()},
                              targets={"t1": TARGETS["t1"]}, seed=0)
        natives = {aid: FrameParams(origin_m=p, convention="ned") for aid, p in starts.items()}
        self.frames = {aid: VehicleFrame(f) for aid, f in natives.items()}
        self.emulator = MavlinkEmulator(self.world, [
            EmulatedVehicle(aid, i + 1, self.port, native=natives[aid], range_target="t1", autopilot="ardupilot",
                            params=dict(RECOMMENDED)) for i, aid in enumerate(starts)]).start()

    def unreachable(self, sink: TelemetrySink, land_after_s: float) -> tuple[Link, Vehicle]:
        ctx = LinkContext(clock=self.clock, sink=sink, land_after_s=land_after_s)
        link = MavlinkLink(f"mavlink+udpin://127.0.0.1:{free_udp_port()}", MavlinkLinkOptions(), ctx)
        return link, link.add_vehicle("ghost", MavlinkVehicleOptions(system_id=99, autopilot="ardupilot"), LIMITS)


def ardupilot_factory(n: int, sink: TelemetrySink, land_after_s: float) -> Rig:
    """``n`` emulated ArduCopters on one ``mavlink+udpin://127.0.0.1:<port>`` link (not opened)."""
    port = free_udp_port()
    h = ArduPilotHarness(n, port)
    ctx = LinkContext(clock=h.clock, sink=sink, land_after_s=land_after_s)
    link = MavlinkLink(f"mavlink+udpin://127.0.0.1:{port}", MavlinkLinkOptions(), ctx)
    vehicles = [link.add_vehicle(aid, MavlinkVehicleOptions(system_id=i + 1, position_source="simulation",
                                                            range_target="t1", autopilot="ardupilot"), LIMITS)
                for i, aid in enumerate(h.world.vehicles)]
    return Rig(link, vehicles, h, LIMITS)
