"""``relative-2026``: the probability that a detection is right, from a logistic combiner of
evidence relative to the rest of its image (:mod:`flowverify.verify.probability`); a detection
passes when it is above the operating point ``min_probability`` (None: the combiner's own). With
``one_per_image``, of one object's passing detections only the most probable stays passing.

Settings: ``combiner``, "shipped" (``verify/weights/probability.json``) or a combiner file;
``min_probability``, null or in [0, 1]."""

from __future__ import annotations

from types import MappingProxyType

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.atomic import read_json
from flowverify.formats.schema import real_value, str_value
from flowverify.rule import OnePerImage, dedup_ranked, duplicates
from flowverify.verify.decisions import DecisionBase, ImageRun, one_instance
from flowverify.verify.probability import (
    SHIPPED,
    SHIPPED_NAME,
    Combiner,
    best_viewpoint_scores,
    evidence_phrase,
    features,
)
from flowverify.verify.verdict import Verdict


class Relative(DecisionBase):
    name = "relative-2026"
    gives_probability = True
    default_conf = MappingProxyType({"combiner": SHIPPED_NAME, "min_probability": None})
    shipped_file = SHIPPED  # verify/weights/: the combiner "shipped" names
    marks_duplicates = False  # whether a box below its object's most probable one is marked

    @classmethod
    def validate(cls, conf, path=None) -> None:
        str_value(conf["combiner"], f"{cls.name} 'combiner'", path)
        if conf["min_probability"] is not None:
            real_value(conf["min_probability"], "'min_probability'", path, lo=0.0, hi=1.0)

    @classmethod
    def model(cls, name: str) -> Combiner:
        """The combiner ``name``: "shipped" (this decision's file) or a combiner file."""
        if name == SHIPPED_NAME:
            return Combiner.shipped(cls.shipped_file)
        return Combiner.from_json(read_json(name), name)

    def __init__(self, config, tests) -> None:
        conf = config.decision_settings()
        model = self.model(conf["combiner"])
        self.combiner = model.with_operating_point(conf["min_probability"])
        missing = [t for t in self.combiner.checks if t not in tests]
        if missing:
            raise InputError(
                f"decision {self.name!r} reads {missing}, which this matcher and its weights do "
                f'not score (they score {list(tests)}): decide by "paper" for them'
            )
        self.thresholds: dict[str, float] = {}
        self.reads = self.combiner.checks

    def models(self, run: ImageRun) -> list[Combiner]:
        """The combiner that judges each detection of the image (here: the one combiner)."""
        return [self.combiner] * len(run.detections)

    @classmethod
    def on_tables(cls, model: Combiner, best, dets) -> tuple[np.ndarray, np.ndarray]:
        """``(probability, ranking score)`` of ``model`` over detections ``dets`` whose
        best-viewpoint scores are ``best`` (``{check: [N]}``, from score files): what ``verify``
        gives them, duplicates ranked after the others where this decision marks them."""
        p = model.score(best, dets.scores, dets.image_ids, dets.category_ids)
        marked = cls.marks_duplicates
        return p, dedup_ranked(dets.image_ids, dets.category_ids, p) if marked else p

    @staticmethod
    def second_box(cat: int, holder) -> str:
        """Why a passing box is not accepted beside its object's most probable one."""
        return one_instance(cat, holder, "more probable")

    def decide(self, run: ImageRun) -> dict[int, Verdict]:
        """Every detection scored (its features compare it with the rest of the image), the
        probability of each, passed above the operating point, one instance per image by
        probability (ties: the detector's score)."""
        dets = run.detections
        cats, boxes, scores = dets.category_ids, dets.boxes_xywh, dets.scores
        verdicts = [run.verify(i) for i in range(len(dets))]
        width = run.width
        tables = {
            t: np.array([(v.scores[t] + [np.nan] * width)[:width] for v in verdicts])
            for t in self.reads
        }
        best = best_viewpoint_scores(tables)
        models = self.models(run)
        p, terms = np.zeros(len(dets)), [np.zeros(0)] * len(dets)
        for model in {id(m): m for m in models}.values():
            rows = [i for i, m in enumerate(models) if m is model]
            x = features(
                model.names,
                {t: v[rows] for t, v in best.items()},
                scores[rows],
                [dets.image_ids[i] for i in rows],
                cats[rows],
            )
            p[rows] = model.probability(x)
            for i, t in zip(rows, model.contributions(x), strict=True):
                terms[i] = t
        verified = np.array([v.verified for v in verdicts], bool)
        # de-duplication (absolute-2026): the object's most probable verified box leads
        dup = duplicates(dets.image_ids, cats, np.where(verified, p, -np.inf))
        first = OnePerImage()
        for i in np.lexsort((-scores, -p)):
            v = verdicts[i]
            v.probability = float(p[i]) if v.verified else 0.0
            if not v.verified:
                continue
            model = models[i]
            lead = tables[model.checks[0]][i] if model.checks else np.zeros(1)
            v.best_viewpoint = int(np.nanargmax(lead)) if np.isfinite(lead).any() else 0
            v.passed = bool(p[i] > model.min_probability)
            if not v.passed:
                at_most = "at most " if v.bounded else ""  # (the cascade: bounds, not scores)
                why = f"probability {at_most}{p[i]:.3f} <= {model.min_probability:g}"
                if np.isfinite(terms[i]).any():  # its weakest evidence, named
                    weakest = model.names[int(np.nanargmin(terms[i]))]
                    why += f": {evidence_phrase(weakest)} ({weakest})"
                if v.bounded:
                    why += f"; {', '.join(v.bounded)} not scored: no score of it could lift this"
                v.reasons = [why, *v.reasons]
            if self.marks_duplicates and run.one_per_image and dup[i]:
                v.duplicate = True
            if v.passed and run.one_per_image and not first.claim(int(cats[i]), int(i)):
                v.passed = False
                holder = boxes[first.holder(int(cats[i]))]
                v.reasons.append(self.second_box(int(cats[i]), holder))
        return dict(enumerate(verdicts))


DECISION = Relative
