"""Links by URI scheme: a registry that a new driver adds itself to (after flockwave-conn's factory).

A driver module registers its link class with :func:`register_link`::

    @register_link("tello")
    class TelloLink(Link): ...

:func:`make_link` looks the scheme of a URI up (``sitl://``, ``tello://192.168.10.1``,
``mavlink+udpin://0.0.0.0:14540``, ``px4+mavsdk://udpin://127.0.0.1:14540``) and builds the link with its
typed options. The project's own drivers are imported on first use (:data:`BUILTIN`), so that, for instance,
a SITL-only run never imports djitellopy. Tests swap a registration with :func:`registered`.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from groundstation.config import Config, ConfigError, build_section
from groundstation.drivers.base import Link, LinkContext

_LINKS: dict[str, type[Link]] = {}

BUILTIN: dict[str, str] = {
    "sitl": "groundstation.drivers.sitl",
    "tello": "groundstation.drivers.tello",
    "mavlink+udpin": "groundstation.drivers.mavlink",
    "mavlink+udpout": "groundstation.drivers.mavlink",
    "mavlink+tcp": "groundstation.drivers.mavlink",
    "mavlink+serial": "groundstation.drivers.mavlink",
    "px4+mavsdk": "groundstation.drivers.px4_mavsdk",
}
"""Scheme -> the module of this project that registers it (imported when the scheme is first asked for)."""


def register_link(*schemes: str) -> Any:
    """Class decorator: ``cls`` serves URIs of these schemes."""

    def deco(cls: type[Link]) -> type[Link]:
        for s in schemes:
            _LINKS[s] = cls
        return cls

    return deco


@contextmanager
def registered(scheme: str, cls: type[Link]) -> Iterator[None]:
    """Serve ``scheme`` with ``cls`` inside the ``with`` block (tests)."""
    old = _LINKS.get(scheme)
    _LINKS[scheme] = cls
    try:
        yield
    finally:
        if old is None:
            _LINKS.pop(scheme, None)
        else:
            _LINKS[scheme] = old


def scheme_of(uri: str) -> str:
    if "://" not in uri:
        raise ConfigError(f"link URI {uri!r} has no scheme (like 'sitl://' or 'tello://192.168.10.1')")
    return uri.split("://", 1)[0]


def known_schemes() -> list[str]:
    return sorted(set(_LINKS) | set(BUILTIN))


def link_class(uri: str) -> type[Link]:
    """The link class serving ``uri``. Raises ConfigError for an unknown scheme."""
    scheme = scheme_of(uri)
    if scheme not in _LINKS and scheme in BUILTIN:
        try:
            importlib.import_module(BUILTIN[scheme])
        except ImportError as exc:
            raise ConfigError(f"link {uri!r}: the {scheme!r} driver cannot be loaded ({exc}); "
                              f"install its extra, e.g. pip install -e '.[hardware]'") from None
    cls = _LINKS.get(scheme)
    if cls is None:
        raise ConfigError(f"link {uri!r}: unknown scheme {scheme!r} (known: {', '.join(known_schemes())})")
    return cls


def link_options(uri: str, options: dict[str, Any], path: str) -> Any:
    """``options`` typed as the link's ``Options`` dataclass; an unknown or mistyped option names its key."""
    return build_section(link_class(uri).Options, options, path)


def vehicle_options(uri: str, options: dict[str, Any], path: str) -> Any:
    """A vehicle's ``options`` typed as its link's ``VehicleOptions`` dataclass."""
    return build_section(link_class(uri).VehicleOptions, options, path)


def make_link(uri: str, options: dict[str, Any], context: LinkContext, path: str = "link") -> Link:
    """A link for ``uri`` with its typed ``options`` (no I/O until its ``open``)."""
    cls = link_class(uri)
    return cls(uri, link_options(uri, options, f"{path}.options"), context)


def check_links(cfg: Config) -> Config:
    """Validate every ``[[links]]`` entry's scheme and options and every agent's vehicle options.

    Raises ConfigError naming the key (``links[0].options.takeof_s: unknown key; did you mean ...``).
    """
    by_id = {ln.id: (i, ln) for i, ln in enumerate(cfg.links)}
    for i, ln in enumerate(cfg.links):
        try:
            link_options(ln.uri, ln.options, f"links[{i}].options")
        except ConfigError as exc:
            msg = str(exc)
            raise ConfigError(msg if msg.startswith("links[") else f"links[{i}].uri: {msg}") from None
    for i, a in enumerate(cfg.agents):
        _, ln = by_id[a.link]
        vehicle_options(ln.uri, a.vehicle, f"agents[{i}].vehicle")
    return cfg
