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
from flowverify.rule import OnePerImage
from flowverify.verify.decisions import DecisionBase, ImageRun, one_instance
from flowverify.verify.probability import (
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

    @classmethod
    def validate(cls, conf, path=None) -> None:
        str_value(conf["combiner"], "relative-2026 'combiner'", path)
        if conf["min_probability"] is not None:
            real_value(conf["min_probability"], "'min_probability'", path, lo=0.0, hi=1.0)

    def __init__(self, config, tests) -> None:
        conf = config.decision_settings()
        name = conf["combiner"]
        model = (
            Combiner.shipped()
            if name == SHIPPED_NAME
            else Combiner.from_json(read_json(name), name)
        )
        self.combiner = model.with_operating_point(conf["min_probability"])
        missing = [t for t in self.combiner.checks if t not in tests]
        if missing:
            raise InputError(
                f"decision {self.name!r} reads {missing}, which this matcher and its weights do "
                f'not score (they score {list(tests)}): decide by "paper" for them'
            )
        self.thresholds: dict[str, float] = {}
        self.reads = self.combiner.checks

    def decide(self, run: ImageRun) -> dict[int, Verdict]:
        """Every detection scored (its features compare it with the rest of the image), the
        probability of each, passed above the operating point, one instance per image by
        probability (ties: the detector's score)."""
        dets, model = run.detections, self.combiner
        cats, boxes, scores = dets.category_ids, dets.boxes_xywh, dets.scores
        verdicts = [run.verify(i) for i in range(len(dets))]
        width = run.width
        tables = {
            t: np.array([(v.scores[t] + [np.nan] * width)[:width] for v in verdicts])
            for t in model.checks
        }
        best = best_viewpoint_scores(tables)
        x = features(model.names, best, scores, dets.image_ids, cats)
        p, terms = model.probability(x), model.contributions(x)
        first = OnePerImage()
        for i in np.lexsort((-scores, -p)):
            v = verdicts[i]
            v.probability = float(p[i]) if v.verified else 0.0
            if not v.verified:
                continue
            lead = tables[model.checks[0]][i] if model.checks else np.zeros(1)
            v.best_viewpoint = int(np.nanargmax(lead)) if np.isfinite(lead).any() else 0
            v.passed = bool(p[i] > model.min_probability)
            if not v.passed:
                why = f"probability {p[i]:.3f} <= {model.min_probability:g}"
                if np.isfinite(terms[i]).any():  # its weakest evidence, named
                    weakest = model.names[int(np.nanargmin(terms[i]))]
                    why += f": {evidence_phrase(weakest)} ({weakest})"
                v.reasons = [why, *v.reasons]
            elif run.one_per_image and not first.claim(int(cats[i]), int(i)):
                v.passed = False
                holder = boxes[first.holder(int(cats[i]))]
                v.reasons.append(one_instance(int(cats[i]), holder, "more probable"))
        return dict(enumerate(verdicts))


DECISION = Relative
