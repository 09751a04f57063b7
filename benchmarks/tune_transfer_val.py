"""FlowVerify+ thresholds tuned on each family's val split and on both together, each applied to
every family's val split, and with ``--test`` also to every family's test split (the transfer
table of docs/verification.md; the demo's stages must exist; ``--families`` for fewer).

    python benchmarks/tune_transfer_val.py [--out demo] [--objective map|accepted@0.95|...] [--test]

One JSON line per (tuned on, applied to): mAP and max precision of the re-ranked results, and
what passing means without re-ranking (``out_of_box``: accepted, the share of them right, the
share of the right ones accepted; :func:`flowverify.evaluate.search.accepted`). Every rule
keeps one instance per image, as FlowVerify+ and the shipped default do.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flowverify.evaluate.search import Objective, coordinate_search, evaluate_criteria
from flowverify.experiments import stages
from flowverify.experiments.config import ExperimentConfig
from flowverify.experiments.runner import _criteria, _out_of_box


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo"))
    parser.add_argument("--objective", default="map", help="what the search maximises")
    parser.add_argument("--test", action="store_true", help="also apply them to the test splits")
    parser.add_argument("--families", nargs="*", default=None)
    args = parser.parse_args()
    objective = Objective.parse(args.objective)
    config = ExperimentConfig.for_preset("small")
    families = args.families or list(config.families)
    splits = ("val", "test") if args.test else ("val",)
    problems = {
        (f, s): stages.demo_problem(config, args.out, f, s) for f in families for s in splits
    }
    val = {f: problems[f, "val"] for f in families}
    grids = config.plus_grids()
    tuned = (
        {"both": coordinate_search(list(val.values()), grids, objective)} if len(val) > 1 else {}
    )
    for family, p in val.items():
        tuned[family] = coordinate_search([p], grids, objective)
    for source, found in tuned.items():
        thr = {k: v for k, v in found["thresholds"].items() if v is not None}
        for (family, split), p in problems.items():
            r = evaluate_criteria(p.evaluator, _criteria(p.tables, thr), p.unique)
            box = _out_of_box(p.evaluator, p.tables, thr)
            row = {
                "objective": objective.label,
                "tuned_on": source,
                "applied_to": f"{family} {split}",
            }
            row.update(map=r.map, max_precision=r.max_precision, thresholds=thr)
            print(json.dumps({**row, "out_of_box": box.__dict__}))


if __name__ == "__main__":
    main()
