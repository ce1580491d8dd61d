"""Who may take part: the admission of agents that are not in the config. Pure, time as argument.

- An agent listed in ``[[agents]]`` is always admitted.
- An agent that is not (an *outside* agent) is admitted only if ``service.accept_new_agents`` is
  true or its id is in ``service.admit_agents``; otherwise it is refused (``unknown_agent``).
- At most ``service.max_unknown_agents`` outside agents are tracked at once. When the table is
  full, a new outside agent that sends odometry takes the place of a tracked one that does not
  fly: one without odometry (only status, ranges or a liveliness token), token-less ones first,
  or else one that has left its team and holds no token; the least recently seen of them.
  Otherwise it is refused (``too_many_agents``). A flood of ids that only send status therefore
  costs a bounded table and never keeps an agent that flies from joining, and agents that came
  and went do not fill the table for good.
- An outside agent joins a team only once it has sent odometry (see the service); one that has
  sent none is forgotten once it has been silent for ``forget_after_s`` and holds no liveliness
  token (:func:`to_forget`).
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass


@dataclass(frozen=True)
class AdmissionPolicy:
    """configured: the ``[[agents]]`` ids. accept_any: ``service.accept_new_agents``.
    allowed: ``service.admit_agents``. max_unknown: ``service.max_unknown_agents``."""

    configured: frozenset[str]
    accept_any: bool = False
    allowed: frozenset[str] = frozenset()
    max_unknown: int = 16

    def may_join(self, agent_id: str) -> bool:
        """Whether ``agent_id`` may take part at all."""
        return agent_id in self.configured or self.accept_any or agent_id in self.allowed


@dataclass(frozen=True)
class Seen:
    """What the service knows of a tracked outside agent, for admission decisions.

    has_odometry: it has sent accepted odometry. alive: its liveliness token is present.
    last_seen_s: its last message or token [s, service clock]. in_team: it is in a team now.
    """

    has_odometry: bool
    alive: bool
    last_seen_s: float
    in_team: bool = False


@dataclass(frozen=True)
class Decision:
    """admit: track the agent. reason: why not (``unknown_agent``, ``too_many_agents``).
    evict: the tracked outside agent to forget to make room, if any."""

    admit: bool
    reason: str | None = None
    evict: str | None = None


def decide(policy: AdmissionPolicy, agent_id: str, sends_odometry: bool, tracked: Mapping[str, Seen]) -> Decision:
    """Whether to start tracking ``agent_id``, not tracked yet; ``tracked``: the outside agents tracked now."""
    if agent_id in policy.configured:
        return Decision(True)
    if not policy.may_join(agent_id):
        return Decision(False, "unknown_agent")
    if len(tracked) < policy.max_unknown:
        return Decision(True)
    if sends_odometry:
        idle = [(s.alive, s.last_seen_s, a) for a, s in tracked.items() if not s.has_odometry]
        if not idle:
            idle = [(False, s.last_seen_s, a) for a, s in tracked.items() if not (s.in_team or s.alive)]
        if idle:
            return Decision(True, evict=min(idle)[2])
    return Decision(False, "too_many_agents")


def to_forget(tracked: Mapping[str, Seen], now_s: float, forget_after_s: float,
              keep: Collection[str] = ()) -> list[str]:
    """The tracked outside agents without odometry, without a token and silent for ``forget_after_s``."""
    return [a for a, s in tracked.items() if a not in keep and not s.has_odometry and not s.alive
            and now_s - s.last_seen_s > forget_after_s]
