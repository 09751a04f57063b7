"""``paper``: the paper's pass rule (§4.1). A detection passes when one template viewpoint passes
every test with a threshold (strictly above it); the tests run cheapest first and stop once the
verdict is known (:func:`flowverify.rule.decide`). With ``one_per_image``, of one object's
passing detections in an image only the detector's highest-scored stays passing
(:class:`flowverify.rule.OnePerImage`)."""

from __future__ import annotations

from flowverify.rule import OnePerImage, best_first
from flowverify.verify.decisions import DecisionBase, ImageRun, one_instance
from flowverify.verify.verdict import Verdict


class PassRule(DecisionBase):
    name = "paper"
    reads_thresholds = True

    def __init__(self, config, tests) -> None:
        self.thresholds = {t: x for t in tests if (x := config.threshold(t)) is not None}
        self.reads: tuple[str, ...] = ()

    def decide(self, run: ImageRun) -> dict[int, Verdict]:
        """Best-scored first under one instance per image: once an object is accepted in the
        image its other detections are not (score mode verifies and demotes them; verdict mode
        does not verify them at all, their scores stay NaN: the same verdicts). With
        ``run.wanted``, only what that verdict depends on: its object's better boxes."""
        dets, wanted, unique = run.detections, run.wanted, run.one_per_image
        cats, boxes = dets.category_ids, dets.boxes_xywh
        order = best_first(dets.scores) if unique else range(len(cats))
        if wanted is not None and unique:
            same = [j for j in order if cats[j] == cats[wanted]]
            order = same[: same.index(wanted) + 1]
        elif wanted is not None:
            order = [wanted]
        verdicts: dict[int, Verdict] = {}
        first = OnePerImage()
        for i in order:
            cat = int(cats[i])
            holder = first.holder(cat) if unique else None
            taken = holder is not None
            if taken and wanted is not None and i != wanted:
                continue  # (its object is accepted already: only the wanted verdict matters)
            if taken and not run.all_scores:
                verdicts[i] = run.unverified(i)
                if verdicts[i].reasons:  # a bad box says so, as score mode's verdict does
                    continue
            else:
                verdicts[i] = run.verify(i)
            if taken and (verdicts[i].passed or not run.all_scores):
                verdicts[i].passed = False
                verdicts[i].reasons.append(one_instance(cat, boxes[holder]))
            elif verdicts[i].passed and unique:
                first.claim(cat, int(i))
        return verdicts


DECISION = PassRule
