"""Lazy "kind -> module:Class" tables with an entry-point group for third-party adapters.

Vehicle links (`follower.links`) and frame sources (`follower.video`) are found the same way: the
built-in kinds are strings, imported only when that kind is opened (a ground station flying a Bebop
never imports pymavlink), and an installed package adds a kind with

    [project.entry-points."follower.links"]
    mykind = "mypackage.module:MyLink"
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points


class PluginError(Exception):
    """A kind that is unknown or cannot be imported; str() is one readable line."""


def table(builtin: dict[str, str], group: str) -> dict[str, str]:
    """Every known kind -> "module:Class": the built-in ones, then the entry points of `group`."""
    found = dict(builtin)
    for ep in entry_points(group=group):
        found.setdefault(ep.name, ep.value)
    return found


def resolve(kind: str, builtin: dict[str, str], group: str, what: str) -> type:
    """The class for `kind`, imported now."""
    known = table(builtin, group)
    target = known.get(kind)
    if target is None:
        raise PluginError(f"unknown {what} kind {kind!r}; known: {', '.join(sorted(known))}")
    module, _, name = target.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise PluginError(f"{what} kind {kind!r} ({target}) cannot be imported: {exc}") from None
