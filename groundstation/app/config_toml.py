"""Write a :class:`groundstation.config.Config` as TOML (``groundstation config``). Pure.

The output loads back with :func:`groundstation.config.load` to an equal config.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

from groundstation.config import Config

HEADER = """\
# groundstation configuration (TOML). Units are SI and in every key's name.
# This is the built-in default: the paper's numerical example.
# Load it with: groundstation --sitl --config this.toml
"""


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _table(name: str, obj: Any, array: bool = False) -> list[str]:
    lines = [f"[[{name}]]" if array else f"[{name}]"]
    nested: list[tuple[str, Any]] = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            nested.append((f.name, v))
        elif (isinstance(v, dict) and not v) or v is None:
            continue  # TOML has no null: an absent key takes its default
        else:
            lines.append(f"{f.name} = {_value(v)}")
    for sub, v in nested:
        body = _table(f"{name}.{sub}", v)
        if len(body) > 1:  # an all-default-None table is left out
            lines.append("")
            lines.extend(body)
    return lines


def header(source: str | None = None) -> str:
    """The comment block at the top: the built-in default's, or that of the config loaded from ``source``."""
    if source is None:
        return HEADER
    return ("# groundstation configuration (TOML). Units are SI and in every key's name.\n"
            f"# The config of {source}, every key written out (keys it leaves out have their defaults).\n"
            "# Load it with: groundstation --sitl --config this.toml\n")


def dump(cfg: Config, source: str | None = None) -> str:
    """The TOML text of ``cfg``; ``source``: the file it was loaded from (None: the built-in default)."""
    out = [header(source), f"dt_s = {_value(cfg.dt_s)}", ""]
    if cfg.ranging:  # the raw [ranging] table, inline (a top-level key: before the first table header)
        out[-1:] = [f"ranging = {_value(cfg.ranging)}", ""]
    for section in ("zenoh", "service", "estimator", "controller", "limits", "failsafe", "sim", "flight"):
        out.extend(_table(section, getattr(cfg, section)))
        out.append("")
    for ln in cfg.links:
        out.extend(_table("links", ln, array=True))
        out.append("")
    for a in cfg.agents:
        out.extend(_table("agents", a, array=True))
        out.append("")
    for t in cfg.targets:
        out.extend(_table("targets", t, array=True))
        out.append("")
    return "\n".join(out)
