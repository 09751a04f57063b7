"""``absolute-2026``: the probability that a detection is right from its own evidence and the
enrolled gallery only, never from the other boxes the caller passed.

Its combiner (:mod:`flowverify.verify.probability`) reads raw features of the box itself: the
checks' best-viewpoint scores (FRival already compares the object's templates with its
look-alikes' on the same crop: the gallery is the reference) and the detector's score. No
feature is relative to the image's other detections (a combiner with one is refused), so a box
alone in its photo gets the probability it gets among a thousand, and adding or removing boxes
(its own shifted copies included) moves nothing. De-duplication is a separate step: with
``one_per_image``, a second passing box of an object is marked a duplicate of its most
probable one (its probability unchanged), never refused for its evidence.

**Boxes and claims.** A box that covers (nearly) its whole photo, at least :data:`CLAIM_COVER`
of its width and of its height, is a *claim* about the photo ("this photo shows X"): where the
object lies in it is not asked, so it is judged by the claims' combiner, which reads no box-fit
evidence (FFit, FRec, FPrec); every other box by the boxes' combiner.

**The cascade** (``cascade_below``). A check that declares an upper bound
(:class:`flowverify.verify.checks.VerificationCheck` ``upper``; FRival: its score against no
rival, from FSame) need not be scored where, at that bound, the box's probability is still at
most ``cascade_below`` (and the operating point): no score of it could change the verdict, and
the box ranks among the boxes of probability at most ``cascade_below``. Such a box reports that
bound as its probability ("at most"), its bounded checks' scores as their bounds, and the checks'
costly parts (FRival: its rivals' passes) are not run. What is bounded is named in
``Verdict.bounded``. Only the order among boxes below ``cascade_below`` can differ from scoring
everything. Not applied where FRival compares the coarse levels (``rival_refine_top_k`` below
``refine_top_k``: FSame's scores do not bound it there) nor in score mode (every score real).

Settings: ``combiner`` and ``claim_combiner``, "shipped" (``verify/weights/absolute.json`` and
``absolute_claims.json``, which name the data they were fitted on) or combiner files;
``min_probability``, null (each combiner's own operating point) or in [0, 1], for both;
``cascade_below``, in [0, 1] or null (every check scored on every box).
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.schema import real_value, str_value
from flowverify.rule import dedup_ranked
from flowverify.verify.checks import all_checks
from flowverify.verify.decisions import ImageRun
from flowverify.verify.decisions.relative import Relative
from flowverify.verify.probability import (
    SHIPPED_NAME,
    Combiner,
    best_viewpoint_scores,
    feature_source,
)

ABSOLUTE, CLAIMS = "absolute.json", "absolute_claims.json"
CLAIM_COVER = 0.9  # of the photo's width and height: a box this large is a claim about it
BOX_FIT = ("FFit", "FRec", "FPrec")  # what a claim is not asked
CASCADE_BELOW = 0.01  # chosen on the val splits (docs/benchmarks.md, "The rival cascade")


class Absolute(Relative):
    name = "absolute-2026"
    shipped_file = ABSOLUTE
    marks_duplicates = True
    default_conf = MappingProxyType(
        {
            "combiner": SHIPPED_NAME,
            "claim_combiner": SHIPPED_NAME,
            "min_probability": None,
            "cascade_below": CASCADE_BELOW,
        }
    )

    @classmethod
    def validate(cls, conf, path=None) -> None:
        super().validate(conf, path)
        str_value(conf["claim_combiner"], f"{cls.name} 'claim_combiner'", path)
        if conf["cascade_below"] is not None:
            real_value(conf["cascade_below"], "'cascade_below'", path, lo=0.0, hi=1.0)

    @classmethod
    def claim_model(cls, name: str) -> Combiner:
        """The claims' combiner ``name``: "shipped" (``absolute_claims.json``) or a file."""
        if name == SHIPPED_NAME:
            return Combiner.shipped(CLAIMS)
        return cls.model(name)

    @staticmethod
    def second_box(cat: int, holder) -> str:
        where = "x {:.0f}, y {:.0f}, w {:.0f}, h {:.0f}".format(*holder)
        return f"duplicate: object {cat} is accepted at a more probable box ({where})"

    def __init__(self, config, tests) -> None:
        super().__init__(config, tests)
        conf = config.decision_settings()
        claims = self.claim_model(conf["claim_combiner"])
        self.claims = claims.with_operating_point(conf["min_probability"])
        for model in (self.combiner, self.claims):
            if model.relative:
                raise InputError(
                    f"decision {self.name!r} reads no feature relative to the other "
                    f"detections; a combiner reads {list(model.names)}"
                )
        if set(BOX_FIT) & set(self.claims.names):
            raise InputError(f"the claims' combiner reads box fit {list(self.claims.names)}")
        missing = [t for t in self.claims.checks if t not in tests]
        if missing:
            raise InputError(f"decision {self.name!r} reads {missing}, which is not scored")
        self.reads = tuple(dict.fromkeys([*self.combiner.checks, *self.claims.checks]))
        self.cascade_below = None if config.rivals_coarse else conf["cascade_below"]

    @classmethod
    def on_tables(cls, model: Combiner, best, dets, cascade_below=CASCADE_BELOW):
        """``(probability, ranking score)`` as ``verify`` gives them, the cascade applied at
        ``cascade_below`` (None: every check scored): from score files, which hold every real
        score (the rivals refined as far as the object's, as by default)."""
        p, _ = super().on_tables(model, best, dets)
        if cascade_below is not None:
            args = (dets.scores, dets.image_ids, dets.category_ids)
            tables = {t: np.asarray(v, float)[:, None] for t, v in best.items()}
            bounded, p_up = upper_probability(model, tables, *args)
            if bounded:
                limit = min(cascade_below, model.min_probability)
                p = np.where(p_up <= limit, p_up, p)
        return p, dedup_ranked(dets.image_ids, dets.category_ids, p)

    def bounded(self, box_xywh, shape, detector_score: float, scores: Mapping) -> tuple[str, ...]:
        """The checks this box need not score (the cascade, see the module's docstring): those
        with an upper bound that its combiner reads, where at their bounds its probability is
        at most ``cascade_below`` and the operating point; ``scores`` ``{check: [V]}``: the
        scores of its other checks on its viewpoints."""
        if self.cascade_below is None:
            return ()
        model = self.claims if is_claim(box_xywh, shape) else self.combiner
        rows = {t: np.asarray(v, float)[None] for t, v in scores.items()}
        bounded, p_up = upper_probability(model, rows, np.array([detector_score]), [0], [0])
        limit = min(self.cascade_below, model.min_probability)
        return bounded if bounded and p_up[0] <= limit else ()

    def models(self, run: ImageRun) -> list[Combiner]:
        """The claims' combiner for a box over the whole photo, the boxes' for the others."""
        boxes = run.detections.boxes_xywh
        return [self.claims if is_claim(b, run.shape) else self.combiner for b in boxes]

    def reads_for(self, box_xywh, shape) -> tuple[str, ...]:
        """A claim's combiner's checks, or the boxes' (the other's are not computed)."""
        return (self.claims if is_claim(box_xywh, shape) else self.combiner).checks


def upper_probability(model: Combiner, scores: Mapping, detector_scores, image_ids, category_ids):
    """``(bounded checks, [N] probability upper bounds)``: ``model``'s probability with each check
    it reads that declares an upper bound at that bound (computed from ``scores``, ``{check:
    [N x V]}``, each row's viewpoints reduced to their best; a bound's own score, if there, is
    replaced). No checks (and None) where none can be bounded: no bound, its inputs not scored,
    or a feature of it weighs against."""
    checks = all_checks()
    bounded = []
    for name in model.checks:
        check = checks.get(name)
        if check is None or check.upper is None:
            continue
        if not all(r in scores for r in check.upper_reads):
            continue
        pairs = zip(model.names, model.weights, strict=True)
        if any(w < 0 for f, w in pairs if feature_source(f)[0] == name):
            continue
        bounded.append(name)
    if not bounded:
        return (), None
    tables = {t: np.asarray(v, float) for t, v in scores.items()}
    tables.update({t: checks[t].upper(tables) for t in bounded})
    best = best_viewpoint_scores(tables)
    return tuple(bounded), model.score(best, detector_scores, image_ids, category_ids)


def is_claim(box_xywh, shape) -> bool:
    """Whether a box covers its photo (of ``shape``) enough to be a claim about it."""
    h, w = shape[:2]
    return bool(box_xywh[2] >= CLAIM_COVER * w and box_xywh[3] >= CLAIM_COVER * h)


DECISION = Absolute
