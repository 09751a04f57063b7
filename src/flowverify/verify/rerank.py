"""Deprecated: the pass rule and re-ranking live in :mod:`flowverify.rule` (names kept here, with a
DeprecationWarning, for code that imports them from this module)."""

from __future__ import annotations

import warnings

from flowverify import rule

_MOVED = ("Criterion", "common_viewpoints", "passes", "one_per_image", "rerank_scores", "rerank")


def __getattr__(name: str):
    if name in _MOVED:
        warnings.warn(
            f"flowverify.verify.rerank.{name} moved to flowverify.rule.{name}",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(rule, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
