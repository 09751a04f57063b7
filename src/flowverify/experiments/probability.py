"""The verification probability in the experiment: the combiner fitted on one val split (the
images of one kind of shift held out of every choice), the operating point chosen there, and
both measured on every test split, shifted and unshifted ("chosen on -> measured on").

Nothing here is chosen on a test split. The held-out shift (``HELD_OUT``: a scene shift, so a
whole image has it or not) is left out of the fit and the operating point, and measured on its
own on every shifted test split.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowverify.evaluate import CocoEvaluator
from flowverify.evaluate.search import Accepted, accepted
from flowverify.experiments.results import MethodRow
from flowverify.formats.coco import Detections
from flowverify.rule import one_per_image, rerank_scores
from flowverify.verify.decisions.absolute import Absolute
from flowverify.verify.decisions.relative import Relative
from flowverify.verify.probability import Combiner, best_viewpoint_scores, features, fit

HELD_OUT = "motion_blur"  # the kind of shift kept out of every choice
# the operating point: a calibrated probability's own meaning, more likely right than wrong (a
# precision target chosen on val, 95 %, is out of reach on the shifted eth80 val split, whose
# best-ranked detections are 80-90 % right: it would accept nothing)
OPERATING_POINT = 0.5


@dataclass
class Evidence:
    """One split's detections with what the combiner reads and what they are."""

    label: str
    evaluator: CocoEvaluator
    best: dict[str, np.ndarray]  # {check: [N] best-viewpoint score}
    held: np.ndarray  # [N] bool: on an image with the held-out shift

    @property
    def dets(self) -> Detections:
        return self.evaluator.dets

    def x(self, names) -> np.ndarray:
        d = self.dets
        return features(names, self.best, d.scores, d.image_ids, d.category_ids)


def evidence(label: str, evaluator: CocoEvaluator, tables: dict) -> Evidence:
    """A split's :class:`Evidence` from its evaluator and FlowVerify's score tables."""
    gt = evaluator.gt
    held_images = {
        gt.ann_image_ids[j]
        for j, ann in enumerate(gt.dataset["annotations"])
        if HELD_OUT in ann.get("shifts", {})
    }
    held = np.array([i in held_images for i in evaluator.dets.image_ids], dtype=bool)
    best = best_viewpoint_scores({n: t.values for n, t in tables.items()})
    return Evidence(label, evaluator, best, held)


def labels(ev: CocoEvaluator) -> tuple[np.ndarray, np.ndarray]:
    """``(right, known)``: matched to an object under the detector's ranking, and not ignored."""
    flags = ev.match()
    right = flags.tp & flags.evaluated
    return right, flags.evaluated & ~flags.ignored


def accepted_by(ev: Evidence, p: np.ndarray, min_probability: float, mask=None) -> Accepted:
    """What passes at ``min_probability`` (one instance per image, by probability), among the
    detections of ``mask`` (all when None)."""
    d = ev.dets
    return accepted_among(
        ev, one_per_image(p > min_probability, d.image_ids, d.category_ids, p), mask
    )


def accepted_among(ev: Evidence, passed: np.ndarray, mask=None) -> Accepted:
    """:class:`Accepted` of the verdicts ``passed`` among the detections of ``mask``."""
    if mask is None:
        return accepted(ev.evaluator, passed)
    right = labels(ev.evaluator)[0]
    n, hits = int((passed & mask).sum()), int((passed & mask & right).sum())
    total = int((right & mask).sum())
    return Accepted(n, hits / n if n else None, hits / total if total else None)


def choose(names, source: Evidence, l2: float = 1.0) -> Combiner:
    """The combiner of ``names`` fitted on ``source`` (a val split) without its held-out images,
    at the operating point :data:`OPERATING_POINT`."""
    right, known = labels(source.evaluator)
    use = known & ~source.held
    fitted_on = {
        "split": source.label,
        "detections": int(use.sum()),
        "right": int((right & use).sum()),
        "held_out_shift": HELD_OUT,
        "l2": l2,
    }
    x = source.x(names)
    return fit(
        names, x[use], right[use], l2=l2, fitted_on=fitted_on, min_probability=OPERATING_POINT
    )


@dataclass(frozen=True)
class ProbabilityRow:
    """A combiner chosen on one val split, measured on one test split (or its held-out shift)."""

    chosen_on: str
    measured_on: str
    map: float | None  # ranked by probability (None on a subset of images)
    max_precision: float | None
    base_map: float | None
    rule_map: float | None  # the shipped pass rule's re-ranking, for comparison
    accepted: Accepted  # at the operating point
    rule_accepted: Accepted | None
    ece: float | None  # expected calibration error (10 bins) of the probability


def calibration_error(p: np.ndarray, right: np.ndarray, bins: int = 10) -> float | None:
    """Expected calibration error: the mean over equal-width bins of |mean p - share right|,
    weighted by the bin's share of detections."""
    if not len(p):
        return None
    edges = np.minimum((p * bins).astype(int), bins - 1)
    err = 0.0
    for b in range(bins):
        sel = edges == b
        if sel.any():
            err += sel.mean() * abs(p[sel].mean() - right[sel].mean())
    return float(err)


def measure(model: Combiner, target: Evidence, rule=None, held_only: bool = False):
    """:class:`ProbabilityRow` of ``model`` on ``target``: mAP ranked by probability, what is
    accepted at its operating point, its calibration; ``rule``: ``(passed [N], re-ranked
    scores [N])`` of the shipped pass rule on the same detections; ``held_only``: on the images
    with the held-out shift alone (accepted shares and calibration; no AP)."""
    p = model.probability(target.x(model.names))
    right, known = labels(target.evaluator)
    mask = target.held if held_only else None
    use = known & (mask if mask is not None else True)
    ranked = None if held_only else target.evaluator.evaluate(p)
    base = None if held_only else target.evaluator.evaluate()
    rule_map = rule_acc = None
    if rule is not None:
        passed, reranked = rule
        rule_map = None if held_only else target.evaluator.evaluate(reranked).map
        rule_acc = accepted_among(target, passed, mask)
    return ProbabilityRow(
        chosen_on=model.fitted_on.get("split", ""),
        measured_on=target.label + (f" ({HELD_OUT} only)" if held_only else ""),
        map=None if ranked is None else ranked.map,
        max_precision=None if ranked is None else ranked.max_precision,
        base_map=None if base is None else base.map,
        rule_map=rule_map,
        accepted=accepted_by(target, p, model.min_probability, mask),
        rule_accepted=rule_acc,
        ece=calibration_error(p[use], right[use]),
    )


def shipped_rows(evaluator: CocoEvaluator, tables: dict, passed_rule: np.ndarray, seconds: float):
    """Table 1's rows of what ships, on one test split's FlowVerify score tables: the shipped
    pass rule (``passed_rule``, its verdicts) and each decision that gives a probability, with
    its shipped combiner (``absolute-2026`` ranking a duplicate after the others), as
    ``verify`` ranks its results."""
    d = evaluator.dets
    rank = rerank_scores(d.scores, passed_rule)
    r = evaluator.evaluate(rank)
    rows = {"FlowVerify+, the shipped pass rule": MethodRow(r.map, r.max_precision, None, seconds)}
    best = best_viewpoint_scores({n: t.values for n, t in tables.items()})
    for decision in (Relative, Absolute):
        model = decision.model("shipped")
        if not set(model.checks) <= set(best):
            continue
        _, rank = decision.on_tables(model, best, d)
        r = evaluator.evaluate(rank)
        rows[f"FlowVerify+, {decision.name}"] = MethodRow(r.map, r.max_precision, None, seconds)
    return rows
