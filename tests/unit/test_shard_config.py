"""Which service shard owns which team (``service.shards``, ``service.shard``; docs/scaling.md), and the command
line's ``--shard I/N`` / ``--shards N``: round robin in ``[[targets]]`` order, every team owned exactly once, bad
values refused with the key or the flag named."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from groundstation.app.shards import parse_shard, with_shards
from groundstation.config import ConfigError, check, multi_team_scenario, owned_teams


def test_teams_go_round_robin_and_each_to_exactly_one_shard() -> None:
    cfg = multi_team_scenario(10)
    assert owned_teams(cfg) == tuple(t.id for t in cfg.targets)  # one service: all
    parts = [owned_teams(with_shards(cfg, shard=(i, 4))) for i in range(4)]
    assert parts[1] == ("target1", "target5", "target9")
    assert sorted(t for p in parts for t in p) == sorted(t.id for t in cfg.targets)
    assert owned_teams(with_shards(cfg, shard=(10, 12))) == ()  # more shards than teams: some own none


@pytest.mark.parametrize("text", ["4/4", "-1/4", "1", "a/b", "1/0", "1/2/3", ""])
def test_a_bad_shard_flag_is_refused(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError, match="expected I/N"):
        parse_shard(text)


def test_bad_shard_keys_are_refused_naming_them() -> None:
    cfg = multi_team_scenario(2)
    with pytest.raises(ConfigError, match=r"service\.shard: must be in \[0, service\.shards - 1 = 1\]"):
        check(cfg.replace(service=dataclasses.replace(cfg.service, shards=2, shard=2)))
    with pytest.raises(ConfigError, match=r"service\.shards: must be an integer in \[1, 1024\]"):
        check(cfg.replace(service=dataclasses.replace(cfg.service, shards=0)))
    with pytest.raises(ConfigError, match=r"^--shard 0/2000: service\.shards"):
        with_shards(cfg, shard=(0, 2000))
    assert with_shards(cfg, shards=3).service.shards == 3 and with_shards(cfg).service.shards == 1
