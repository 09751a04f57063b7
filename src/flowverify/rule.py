"""The pass rule, one instance per image and re-ranking: the bottom layer that the verifier, the
evaluation, certification and the service share (paper §4.1, last paragraphs).

**Deciding one detection** (:func:`decide`). A detection passes when one template viewpoint
passes every check (score strictly above its threshold). Each :class:`Check` scores a list of
viewpoints at once and has a cost rank.

* *Score mode* (``all_scores=True``): every check scores every viewpoint. Best viewpoint: the
  first passing one by index, else the one whose worst margin (score - threshold) is largest.
* *Verdict mode*: ``batch`` checks (cheap, vectorised over viewpoints) run first in cost order,
  each over every viewpoint still alive, dropping the viewpoints it fails; then the viewpoints
  left are visited in ``order`` and the other checks run one viewpoint at a time in cost order,
  skipping a viewpoint at its first failing check and stopping at the first viewpoint that
  passes them all. Best viewpoint: that one, else the one that got furthest (ties: the lowest
  index). Scores never computed are NaN.

Both modes give the same ``passed`` as long as a check's score of a viewpoint does not depend
on which other viewpoints it is asked about together (the checks' contract).

**Score tables** (:func:`passes`, :func:`rerank`): the same rule over score files, a
:class:`Criterion` per test; all passing detections rank above all failing ones, detector-score
order within each group; nothing is removed.

*One instance per image* (beyond the paper; :class:`OnePerImage`, ``one_per_image`` in the
verify settings, on in the shipped default): the objects are instances, "my mug", and one
physical object is in one place, so of one object's passing detections in one image only the
detector's highest-scored stays passing; the others rank with the failing ones. The verifier
(which can then skip verifying the others) and :func:`one_per_image` (over score tables) both
use :class:`OnePerImage`.

The re-ranked ``score`` written out is the dense rank of (passed, detector score) divided by
the number of distinct ranks, in (0, 1]: it orders detections exactly as the rule says, keeps
ties tied (so COCO evaluation breaks them as it would have), and cannot lose precision the way
adding an offset to float scores can. The detector's score stays in ``detector_score``.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.coco import Detections
from flowverify.formats.scores import ScoreTable


@dataclass(frozen=True)
class Check:
    """One test: ``score(viewpoints [k] int) -> [k] float``; passes when above ``threshold``."""

    name: str
    threshold: float
    cost: int  # rank: cheaper checks run first
    score: Callable[[np.ndarray], np.ndarray]
    batch: bool = True  # verdict mode scores all alive viewpoints in one call


@dataclass
class Decision:
    """``scores {check: [V] float}`` (NaN: not computed), the verdict, the best viewpoint, and
    the names of the checks the best viewpoint fails (those computed)."""

    scores: dict[str, np.ndarray]
    passed: bool
    best: int
    failed: list[str]


def decide(
    checks: Sequence[Check],
    viewpoints: int,
    order: Sequence[int] | Callable[[], Sequence[int]] | None = None,
    all_scores: bool = False,
) -> Decision:
    """Apply the pass rule over ``viewpoints`` viewpoints (see the module docs); ``order`` (or a
    function giving it, called only if some viewpoint survives the batch checks) is the order
    in which verdict mode visits viewpoints (default: by index)."""
    names = [c.name for c in checks]
    if len(set(names)) != len(names):
        raise ValueError(f"check names must be unique, got {names}")
    ranked = sorted(checks, key=lambda c: (not c.batch, c.cost))
    scores = {c.name: np.full(viewpoints, np.nan) for c in checks}
    if viewpoints == 0:
        return Decision(scores, False, -1, [])
    if all_scores:
        every = np.arange(viewpoints)
        for c in ranked:
            scores[c.name][:] = c.score(every)
        margins = np.stack([scores[c.name] - c.threshold for c in checks] or [every * 0.0], 1)
        passing = (margins > 0).all(1)
        best = int(np.flatnonzero(passing)[0]) if passing.any() else int(np.argmax(margins.min(1)))
        return Decision(scores, bool(passing.any()), best, _failed(checks, scores, best))
    alive = np.arange(viewpoints)
    reached = np.zeros(viewpoints, int)  # checks passed so far, per viewpoint
    for c in (c for c in ranked if c.batch):
        if not len(alive):
            break
        s = np.asarray(c.score(alive), dtype=np.float64)
        scores[c.name][alive] = s
        alive = alive[s > c.threshold]
        reached[alive] += 1
    if len(alive) and order is not None:
        visit = np.asarray(order() if callable(order) else order, dtype=int)
        if sorted(visit.tolist()) != list(range(viewpoints)):
            raise ValueError(f"order must be a permutation of the {viewpoints} viewpoints")
        position = np.empty(viewpoints, int)
        position[visit] = np.arange(viewpoints)
        alive = alive[np.argsort(position[alive], kind="stable")]
    lazy = [c for c in ranked if not c.batch]
    for i in alive:
        for c in lazy:
            s = float(np.asarray(c.score(np.array([i])))[0])
            scores[c.name][i] = s
            if not s > c.threshold:
                break
            reached[i] += 1
        else:
            return Decision(scores, True, int(i), [])
    best = int(np.argmax(reached))  # the furthest; ties: the lowest index
    return Decision(scores, False, best, _failed(checks, scores, best))


def _failed(checks: Sequence[Check], scores: dict[str, np.ndarray], best: int) -> list[str]:
    return [c.name for c in checks if scores[c.name][best] <= c.threshold]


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


def best_first(scores) -> np.ndarray:
    """Indices by descending ``scores`` (ties: input order): the order one instance per image
    visits detections in."""
    return np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")


class OnePerImage:
    """One instance per image, the one implementation: visiting detections :func:`best_first`,
    the first passing detection of each key (image, object) claims it; a later one of the same
    key is not accepted (:meth:`holder` names the box that holds it)."""

    def __init__(self) -> None:
        self._holders: dict[Hashable, int] = {}

    def holder(self, key: Hashable) -> int | None:
        """The detection that holds ``key``, if one does."""
        return self._holders.get(key)

    def claim(self, key: Hashable, i: int) -> bool:
        """Detection ``i`` passed: it holds ``key`` unless another holds it already."""
        if key in self._holders:
            return False
        self._holders[key] = i
        return True


def one_per_image(passed: np.ndarray, image_ids, category_ids, scores: np.ndarray) -> np.ndarray:
    """``passed`` with, of each (image, object)'s passing detections, only the one of the highest
    ``scores`` kept (ties: the first in input order); ``[N] bool``."""
    passed = np.asarray(passed, dtype=bool)
    keep = np.zeros(len(passed), dtype=bool)
    first = OnePerImage()
    for i in best_first(scores):
        if passed[i] and first.claim((image_ids[i], int(category_ids[i])), int(i)):
            keep[i] = True
    return keep


DUPLICATE_RANK = 0.01  # a duplicate ranks by its probability times this: after the others


def duplicates(image_ids, category_ids, scores: np.ndarray) -> np.ndarray:
    """``[N] bool``: not the highest-``scores`` detection of its object in its image (ties: the
    first in input order); what de-duplication marks."""
    return ~one_per_image(np.ones(len(scores), bool), image_ids, category_ids, scores)


def duplicate_ranked(p: np.ndarray, duplicate: np.ndarray) -> np.ndarray:
    """The ranking score of probabilities ``p``: a ``duplicate``'s times :data:`DUPLICATE_RANK`."""
    p = np.asarray(p, dtype=np.float64)
    return np.where(np.asarray(duplicate, dtype=bool), p * DUPLICATE_RANK, p)


def dedup_ranked(image_ids, category_ids, p: np.ndarray) -> np.ndarray:
    """``p`` ranked with every duplicate (:func:`duplicates`) after the others."""
    return duplicate_ranked(p, duplicates(image_ids, category_ids, np.asarray(p, np.float64)))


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
