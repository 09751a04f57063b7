"""How much of the right detections any FlowVerify+ rule can accept at a given precision.

    python benchmarks/studies/precision_frontier.py [--out demo] [--split val] [--families eth80 synthetic]
        [--detector-score] [--every-instance]

For every rule of a grid over SimObj, FColor, FSame, FRigid, FFeat and FRival (each out of the rule or
at one of a few thresholds), on one split's detector output (the demo's stages must exist): the
share of the passing detections that are right and the share of the right ones that pass
(:func:`flowverify.evaluate.search.accepted`, no re-ranking). Prints, per required precision,
the rule that accepts the most right detections: the ceiling of what the out-of-the-box target
(>= 95 % right, >= 50 % of the right accepted) can reach with these tests.

``--detector-score`` adds the detector's own score to the grid (out of the rule, or above its
50th, 70th, 85th or 95th percentile on the split): whether the detector's confidence and the
tests together reach a precision that the tests alone do not. Every rule keeps one instance per
image (:func:`flowverify.rule.one_per_image`, as the shipped default), unless
``--every-instance``.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np

from flowverify.evaluate.search import accepted
from flowverify.experiments import stages
from flowverify.experiments.config import ExperimentConfig
from flowverify.formats.scores import ScoreTable
from flowverify.rule import Criterion

GRIDS = {
    "SimObj": (None, 0.0, 0.25),
    "FColor": (None, 0.6, 0.7, 0.8),
    "FSame": (None, 0.5, 0.6, 0.7, 0.8, 0.9),
    "FRigid": (None, 0.5, 0.6, 0.7),
    "FFeat": (None, 0.7, 0.8),
    "FRival": (None, 0.5, 0.55, 0.6),
}
PRECISIONS = (0.8, 0.85, 0.9, 0.95)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo"))
    parser.add_argument("--split", default="val")
    parser.add_argument("--families", nargs="*", default=["eth80", "synthetic"])
    parser.add_argument("--detector-score", action="store_true", help="the detector's score too")
    parser.add_argument(
        "--every-instance", action="store_true", help="rules without one instance per image"
    )
    args = parser.parse_args()
    config = ExperimentConfig.for_preset("small")
    print("| family | precision at least | right accepted | accepted | precision | rule |")
    print("|---|---|---|---|---|---|")
    for family in args.families:
        p = stages.demo_problem(config, args.out, family, args.split)
        grids, tables = dict(GRIDS), dict(p.tables)
        if args.detector_score:
            score = np.asarray(p.evaluator.dets.scores, float)
            tables["Detector"] = ScoreTable("Detector", "", score[:, None])
            grids["Detector"] = (None, *np.quantile(score, (0.5, 0.7, 0.85, 0.95)).round(4))
        best: dict[float, tuple] = {}
        for combo in itertools.product(*grids.values()):
            rule = {n: v for n, v in zip(grids, combo, strict=True) if v is not None}
            crit = [Criterion(tables[n], v) for n, v in rule.items()]
            a = accepted(p.evaluator, crit, not args.every_instance)
            for need in PRECISIONS:
                if a.precision is not None and a.precision >= need:
                    if a.recall > best.get(need, (-1.0,))[0]:
                        best[need] = (a.recall, a.accepted, a.precision, rule)
        for need in PRECISIONS:
            if need not in best:
                print(f"| {family} {args.split} | {need:.2f} | none | - | - | - |")
                continue
            recall, n, prec, rule = best[need]
            text = ", ".join(f"{k} > {v:g}" for k, v in rule.items()) or "every detection"
            print(
                f"| {family} {args.split} | {need:.2f} | {recall:.3f} | {n} | {prec:.3f} | {text} |"
            )


if __name__ == "__main__":
    main()
