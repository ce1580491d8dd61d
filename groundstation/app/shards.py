"""The command line's shard flags (docs/scaling.md): ``groundstation service --shard I/N`` and
``groundstation sim --shards N`` put ``service.shard`` and ``service.shards`` over the config's.

Why an index and a count rather than a list of teams per service: every process (each shard, the
SITL world, the driver hosts) derives the same assignment from the one config they share
(:func:`groundstation.config.owned_teams`, round robin in ``[[targets]]`` order), so there is no
list to keep consistent across N command lines, and adding a machine is one number.
"""

from __future__ import annotations

import argparse
import dataclasses

from groundstation.config import Config, ConfigError, check


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> (I, N): shard I (0-based) of N. An argparse type: a clear error otherwise."""
    parts = text.split("/")
    try:
        index, count = (int(p) for p in parts) if len(parts) == 2 else (None, None)
    except ValueError:
        index = count = None
    if index is None or count is None or not (count >= 1 and 0 <= index < count):
        raise argparse.ArgumentTypeError(f"expected I/N, shard I (0-based) of N shards, 0 <= I < N, got {text!r}")
    return index, count


def with_shards(cfg: Config, shard: tuple[int, int] | None = None, shards: int | None = None) -> Config:
    """``cfg`` with ``service.shard``/``service.shards`` from ``--shard I/N`` or ``--shards N`` (None: as
    configured), validated; a ConfigError names the flag."""
    s = cfg.service
    if shard is not None:
        s = dataclasses.replace(s, shard=shard[0], shards=shard[1])
        flag = f"--shard {shard[0]}/{shard[1]}"
    elif shards is not None:
        s = dataclasses.replace(s, shards=shards, shard=min(s.shard, max(shards - 1, 0)))
        flag = f"--shards {shards}"
    else:
        return cfg
    try:
        return check(cfg.replace(service=s))
    except ConfigError as exc:
        raise ConfigError(f"{flag}: {exc}") from None
