"""Deprecated: the pass rule and re-ranking live in :mod:`flowverify.rule` (names kept here, with a
DeprecationWarning, for code that imports them from this module)."""

from flowverify.deprecation import moved

_NAMES = ("Criterion", "common_viewpoints", "passes", "one_per_image", "rerank_scores", "rerank")
__getattr__ = moved(__name__, dict.fromkeys(_NAMES, "flowverify.rule"))
