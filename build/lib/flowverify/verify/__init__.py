"""Verification: per-check scores for each detection, the pass rule, and re-ranking (paper §4.1)."""

# isort: off
# The deprecated modules are imported first, so that importing them later cannot rebind this
# package's ``rerank`` (the function) to the module of that name.
from flowverify.verify import decide as _decide
from flowverify.verify import rerank as _rerank
from flowverify.rule import Criterion, passes, rerank, rerank_scores
from flowverify.verify.simobj import SimObjConfig, simobj_scores

# isort: on

__all__ = ["Criterion", "SimObjConfig", "passes", "rerank", "rerank_scores", "simobj_scores"]
del _decide, _rerank
