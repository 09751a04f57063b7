"""Names that moved: a module keeps its old public names, each answered from its new home with a
DeprecationWarning (``__getattr__ = moved(__name__, {name: new_module})``)."""

from __future__ import annotations

import warnings
from importlib import import_module


def moved(old: str, names: dict[str, str]):
    """A module ``__getattr__`` for ``old``: ``names`` maps each moved name to its new module."""

    def __getattr__(name: str):
        if name not in names:
            raise AttributeError(f"module {old!r} has no attribute {name!r}")
        warnings.warn(
            f"{old}.{name} moved to {names[name]}.{name}", DeprecationWarning, stacklevel=2
        )
        return getattr(import_module(names[name]), name)

    return __getattr__
