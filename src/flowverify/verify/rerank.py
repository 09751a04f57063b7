"""The pass rule and re-ranking (paper §4.1, last paragraphs).

A detection *passes* when at least one template viewpoint has every listed score strictly above
its threshold. All passing detections rank above all failing ones, detector-score order within
each group; nothing is removed.

*One instance per image* (beyond the paper; :func:`one_per_image`, ``one_per_image`` in the
verify settings, on in the shipped default): the objects are instances, "my mug", and one
physical object is in one place, so of one object's passing detections in one image only the
detector's highest-scored stays passing; the others rank with the failing ones.

The re-ranked ``score`` written out is the dense rank of (passed, detector score) divided by
the number of distinct ranks, in (0, 1]: it orders detections exactly as the rule says, keeps
ties tied (so COCO evaluation breaks them as it would have), and cannot lose precision the way
adding an offset to float scores can. The detector's score stays in ``detector_score``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.coco import Detections
from flowverify.formats.scores import ScoreTable


@dataclass(frozen=True)
class Criterion:
    """One test of the pass rule: ``table.values > threshold`` (per viewpoint)."""

    table: ScoreTable
    threshold: float

    @property
    def name(self) -> str:
        return self.table.name


def common_viewpoints(tables: list[ScoreTable]) -> int:
    """Return the V that all tables share (V = 1 broadcasts); raise when two tables disagree."""
    widths = {t.num_viewpoints for t in tables} - {1}
    if len(widths) > 1:
        names = ", ".join(f"{t.name} (V={t.num_viewpoints})" for t in tables)
        raise InputError(f"score files disagree on the number of viewpoints: {names}")
    return widths.pop() if widths else 1


def passes(criteria: list[Criterion], num_detections: int | None = None) -> np.ndarray:
    """Return ``[N] bool``: some viewpoint passes every criterion (no criteria: all pass)."""
    if not criteria:
        if num_detections is None:
            raise ValueError("passes() with no criteria needs num_detections")
        return np.ones(num_detections, dtype=bool)
    width = common_viewpoints([c.table for c in criteria])
    ok = np.ones((criteria[0].table.values.shape[0], width), dtype=bool)
    for c in criteria:
        ok &= c.table.values > c.threshold
    return ok.any(axis=1)


def one_per_image(passed: np.ndarray, image_ids, category_ids, scores: np.ndarray) -> np.ndarray:
    """``passed`` with, of each (image, object)'s passing detections, only the one of the highest
    ``scores`` kept (ties: the first in input order); ``[N] bool``."""
    passed = np.asarray(passed, dtype=bool)
    keep = np.zeros(len(passed), dtype=bool)
    seen: set = set()
    idx = np.nonzero(passed)[0]
    for i in idx[np.argsort(-np.asarray(scores, dtype=np.float64)[idx], kind="stable")]:
        key = (image_ids[i], int(category_ids[i]))
        if key not in seen:
            seen.add(key)
            keep[i] = True
    return keep


def rerank_scores(scores: np.ndarray, passed: np.ndarray) -> np.ndarray:
    """Return ``[N]`` scores in (0, 1] ordering passing above failing, detector order within."""
    scores = np.asarray(scores, dtype=np.float64)
    passed = np.asarray(passed, dtype=bool)
    if len(scores) == 0:
        return scores.copy()
    order = np.lexsort((scores, passed))
    keys_p, keys_s = passed[order], scores[order]
    new_level = np.r_[True, (keys_p[1:] != keys_p[:-1]) | (keys_s[1:] != keys_s[:-1])]
    level = np.cumsum(new_level)
    out = np.empty(len(scores), dtype=np.float64)
    out[order] = level / level[-1]
    return out


def rerank(dets: Detections, criteria: list[Criterion]) -> list[dict]:
    """Return result records re-ranked by the pass rule, with ``verified`` and ``detector_score``.

    A detection that already carries ``detector_score`` (an earlier re-ranking) keeps it; the
    re-ranking then uses the current ``score``.
    """
    passed = passes(criteria, len(dets))
    new = rerank_scores(dets.scores, passed)
    original = [rec.get("detector_score", rec["score"]) for rec in dets.records]
    return dets.to_records(score=new, verified=passed.tolist(), detector_score=original)
