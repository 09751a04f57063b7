"""Verification: per-check scores for each detection, the pass rule, and re-ranking (paper §4.1)."""

from flowverify.rule import Criterion, passes, rerank, rerank_scores
from flowverify.verify.simobj import SimObjConfig, simobj_scores

__all__ = ["Criterion", "SimObjConfig", "passes", "rerank", "rerank_scores", "simobj_scores"]
