"""Deprecated: the pass rule with early exit lives in :mod:`flowverify.rule` (``Check``,
``Decision``, ``decide``) and the stage timer in :mod:`flowverify.verify.context`
(``StageTimes``); the names are kept here, with a DeprecationWarning."""

from __future__ import annotations

import warnings
from importlib import import_module

_MOVED = {
    "Check": "flowverify.rule",
    "Decision": "flowverify.rule",
    "decide": "flowverify.rule",
    "StageTimes": "flowverify.verify.context",
}


def __getattr__(name: str):
    if name in _MOVED:
        warnings.warn(
            f"flowverify.verify.decide.{name} moved to {_MOVED[name]}.{name}",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(import_module(_MOVED[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
