"""COCO figures, threshold search and ablation: ``evaluate``, ``tune``, ``ablate``."""

from __future__ import annotations

import json
import math
from pathlib import Path

from flowverify.cli.options import (
    add_eval_options,
    add_jobs_option,
    add_score_option,
    eval_config,
    floats,
    load_score_tables,
    score_specs,
)
from flowverify.errors import InputError
from flowverify.evaluate import CocoEvaluator
from flowverify.evaluate.pr_plot import plot_pr_curves
from flowverify.evaluate.search import Objective, ablation, ablation_table, accepted, grid_search
from flowverify.formats import load_detections, load_ground_truth
from flowverify.formats.atomic import json_bytes
from flowverify.formats.outputs import check_outputs, write_files
from flowverify.formats.tables import csv_text, markdown_table
from flowverify.rule import Criterion

MAX_SETTINGS = 1_000_000  # tune's grid (the product of the thresholds per score) is listed whole


def cmd_evaluate(args) -> int:
    import numpy as np

    check_outputs(inputs=[args.gt, *args.dets], files=[args.pr_plot])
    gt = load_ground_truth(args.gt)
    config = eval_config(args)
    results, verdicts = [], []
    for path in args.dets:
        dets = load_detections(path, gt)
        evaluator = CocoEvaluator(gt, dets, config)
        results.append((path, evaluator.evaluate(), len(dets)))
        # verdicts: verify's verified.json ("passed") or rerank's output ("verified")
        passed = [r.get("passed", r.get("verified")) for r in dets.records]
        if dets.records and all(isinstance(v, bool) for v in passed):
            verdicts.append(accepted(evaluator, np.array(passed)))
        else:
            verdicts.append(None)
    if args.pr_plot:
        plot_pr_curves([(Path(p).stem, r) for p, r, _ in results], args.pr_plot)
    if args.json:
        objs = [
            dict(detections=p, **r.to_json(gt.category_names))
            | ({"passed": a.__dict__} if a else {})
            for (p, r, _), a in zip(results, verdicts, strict=True)
        ]
        print(json.dumps(objs[0] if len(objs) == 1 else objs, indent=2))
    else:
        header = ["detections", "mAP", "max precision", "#detections"]
        rows = [[Path(p).name, r.map, r.max_precision, n] for p, r, n in results]
        if any(verdicts):  # verified detections: what passing means
            header += ["passed", "right among passed", "right ones passed"]
            for row, a in zip(rows, verdicts, strict=True):
                row += [a.accepted, a.precision, a.recall] if a else ["-"] * 3
        print(markdown_table(header, rows), end="")
        dropped = results[0][1].dropped
        if dropped:
            print(f"(dropped categories without ground truth: {dropped})")
    return 0


def cmd_tune(args) -> int:
    objective = Objective.parse(args.objective)
    specs = score_specs(args.score, need_threshold=False, default_grid=args.grid)
    settings = math.prod(len(set(grid)) for _, grid in specs)
    if settings > MAX_SETTINGS:
        raise InputError(
            f"the grid has {settings} settings, more than {MAX_SETTINGS}: give fewer thresholds"
        )
    inputs = [args.gt, args.dets, *(path for path, _ in specs)]
    check_outputs(inputs=inputs, files=[args.csv, args.output])

    gt = load_ground_truth(args.gt)
    dets = load_detections(args.dets, gt)
    tables, grids = load_score_tables(
        dets, args.score, need_threshold=False, default_grid=args.grid
    )
    evaluator = CocoEvaluator(gt, dets, eval_config(args))
    result = grid_search(evaluator, tables, grids, objective, jobs=args.jobs)
    summary = result.summary(tables, evaluator, {"gt": args.gt, "dets": args.dets})
    # both payloads are built before either file is written: a refusal writes neither
    write_files({args.csv: result.csv(), args.output: json_bytes(summary, indent=2)})
    print(f"{result.line()} in {args.csv}")
    return 0


def cmd_ablate(args) -> int:
    specs = score_specs(args.score, need_threshold=True, infinite=True)
    inputs = [args.gt, args.dets, *(path for path, _ in specs)]
    check_outputs(inputs=inputs, files=[args.md, args.csv])
    gt = load_ground_truth(args.gt)
    dets = load_detections(args.dets, gt)
    tables, thresholds = load_score_tables(dets, args.score, need_threshold=True, infinite=True)
    criteria = [Criterion(t, th) for t, th in zip(tables, thresholds, strict=True)]
    rows = ablation(CocoEvaluator(gt, dets, eval_config(args)), criteria, jobs=args.jobs)
    header, body = ablation_table(rows)
    md = markdown_table(header, body)
    tests = ", ".join(f"{c.name} > {c.threshold:g}" for c in criteria)
    md = f"Ablation on {Path(args.dets).name}; all tests: {tests}\n\n{md}"
    files = {args.md: md, args.csv: csv_text(header, body)}
    write_files({path: text for path, text in files.items() if path})
    print(md, end="")
    return 0


def register(sub) -> None:

    p = sub.add_parser("evaluate", help="COCO mAP and max precision under the paper's protocol")
    p.add_argument("gt", help="COCO ground-truth JSON")
    p.add_argument("dets", nargs="+", help="one or more COCO results JSON files (one row each)")
    add_eval_options(p)
    p.add_argument("--json", action="store_true", help="print JSON with per-class figures")
    p.add_argument("--pr-plot", metavar="FILE", help="write the PR curves as a PNG")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("tune", help="grid search of thresholds on a validation set")
    p.add_argument("gt", help="COCO ground-truth JSON of the validation set")
    p.add_argument("dets", help="COCO results JSON")
    add_score_option(p, "FILE[:T1,T2,...]", "a score file and its threshold grid (default --grid)")
    p.add_argument(
        "--grid",
        type=floats,
        default=(0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0),
        help="default thresholds per score (default 0,0.1,...,1)",
    )
    p.add_argument(
        "--objective",
        default="map",
        help="map | max_precision | precision@R | accepted@P: the share of the right detections "
        "that pass, with at least P of the passing ones right (default map)",
    )
    add_eval_options(p)
    p.add_argument("--csv", required=True, help="write the full grid here")
    p.add_argument("-o", "--output", required=True, help="write the best setting here (JSON)")
    add_jobs_option(p)
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser("ablate", help="drop each test in turn (paper appendix table)")
    p.add_argument("gt", help="COCO ground-truth JSON")
    p.add_argument("dets", help="COCO results JSON")
    add_score_option(p, "FILE:THRESH", "a score file and its threshold (-inf: all pass, inf: none)")
    add_eval_options(p)
    p.add_argument("--md", help="write the table as Markdown")
    p.add_argument("--csv", help="write the table as CSV")
    add_jobs_option(p)
    p.set_defaults(func=cmd_ablate)
