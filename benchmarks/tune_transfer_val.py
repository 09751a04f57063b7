"""FlowVerify+ thresholds tuned on each family's val split and on both together, each applied to
every family's val split (the transfer table of the README; the demo's stages must exist).

    python benchmarks/tune_transfer_val.py [--out demo] [--objective map|accepted@0.95|...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flowverify.evaluate import CocoEvaluator
from flowverify.evaluate.search import Objective, Problem, coordinate_search, evaluate_criteria
from flowverify.experiments import stages
from flowverify.experiments.config import ExperimentConfig
from flowverify.experiments.runner import _criteria, _out_of_box


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo"))
    parser.add_argument("--objective", default="map", help="what the search maximises")
    args = parser.parse_args()
    objective = Objective.parse(args.objective)
    config = ExperimentConfig.for_preset("small")
    problems = {}
    for family in config.families:
        bench = args.out / "bench" / f"{family}-small"
        objects = stages.load_split_objects(bench, "val")
        folder = args.out / family / "val"
        d = stages.detect_split(config, bench, "val", folder, objects)
        v = stages.verify_split(
            config, family, "val", "flowmatchnet", objects, d.dets, bench, folder / "flowmatchnet"
        )
        problems[family] = Problem(CocoEvaluator(d.gt, d.dets), v.tables)
    grids = config.plus_grids()
    tuned = {"both": coordinate_search(list(problems.values()), grids, objective)}
    for family, p in problems.items():
        tuned[family] = coordinate_search([p], grids, objective)
    for source, found in tuned.items():
        thr = {k: v for k, v in found["thresholds"].items() if v is not None}
        for target, p in problems.items():
            r = evaluate_criteria(p.evaluator, _criteria(p.tables, thr))
            box = _out_of_box(p.evaluator, p.tables, thr)
            row = {"objective": objective.label, "tuned_on": source, "val_of": target, "map": r.map}
            row.update(max_precision=r.max_precision, thresholds=thr, out_of_box=box.__dict__)
            print(json.dumps(row))


if __name__ == "__main__":
    main()
