"""Property-based tests of the config loader (issue 9, part 6): generated documents never raise anything
but a ConfigError, on one line, naming a key.

The documents are the default config (``groundstation config``) with one to four mutations: a value
replaced by one of another type, non-finite, huge, negative or nested; a key added that does not
exist; a table dropped. They go through what the CLI does with a file (``load`` then the drivers'
``check_links``), as Python values (``from_dict``) and as TOML text written to a file (``load``).
Settings: derandomized (the same examples on every run), no example database.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import re
import tempfile
import tomllib
import warnings
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from groundstation.app.config_toml import dump
from groundstation.config import Config, ConfigError, from_dict, load, paper_scenario
from groundstation.drivers.registry import check_links


def fuzz(max_examples: int) -> settings:
    """Reproducible settings: the same examples on every run, no database, no deadline."""
    return settings(derandomize=True, database=None, deadline=None, max_examples=max_examples,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


BASE: dict[str, Any] = tomllib.loads(dump(paper_scenario()))
TOP_KEYS = {f.name for f in Config.__dataclass_fields__.values()}
_KEY = r'(?:[A-Za-z0-9_-]+|"(?:[^"\\]|\\.)*")'
KEY_PATH = re.compile(rf"(?:top level|{_KEY})(?:\.{_KEY}|\[\d+\])*")

# --------------------------------------------------------------------------- strategies

scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.inf, -math.inf, math.nan, 1e308, -1e308, 5e-324, 0.0, -0.0, 1e-9, 1e9]),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.sampled_from([-1, 0, 1, 2**31, 2**53 + 1, 2**63 - 1, -(2**63)]),
    st.booleans(),
    st.text(max_size=20),
    st.sampled_from(["", "inf", "tcp/127.0.0.1:99999", "foo/bar", "sitl://", "a1", "\n", "x" * 300]),
    st.datetimes(min_value=dt.datetime(1, 1, 1), max_value=dt.datetime(9999, 1, 1)),
)
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=3)), max_leaves=8)
keys = st.one_of(st.sampled_from(["x", "seed", "dt", "land_after", "options", "agents", "a\nb", ""]),
                 st.text(max_size=12))


def _paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path to a value (and to every table and array) in a parsed document."""
    out: list[tuple[Any, ...]] = [prefix] if prefix else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, (*prefix, i))
    return out


PATHS = _paths(BASE)


def _deep(doc: Any) -> Any:
    if isinstance(doc, dict):
        return {k: _deep(v) for k, v in doc.items()}
    if isinstance(doc, list):
        return [_deep(v) for v in doc]
    return doc


@st.composite
def mutated_docs(draw: st.DrawFn) -> dict[str, Any]:
    doc = _deep(BASE)
    for _ in range(draw(st.integers(1, 4))):
        path = draw(st.sampled_from(PATHS))
        parent: Any = doc
        try:
            for p in path[:-1]:
                parent = parent[p]
            last = path[-1]
            parent[last]  # still there after the earlier mutations?
        except (KeyError, IndexError, TypeError):
            continue
        if not isinstance(parent, (dict, list)):  # a path into a value an earlier mutation replaced
            continue
        action = draw(st.sampled_from(["replace", "replace", "replace", "add_key", "drop"]))
        if action == "replace":
            parent[last] = draw(values)
        elif action == "add_key":
            target = parent[last] if isinstance(parent[last], dict) else doc
            target[draw(keys)] = draw(values)
        elif isinstance(parent, dict):
            del parent[last]
    return doc


def _toml_key(k: str) -> str:
    return json.dumps(k, ensure_ascii=False)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, dt.datetime):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def to_toml(doc: dict[str, Any]) -> str:
    """A document as TOML text: every top-level key on its own line, tables inline (any key quoted)."""
    return "\n".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in doc.items()) + "\n"


# --------------------------------------------------------------------------- properties


def assert_names_a_key(msg: str) -> None:
    assert "\n" not in msg, msg
    head = msg.split(": ", 1)[0]
    assert KEY_PATH.fullmatch(head), msg
    if "unknown key" not in msg:  # else the key named is the unknown one
        assert re.split(r"[.\[]", head, maxsplit=1)[0] in {*TOP_KEYS, "top level"}, msg


def load_like_the_cli(data: dict[str, Any]) -> None:
    """``from_dict`` and the drivers' option checks, with a RuntimeWarning (numpy on inf or nan) an error."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        check_links(from_dict(data))


def test_the_base_document_is_the_default() -> None:
    assert from_dict(_deep(BASE)) == paper_scenario()
    assert len(PATHS) > 60


@fuzz(400)
@given(mutated_docs())
def test_mutated_documents_raise_only_config_errors_naming_a_key(doc: dict[str, Any]) -> None:
    try:
        load_like_the_cli(doc)
    except ConfigError as exc:
        assert_names_a_key(str(exc))


@fuzz(300)
@given(st.dictionaries(keys, values, max_size=4))
def test_arbitrary_documents_raise_only_config_errors(doc: dict[str, Any]) -> None:
    try:
        load_like_the_cli(doc)
    except ConfigError as exc:
        assert_names_a_key(str(exc))


TMP = Path(tempfile.mkdtemp(prefix="gs-config-fuzz-"))


@fuzz(150)
@given(mutated_docs())
def test_mutated_toml_files_raise_only_config_errors(doc: dict[str, Any]) -> None:
    path = TMP / "fuzz.toml"
    path.write_text(to_toml(doc), encoding="utf-8")
    try:
        check_links(load(path))
    except ConfigError as exc:
        msg = str(exc)
        assert "\n" not in msg
        assert msg.startswith((f"config error in {str(path)!r}: ", f"config file {str(path)!r} is not valid TOML"))
        if msg.startswith("config error"):
            assert_names_a_key(msg.split(": ", 1)[1])


@fuzz(150)
@given(st.binary(max_size=200) | st.text(max_size=200).map(lambda s: s.encode("utf-8", "surrogatepass")))
def test_garbage_files_raise_only_config_errors(data: bytes) -> None:
    path = TMP / "garbage.toml"
    path.write_bytes(data)
    try:
        check_links(load(path))
    except ConfigError as exc:
        assert "\n" not in str(exc)


def test_the_toml_writer_round_trips_the_default() -> None:
    assert tomllib.loads(to_toml(_deep(BASE))) == BASE
