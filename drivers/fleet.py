"""The links and vehicles a config names, behind one :class:`DriverHost`.

:meth:`Fleet.from_config` makes each ``[[links]]`` entry's link by URI scheme (the registry),
declares each agent's vehicle on its link with the agent's limits, and gives the host each
agent's frame. Nothing is opened until :meth:`Fleet.open`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from groundstation.bus import Bus
from groundstation.config import Config
from groundstation.core.frames import FrameParams, VehicleFrame
from groundstation.drivers.base import DriverError, Link, LinkContext, VehicleLimits
from groundstation.drivers.host import DriverHost
from groundstation.drivers.registry import make_link, scheme_of, vehicle_options

log = logging.getLogger("groundstation.drivers")


def vehicle_limits(cfg: Config, agent_id: str) -> VehicleLimits:
    """The last-line limits of an agent's vehicle: the central ``[limits]`` tightened by the agent's own."""
    lim = cfg.limits_for(agent_id)
    return VehicleLimits(max_axis_speed_mps=lim.max_axis_speed_mps,
                         max_horizontal_speed_mps=lim.max_horizontal_speed_mps,
                         max_vertical_speed_mps=lim.max_vertical_speed_mps)


@dataclass
class Fleet:
    """A host and the links serving its vehicles."""

    host: DriverHost
    links: dict[str, Link] = field(default_factory=dict)

    @classmethod
    def from_config(cls, cfg: Config, bus: Bus, clock: Callable[[], float],
                    resources: dict[str, Any] | None = None, schemes: Iterable[str] | None = None) -> Fleet:
        """The links of ``cfg`` (only those of ``schemes``, if given) with their agents' vehicles."""
        wanted = set(schemes) if schemes is not None else None
        host = DriverHost(bus, clock=clock, land_after_s=cfg.failsafe.land_after_s,
                          lost_after_s=cfg.failsafe.service_lost_after_s,
                          land_below_battery_pct=cfg.failsafe.land_below_battery_pct)
        # links may use the bus (``"bus"``: an external pose source) and their agents' frames (``"frames"``:
        # agent id -> VehicleFrame, for a source that measures in the world frame)
        frames: dict[str, VehicleFrame] = {}
        ctx = LinkContext(clock=clock, sink=host, land_after_s=cfg.failsafe.land_after_s,
                          resources={"bus": bus, "frames": frames, **dict(resources or {})})
        fleet = cls(host)
        for i, lc in enumerate(cfg.links):
            agents = [(j, a) for j, a in enumerate(cfg.agents) if a.link == lc.id]
            if not agents or (wanted is not None and scheme_of(lc.uri) not in wanted):
                continue
            link = make_link(lc.uri, lc.options, ctx, path=f"links[{i}]")
            for j, a in agents:
                opts = vehicle_options(lc.uri, a.vehicle, f"agents[{j}].vehicle")
                frames[a.id] = VehicleFrame(a.frame)
                veh = link.add_vehicle(a.id, opts, vehicle_limits(cfg, a.id))
                host.add(veh, frames[a.id])
            fleet.links[lc.id] = link
        return fleet

    def open(self, timeout_s: float) -> None:
        """Open every link (sockets, streams, watchdogs). Raises DriverError naming the link."""
        for lid, link in self.links.items():
            try:
                link.open(timeout_s)
            except DriverError as exc:
                raise DriverError(f"link {lid!r} ({link.uri}): {exc}") from None

    def close(self) -> None:
        for lid, link in self.links.items():
            try:
                link.close()
            except Exception:
                log.exception("closing link %r failed", lid)


def sitl_fleet(bus: Bus, world: Any, agent_ids: Iterable[str] | None = None, land_after_s: float = 3.0,
               limits: VehicleLimits | None = None, link_options: Any = None,
               frames: dict[str, VehicleFrame] | None = None,
               vehicle_opts: dict[str, Any] | None = None) -> Fleet:
    """A ``sitl://`` link serving vehicles of ``world`` (default: all of them) behind one host on ``bus``,
    with the world's clock. For tests and tools that build a world by hand; nothing opened yet."""
    from groundstation.drivers.sitl import SitlLink, SitlLinkOptions, SitlVehicleOptions

    clock = lambda: world.t_s  # noqa: E731
    host = DriverHost(bus, clock=clock, land_after_s=land_after_s)
    link = SitlLink("sitl://", link_options or SitlLinkOptions(),
                    LinkContext(clock=clock, sink=host, land_after_s=land_after_s, resources={"sitl_world": world}))
    for aid in (agent_ids if agent_ids is not None else list(world.vehicles)):
        veh = link.add_vehicle(aid, (vehicle_opts or {}).get(aid, SitlVehicleOptions()), limits or VehicleLimits())
        host.add(veh, (frames or {}).get(aid, VehicleFrame(FrameParams())))
    return Fleet(host, {"sitl": link})


def fly_now(fleet: Fleet, altitude_m: float, timeout_s: float = 10.0) -> None:
    """Open, connect and take off every vehicle of ``fleet`` (raises RuntimeError naming a failure)."""
    fleet.open(timeout_s)
    fleet.host.start()
    for res in (fleet.host.connect_all(timeout_s), fleet.host.takeoff_all(altitude_m, timeout_s)):
        bad = [r for r in res.values() if not r.ok]
        if bad:
            raise RuntimeError("; ".join(f"{r.agent_id} {r.phase}: {r.detail}" for r in bad))
