"""Registries of built-in parts and plugins: the built-in modules' objects in their order, then
those of an entry point group by name (the verification checks, the decisions)."""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module
from importlib.metadata import entry_points


def registry(package: str, modules: tuple, attribute: str, group: str, accepts: Callable) -> dict:
    """``{obj.name: obj}``: ``attribute`` of each of ``package``'s ``modules``, then the objects
    of the entry points of ``group`` by name; one that ``accepts`` refuses is a TypeError, a name
    given twice a ValueError."""
    found: dict = {}
    for module in modules:
        obj = getattr(import_module(f"{package}.{module}"), attribute)
        found[obj.name] = obj
    for ep in sorted(entry_points(group=group), key=lambda e: e.name):
        obj = ep.load()
        if not accepts(obj):
            raise TypeError(f"entry point {ep.name} ({ep.value}) is not what {group} holds")
        if obj.name in found:
            raise ValueError(f"{obj.name!r} ({ep.value}) is registered twice in {group}")
        found[obj.name] = obj
    return found
