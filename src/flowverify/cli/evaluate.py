"""COCO figures, threshold search and ablation: ``evaluate``, ``tune``, ``ablate``."""

from __future__ import annotations

import json
from pathlib import Path

from flowverify.cli.options import add_eval_options, eval_config, floats, load_score_tables
from flowverify.formats.tables import csv_text, markdown_table


def cmd_evaluate(args) -> int:
    from flowverify.evaluate import CocoEvaluator
    from flowverify.formats import load_detections, load_ground_truth

    gt = load_ground_truth(args.gt)
    config = eval_config(args)
    results = []
    for path in args.dets:
        dets = load_detections(path, gt)
        results.append((path, CocoEvaluator(gt, dets, config).evaluate(), len(dets)))
    if args.pr_plot:
        from flowverify.evaluate.pr_plot import plot_pr_curves

        plot_pr_curves([(Path(p).stem, r) for p, r, _ in results], args.pr_plot)
    if args.json:
        objs = [dict(detections=p, **r.to_json(gt.category_names)) for p, r, _ in results]
        print(json.dumps(objs[0] if len(objs) == 1 else objs, indent=2))
    else:
        rows = [[Path(p).name, r.map, r.max_precision, n] for p, r, n in results]
        print(markdown_table(["detections", "mAP", "max precision", "#detections"], rows), end="")
        dropped = results[0][1].dropped
        if dropped:
            print(f"(dropped categories without ground truth: {dropped})")
    return 0


def cmd_tune(args) -> int:
    from flowverify.evaluate import CocoEvaluator
    from flowverify.evaluate.search import Objective, grid_search
    from flowverify.formats import (
        load_detections,
        load_ground_truth,
        write_json_atomic,
        write_text_atomic,
    )

    objective = Objective.parse(args.objective)
    gt = load_ground_truth(args.gt)
    dets = load_detections(args.dets, gt)
    tables, grids = load_score_tables(
        dets, args.score, need_threshold=False, default_grid=args.grid
    )
    config = eval_config(args)
    evaluator = CocoEvaluator(gt, dets, config)
    result = grid_search(evaluator, tables, grids, objective, jobs=args.jobs)
    header = [*result.names, "map", "max_precision", "objective"]
    rows = [[row[k] for k in header] for row in result.rows]
    write_text_atomic(args.csv, csv_text(header, rows))
    best = result.best
    summary = {
        "objective": objective.label,
        "best": {
            "thresholds": {t.name: {"file": t.path, "threshold": best[t.name]} for t in tables},
            "map": best["map"],
            "max_precision": best["max_precision"],
            "objective": best["objective"],
            "rerank_args": [f"--score {t.path}:{best[t.name]:g}" for t in tables],
        },
        "base_detector": {"map": result.base.map, "max_precision": result.base.max_precision},
        "config": {
            "gt": args.gt,
            "dets": args.dets,
            "cat_ids": list(evaluator.cat_ids),
            "iou": config.iou,
            "max_dets": config.max_dets,
            "grid": {t.name: list(g) for t, g in zip(tables, grids, strict=True)},
            "settings": len(result.rows),
        },
    }
    write_json_atomic(args.output, summary, indent=2)
    thr = ", ".join(f"{t.name} > {best[t.name]:g}" for t in tables)
    print(
        f"best {objective.label} = {best['objective']:.4f} at {thr} (mAP {best['map']:.4f}, max precision "
        f"{best['max_precision']:.4f}); base detector mAP {result.base.map:.4f}, max precision "
        f"{result.base.max_precision:.4f}; {len(rows)} settings in {args.csv}"
    )
    return 0


def cmd_ablate(args) -> int:
    from flowverify.evaluate import CocoEvaluator
    from flowverify.evaluate.search import ablation
    from flowverify.formats import load_detections, load_ground_truth, write_text_atomic
    from flowverify.verify import Criterion

    gt = load_ground_truth(args.gt)
    dets = load_detections(args.dets, gt)
    tables, thresholds = load_score_tables(dets, args.score, need_threshold=True)
    criteria = [Criterion(t, th) for t, th in zip(tables, thresholds, strict=True)]
    rows = ablation(CocoEvaluator(gt, dets, eval_config(args)), criteria, jobs=args.jobs)
    header = ["Method", "mAP", "max Precision"]
    body = [[label, r.map, r.max_precision] for label, r in rows]
    md = markdown_table(header, body)
    tests = ", ".join(f"{c.name} > {c.threshold:g}" for c in criteria)
    md = f"Ablation on {Path(args.dets).name}; all tests: {tests}\n\n{md}"
    if args.md:
        write_text_atomic(args.md, md)
    if args.csv:
        write_text_atomic(args.csv, csv_text(header, body))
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
    p.add_argument(
        "--score",
        action="append",
        required=True,
        metavar="FILE[:T1,T2,...]",
        help="a score file and its threshold grid (default --grid); repeat",
    )
    p.add_argument(
        "--grid",
        type=floats,
        default=(0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0),
        help="default thresholds per score (default 0,0.1,...,1)",
    )
    p.add_argument(
        "--objective", default="map", help="map | max_precision | precision@R (default map)"
    )
    add_eval_options(p)
    p.add_argument("--csv", required=True, help="write the full grid here")
    p.add_argument("-o", "--output", required=True, help="write the best setting here (JSON)")
    p.add_argument("--jobs", type=int, default=None, help="processes (default: all cores)")
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser("ablate", help="drop each test in turn (paper appendix table)")
    p.add_argument("gt", help="COCO ground-truth JSON")
    p.add_argument("dets", help="COCO results JSON")
    p.add_argument(
        "--score",
        action="append",
        required=True,
        metavar="FILE:THRESH",
        help="a score file and its threshold; repeat",
    )
    add_eval_options(p)
    p.add_argument("--md", help="write the table as Markdown")
    p.add_argument("--csv", help="write the table as CSV")
    p.add_argument("--jobs", type=int, default=None, help="processes (default: all cores)")
    p.set_defaults(func=cmd_ablate)
