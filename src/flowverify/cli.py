"""The ``flowverify`` command: parses arguments and calls the library. Nothing else lives here.

Bad input prints one line, ``flowverify: error: <file>: <entry>: <problem>``, and exits with 2.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from pathlib import Path

from flowverify.errors import InputError

EXIT_BAD_INPUT = 2


def _cat_ids(text: str) -> tuple[int, ...]:
    try:
        ids = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--cat-ids must be comma-separated integers, got {text!r}"
        ) from None
    if not ids:
        raise argparse.ArgumentTypeError("--cat-ids is empty")
    return ids


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None


def _split_spec(spec: str) -> tuple[str, str | None]:
    """'path/to/FILE.json:0.9' -> ('path/to/FILE.json', '0.9'); the last colon separates."""
    path, sep, rest = spec.rpartition(":")
    if not sep or not path:
        return spec, None
    return path, rest


def _add_eval_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cat-ids",
        type=_cat_ids,
        default=None,
        help="categories to evaluate, e.g. 1004,1005 (default: all with ground truth)",
    )
    p.add_argument(
        "--iou", type=float, default=0.5, help="IoU threshold for a true positive (default 0.5)"
    )
    p.add_argument(
        "--max-dets",
        type=int,
        default=100,
        help="detections kept per image and category (default 100)",
    )


def _eval_config(args):
    from flowverify.evaluate import EvalConfig

    return EvalConfig(iou=args.iou, max_dets=args.max_dets, cat_ids=args.cat_ids)


def _load_tables(dets, specs: list[str], need_threshold: bool, default_grid=None):
    """Score files with their threshold (rerank, ablate) or threshold grid (tune)."""
    from flowverify.formats import load_scores

    tables, thresholds = [], []
    for spec in specs:
        path, rest = _split_spec(spec)
        if rest is None and need_threshold:
            raise InputError(f"--score needs FILE:THRESHOLD, got {spec!r}")
        try:
            values = _floats(rest) if rest is not None else default_grid
        except argparse.ArgumentTypeError as exc:
            raise InputError(f"--score {spec!r}: {exc}") from None
        if need_threshold and len(values) != 1:
            raise InputError(f"--score {spec!r}: give exactly one threshold")
        tables.append(load_scores(path, dets))
        thresholds.append(values[0] if need_threshold else values)
    names = [t.name for t in tables]
    if len(set(names)) != len(names):
        raise InputError(
            f"score files need distinct file names (their stem names the test), got {names}"
        )
    return tables, thresholds


def _default_data() -> str:
    from flowverify.bench.family import shared_data_dir

    return shared_data_dir()


def _markdown_table(header: list[str], rows: list[list]) -> str:
    def fmt(v):
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _csv_text(header: list[str], rows: list[list]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buf.getvalue()


def cmd_evaluate(args) -> int:
    from flowverify.evaluate import CocoEvaluator
    from flowverify.formats import load_detections, load_ground_truth

    gt = load_ground_truth(args.gt)
    config = _eval_config(args)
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
        print(_markdown_table(["detections", "mAP", "max precision", "#detections"], rows), end="")
        dropped = results[0][1].dropped
        if dropped:
            print(f"(dropped categories without ground truth: {dropped})")
    return 0


def cmd_simobj(args) -> int:
    import numpy as np

    from flowverify.formats import load_detections, write_scores
    from flowverify.verify import SimObjConfig, simobj_scores

    if args.viewpoints < 1:
        raise InputError(f"--viewpoints must be >= 1, got {args.viewpoints}")
    dets = load_detections(args.dets)
    values = simobj_scores(dets, SimObjConfig(iou=args.iou, isolated=args.isolated))
    write_scores(args.output, dets, np.repeat(values[:, None], args.viewpoints, axis=1))
    print(f"wrote SimObj for {len(dets)} detections to {args.output}")
    return 0


def cmd_rerank(args) -> int:
    from flowverify.formats import load_detections, write_json_atomic
    from flowverify.verify import Criterion, rerank

    dets = load_detections(args.dets)
    tables, thresholds = _load_tables(dets, args.score, need_threshold=True)
    records = rerank(dets, [Criterion(t, th) for t, th in zip(tables, thresholds, strict=True)])
    write_json_atomic(args.output, records)
    n_pass = sum(1 for r in records if r["verified"])
    print(f"{n_pass} of {len(records)} detections pass; wrote {args.output}")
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
    tables, grids = _load_tables(dets, args.score, need_threshold=False, default_grid=args.grid)
    config = _eval_config(args)
    evaluator = CocoEvaluator(gt, dets, config)
    result = grid_search(evaluator, tables, grids, objective, jobs=args.jobs)
    header = [*result.names, "map", "max_precision", "objective"]
    rows = [[row[k] for k in header] for row in result.rows]
    write_text_atomic(args.csv, _csv_text(header, rows))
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
    tables, thresholds = _load_tables(dets, args.score, need_threshold=True)
    criteria = [Criterion(t, th) for t, th in zip(tables, thresholds, strict=True)]
    rows = ablation(CocoEvaluator(gt, dets, _eval_config(args)), criteria, jobs=args.jobs)
    header = ["Method", "mAP", "max Precision"]
    body = [[label, r.map, r.max_precision] for label, r in rows]
    md = _markdown_table(header, body)
    tests = ", ".join(f"{c.name} > {c.threshold:g}" for c in criteria)
    md = f"Ablation on {Path(args.dets).name}; all tests: {tests}\n\n{md}"
    if args.md:
        write_text_atomic(args.md, md)
    if args.csv:
        write_text_atomic(args.csv, _csv_text(header, body))
    print(md, end="")
    return 0


def cmd_calibrate(args) -> int:
    from flowverify.certify.confidence import plot_reliability
    from flowverify.certify.rule import DEFAULT_CUTS, AcceptanceFamily
    from flowverify.certify.workflow import calibrate_files, prepare
    from flowverify.formats import load_detections, load_ground_truth, write_json_atomic
    from flowverify.verify import Criterion

    gt = load_ground_truth(args.gt)
    dets = load_detections(args.dets, gt)
    tables, thresholds = _load_tables(dets, args.score or [], need_threshold=True)
    criteria = [Criterion(t, th) for t, th in zip(tables, thresholds, strict=True)]
    family = AcceptanceFamily(
        tuple(sorted(args.cuts, reverse=True)) if args.cuts else DEFAULT_CUTS, args.max_per_image
    )
    data = prepare(gt, dets, criteria, _eval_config(args))
    cert, out = calibrate_files(
        data, family, args.target_precision, args.delta, args.bound, args.starts, args.seed
    )
    out["config"] = {"gt": args.gt, "dets": args.dets, "iou": args.iou, "max_dets": args.max_dets}
    write_json_atomic(args.output, out, indent=2)
    if args.reliability_plot:
        rel = {"ece": out["p_correct"]["calibration_ece"], "bins": out["p_correct"]["reliability"]}
        plot_reliability(
            rel,
            args.reliability_plot,
            title=f"p_correct on {Path(args.dets).name} (calibration split)",
        )
    print(cert.text)
    print(
        f"p_correct: expected calibration error {out['p_correct']['calibration_ece']:.4f} on the calibration split"
    )
    print(f"wrote {args.output}")
    return 0


def cmd_apply(args) -> int:
    from flowverify.certify.workflow import apply_thresholds
    from flowverify.formats import load_detections, load_scores, write_json_atomic
    from flowverify.formats.atomic import read_json

    thresholds = read_json(args.thresholds)
    if not isinstance(thresholds, dict) or "criteria" not in thresholds:
        raise InputError("not a thresholds file written by 'flowverify calibrate'", args.thresholds)
    dets = load_detections(args.dets)
    tables = {}
    for path in args.score or []:
        table = load_scores(path, dets)
        tables[table.name] = table
    records = apply_thresholds(thresholds, dets, tables, args.thresholds)
    write_json_atomic(args.output, records)
    n_acc = sum(r["accepted"] for r in records)
    if not thresholds.get("certified"):
        print(
            f"warning: {args.thresholds} certifies nothing; no detection is accepted",
            file=sys.stderr,
        )
    print(f"{n_acc} of {len(records)} detections accepted; wrote {args.output}")
    return 0


def cmd_train_flow(args) -> int:
    from flowverify.match.training.loop import TrainConfig, train

    config = TrainConfig(
        stage=args.stage,
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
        encoder=args.encoder,
        context=args.context,
        init=args.init,
        mix_stage1=args.mix_stage1,
        max_azimuth=args.max_azimuth,
    )
    data = Path(args.data)
    if args.stage == 1:
        from flowverify.match.training.stage1_data import Stage1Pairs

        pairs = {
            s: Stage1Pairs(str(data / "coco128"), str(data / "bsds500"), s, args.seed)
            for s in ("train", "val")
        }
    else:
        from flowverify.bench.synthetic import SyntheticPairs

        pairs = {
            "train": SyntheticPairs(data, "train", args.seed, max_azimuth=args.max_azimuth),
            "val": SyntheticPairs(data, "val", args.seed),
        }
        if args.mix_stage1 > 0:
            from flowverify.match.training.mix import MixedPairs
            from flowverify.match.training.stage1_data import Stage1Pairs

            real = Stage1Pairs(str(data / "coco128"), str(data / "bsds500"), "train", args.seed)
            pairs["train"] = MixedPairs(pairs["train"], real, args.mix_stage1, args.seed)
    figures = train(config, args.out, pairs["train"], pairs["val"], stop_after=args.stop_after)
    print(json.dumps({"run": args.out, "val": figures}))
    return 0


def cmd_export_flow(args) -> int:
    from flowverify.match.training.export import export_weights

    print(f"wrote {export_weights(args.checkpoint, args.output)}")
    return 0


def cmd_flow_eval(args) -> int:
    from flowverify.formats import write_json_atomic
    from flowverify.match.api import FlowMatchNet
    from flowverify.match.flow_eval import AZIMUTH_BINS, AZIMUTH_TARGET, BINS, evaluate_flow

    data = Path(args.data)
    if args.source == "synthetic":
        from flowverify.bench.synthetic import SyntheticPairs

        pairs, key, bins, what = (
            SyntheticPairs(data, args.split, seed=args.seed),
            "azimuth_diff",
            AZIMUTH_BINS,
            "azimuth difference",
        )
        extra = (AZIMUTH_TARGET,)
        title = f"built-in benchmark, synthetic family, {args.split} objects (3-D viewpoint change)"
    else:
        from flowverify.match.training.stage1_data import Stage1Pairs

        if args.split != "test":
            raise InputError(
                "--split applies to --source synthetic; stage-1 pairs are always its val pairs"
            )
        pairs = Stage1Pairs(str(data / "coco128"), str(data / "bsds500"), "val", seed=args.seed)
        key, bins, what, extra = "rotation_deg", BINS, "in-plane rotation", ()
        title = "stage-1 validation pairs (real photos, random homographies)"
    net = FlowMatchNet.from_pretrained(args.weights, threads=args.threads)
    table = evaluate_flow(net, pairs, args.pairs, key, bins, extra)
    methods = ("flowmatchnet", "sift_homography", "identity")
    names = list(table["flowmatchnet"])
    print(f"{title}, {args.pairs} pairs, 256-px crops")
    for metric in ("pck5", "pck3", "pck1", "epe"):
        rows = [[m] + [table[m][b].get(metric, float("nan")) for b in names] for m in methods]
        print(f"\n{metric.upper()} by {what}")
        print(
            _markdown_table(
                ["method"] + [f"{b} (n={table['identity'][b]['pairs']})" for b in names], rows
            ),
            end="",
        )
    print(
        f"\nSIFT + homography failed (fewer than 4 matches) on {table['sift_failures']} pairs (scored as identity)"
    )
    if args.json:
        write_json_atomic(args.json, table, indent=2)
    return 0


def cmd_verify(args) -> int:
    from flowverify.formats import load_detections, load_templates
    from flowverify.formats.atomic import read_json
    from flowverify.verify.batch import image_paths_from_coco, verify_detections, write_outputs
    from flowverify.verify.verifier import Verifier, VerifyConfig, load_objects

    config = VerifyConfig.from_dict(read_json(args.config) if args.config else {})
    dets = load_detections(args.dets)
    objects = load_objects(load_templates(args.objects), Path(args.objects).parent, args.viewpoints)
    paths = image_paths_from_coco(read_json(args.coco), args.image_root)
    verifier = Verifier(objects, args.matcher, config)
    verdicts, skipped = verify_detections(verifier, dets, paths, jobs=args.jobs)
    settings = {"matcher": args.matcher, "viewpoints": args.viewpoints, **config.__dict__}
    n_pass = write_outputs(args.out_dir, dets, verdicts, verifier.tests, settings)
    print(f"{n_pass} of {len(dets)} detections pass {args.matcher}; wrote {args.out_dir}")
    for image_id, reason in skipped:
        print(f"skipped image {image_id!r}: {reason}", file=sys.stderr)
    return 1 if skipped else 0


def cmd_enroll(args) -> int:
    from flowverify.verify.enroll import enroll

    entry = enroll(args.out, args.name, args.images, args.category_id)
    print(
        f"enrolled {entry['category_name']} (category {entry['category_id']}, {len(entry['image_files'])} views; "
        f"masks: {', '.join(entry['mask_sources'])}) in {args.out}; inspect the masks in {Path(args.out).parent / 'masks'}"
    )
    return 0


def cmd_show(args) -> int:
    from flowverify.formats import load_detections, load_templates
    from flowverify.formats.atomic import read_json
    from flowverify.verify.batch import image_paths_from_coco
    from flowverify.verify.show import write_sheet
    from flowverify.verify.verifier import Verifier, VerifyConfig, load_objects

    dets = load_detections(args.dets)
    objects = load_objects(load_templates(args.objects), Path(args.objects).parent, args.viewpoints)
    paths = image_paths_from_coco(read_json(args.coco), args.image_root)
    config = VerifyConfig.from_dict(read_json(args.config) if args.config else {})
    verifier = Verifier(objects, args.matcher, config, keep_matches=True)
    print(f"wrote {write_sheet(verifier, dets, paths, args.ids, args.output)}")
    return 0


def cmd_train_detector(args) -> int:
    from flowverify.detect.training.cache import Cache, build
    from flowverify.detect.training.loop import DetectTrainConfig, train

    caches = []
    for bench in args.bench:
        root = Path(args.out) / "cache" / Path(bench).name
        if not (root / "scenes.json").exists():
            build(bench, root)
        caches.append(Cache(root))
    config = DetectTrainConfig(
        steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed, threads=args.threads
    )
    figures = train(config, args.out, caches)
    print(json.dumps({"run": args.out, "last": figures}))
    return 0


def cmd_export_detector(args) -> int:
    from flowverify.detect.training.cache import Cache
    from flowverify.detect.training.export import export_detector

    caches = []
    if args.rescore:
        roots = sorted((Path(args.checkpoint).parent / "cache").glob("*/scenes.json"))
        if not roots:
            raise InputError("no feature caches beside the checkpoint", args.checkpoint)
        caches = [Cache(r.parent) for r in roots]
    path, meta = export_detector(args.checkpoint, args.output, caches)
    print(f"wrote {path}: {json.dumps(meta)}")
    return 0


def cmd_detect(args) -> int:
    import torch

    from flowverify.detect.api import Detector
    from flowverify.detect.batch import detect_images
    from flowverify.formats import load_templates, write_json_atomic
    from flowverify.formats.atomic import read_json
    from flowverify.verify.verifier import load_objects

    torch.set_num_threads(args.threads)
    templates = load_templates(args.objects)
    if not templates:
        raise InputError("the object list is empty: enroll at least one object", args.objects)
    objects = load_objects(templates, Path(args.objects).parent, args.viewpoints)
    detector = Detector.from_pretrained(args.weights, top_k=args.top_k)
    detector.enroll(objects)
    images = read_json(args.coco).get("images", [])
    records, skipped, sec = detect_images(detector, images, args.image_root)
    write_json_atomic(args.output, records)
    print(
        f"{len(records)} detections of {len(objects)} objects in {len(images) - len(skipped)} "
        f"images ({sec * 1000:.0f} ms per image); wrote {args.output}"
    )
    for image_id, reason in skipped:
        print(f"skipped image {image_id!r}: {reason}", file=sys.stderr)
    return 1 if skipped else 0


def _print_table1(summary: dict, out: str) -> None:
    from flowverify.experiments.report import table1

    for family, fam in summary["families"].items():
        print(f"\n{family} (test split)\n{table1(fam)}", end="")
    print(
        f"\nwall time {summary['wall_seconds'] / 60:.1f} min, peak memory "
        f"{summary['peak_memory_mb']:.0f} MB; report: {Path(out) / 'report.md'}"
    )


def cmd_demo(args) -> int:
    from flowverify.experiments.config import ExperimentConfig
    from flowverify.experiments.runner import run_experiment

    config = ExperimentConfig.for_preset(args.preset, jobs=args.jobs)
    _print_table1(run_experiment(config, args.out, args.data), args.out)
    return 0


def cmd_experiment(args) -> int:
    from flowverify.experiments.config import ExperimentConfig
    from flowverify.experiments.runner import run_experiment

    config = ExperimentConfig.from_file(args.config)
    _print_table1(run_experiment(config, args.out, args.data), args.out)
    return 0


def cmd_bench_generate(args) -> int:
    from flowverify.bench.family import generate_family

    def progress(split, k, n):
        print(
            f"\rgenerate {split}: {k}/{n} scenes",
            end="" if k < n else "\n",
            file=sys.stderr,
            flush=True,
        )

    summary = generate_family(
        args.family, args.data, args.out, args.preset, args.seed, progress, args.splits, args.scenes
    )
    print(json.dumps(summary["splits"]))
    return 0


def cmd_bench_stats(args) -> int:
    from flowverify.bench.stats import bench_stats

    print(bench_stats(args.dir), end="")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flowverify", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("evaluate", help="COCO mAP and max precision under the paper's protocol")
    p.add_argument("gt", help="COCO ground-truth JSON")
    p.add_argument("dets", nargs="+", help="one or more COCO results JSON files (one row each)")
    _add_eval_options(p)
    p.add_argument("--json", action="store_true", help="print JSON with per-class figures")
    p.add_argument("--pr-plot", metavar="FILE", help="write the PR curves as a PNG")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("simobj", help="SimObj (similar-object test) per detection, as a score file")
    p.add_argument("dets", help="COCO results JSON")
    p.add_argument("-o", "--output", required=True, help="score file to write")
    p.add_argument(
        "--iou",
        type=float,
        default=0.5,
        help="eta_iou: overlap above which another object competes",
    )
    p.add_argument(
        "--viewpoints", type=int, default=1, help="repeat the value V times (default 1; broadcasts)"
    )
    p.add_argument(
        "--isolated",
        choices=("score", "one"),
        default="score",
        help="value with no competitor (default: the detector score, as published)",
    )
    p.set_defaults(func=cmd_simobj)

    p = sub.add_parser("rerank", help="rank detections that pass all tests above those that fail")
    p.add_argument("dets", help="COCO results JSON")
    p.add_argument(
        "--score",
        action="append",
        required=True,
        metavar="FILE:THRESH",
        help="a score file and its threshold (pass: strictly above); repeat",
    )
    p.add_argument("-o", "--output", required=True, help="re-ranked results JSON")
    p.set_defaults(func=cmd_rerank)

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
        type=_floats,
        default=(0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0),
        help="default thresholds per score (default 0,0.1,...,1)",
    )
    p.add_argument(
        "--objective", default="map", help="map | max_precision | precision@R (default map)"
    )
    _add_eval_options(p)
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
    _add_eval_options(p)
    p.add_argument("--md", help="write the table as Markdown")
    p.add_argument("--csv", help="write the table as CSV")
    p.add_argument("--jobs", type=int, default=None, help="processes (default: all cores)")
    p.set_defaults(func=cmd_ablate)

    p = sub.add_parser(
        "calibrate",
        help="certify an acceptance rule: precision >= target with probability >= 1 - delta",
    )
    p.add_argument("--gt", required=True, help="COCO ground truth of the calibration images")
    p.add_argument("--dets", required=True, help="COCO results on the calibration images")
    p.add_argument(
        "--score",
        action="append",
        metavar="FILE:THRESH",
        help="pass-rule score file and threshold; repeat (none: detector score only)",
    )
    p.add_argument(
        "--target-precision", type=float, default=0.95, help="precision to certify (default 0.95)"
    )
    p.add_argument(
        "--delta",
        type=float,
        default=0.05,
        help="allowed probability that the certificate is wrong (default 0.05)",
    )
    _add_eval_options(p)
    p.add_argument(
        "--bound",
        choices=("wsr", "hb"),
        default="wsr",
        help="p-value: Waudby-Smith-Ramdas (default) or Hoeffding-Bentkus",
    )
    p.add_argument(
        "--max-per-image",
        type=int,
        default=10,
        help="accept at most this many detections per image (default 10)",
    )
    p.add_argument(
        "--cuts",
        type=_floats,
        default=None,
        help="detector-score cuts (default: 101 logit-spaced in (0, 1))",
    )
    p.add_argument("--starts", type=int, default=8, help="fixed-sequence start points (default 8)")
    p.add_argument("--seed", type=int, default=0, help="seed of the WSR image order (default 0)")
    p.add_argument(
        "--reliability-plot", metavar="FILE", help="write p_correct's reliability diagram as a PNG"
    )
    p.add_argument("-o", "--output", required=True, help="thresholds file to write (JSON)")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser(
        "apply", help="mark detections accepted by a calibrated rule, with p_correct"
    )
    p.add_argument("thresholds", help="thresholds file from 'flowverify calibrate'")
    p.add_argument("--dets", required=True, help="COCO results JSON")
    p.add_argument(
        "--score",
        action="append",
        metavar="FILE",
        help="score files named as in the thresholds file; repeat",
    )
    p.add_argument("-o", "--output", required=True, help="results JSON with accepted / p_correct")
    p.set_defaults(func=cmd_apply)

    p = sub.add_parser("train-flow", help="train FlowMatchNet (resumes from OUT/last.pt)")
    p.add_argument(
        "--stage",
        type=int,
        choices=(1, 2),
        default=1,
        help="1: real photos under random warps; 2: the synthetic benchmark's training objects",
    )
    p.add_argument("--out", required=True, help="run folder (checkpoints, log.jsonl)")
    p.add_argument(
        "--data",
        default=_default_data(),
        help="folder with coco128/ and bsds500/ (default: $FLOWVERIFY_SHARED_DATA or ../shared/data)",
    )
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--encoder", choices=("efficientnet_lite0", "conv3"), default="efficientnet_lite0"
    )
    p.add_argument("--init", default=None, help="checkpoint to start from")
    p.add_argument(
        "--mix-stage1",
        type=float,
        default=0.0,
        help="stage 2: share of pairs from stage 1 (real photos), against forgetting",
    )
    p.add_argument(
        "--stop-after",
        type=int,
        default=None,
        help="pause after this step (checkpoint written; the schedule still ends at --steps)",
    )
    p.add_argument(
        "--max-azimuth",
        type=float,
        default=60.0,
        help="stage 2: largest azimuth change between template and crop in training pairs "
        "(validation pairs keep 60)",
    )
    p.add_argument(
        "--context",
        action="store_true",
        help="add dilated context blocks to every decoder level (new blocks start as identity)",
    )
    p.set_defaults(func=cmd_train_flow)

    p = sub.add_parser(
        "export-flow", help="write a training checkpoint as shipped FlowMatchNet weights"
    )
    p.add_argument("checkpoint", help="run folder's last.pt")
    p.add_argument(
        "-o",
        "--output",
        required=True,
        help="weights file, e.g. src/flowverify/match/weights/flowmatchnet_s1.pt",
    )
    p.set_defaults(func=cmd_export_flow)

    p = sub.add_parser(
        "flow-eval", help="EPE and PCK of FlowMatchNet against SIFT + homography and identity"
    )
    p.add_argument("--weights", default="flowmatchnet-s1", help="shipped weights name or a file")
    p.add_argument(
        "--source",
        choices=("synthetic", "stage1"),
        default="synthetic",
        help="pairs with exact flow (default: synthetic test objects)",
    )
    p.add_argument("--pairs", type=int, default=200)
    p.add_argument(
        "--split",
        choices=("test", "val"),
        default="test",
        help="synthetic source: test objects (report) or val objects (choose weights on these)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--data",
        default=_default_data(),
        help="folder with coco128/ and bsds500/ (default: $FLOWVERIFY_SHARED_DATA or ../shared/data)",
    )
    p.add_argument("--json", help="also write the full table here")
    p.set_defaults(func=cmd_flow_eval)

    p = sub.add_parser(
        "demo",
        help="the main job: benchmark -> detector -> SIFTVerify / FlowVerify -> report",
    )
    p.add_argument("--preset", choices=("tiny", "small"), default="small")
    p.add_argument("--out", default="demo", help="report folder (default: demo)")
    p.add_argument("--jobs", type=int, default=2, help="processes for verification")
    p.add_argument("--data", default=_default_data(), help="folder with eth80/, bsds500/, coco128/")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "experiment", help="the demo's pipeline with settings from a JSON file (any preset)"
    )
    p.add_argument("--config", required=True, help="JSON settings (see ExperimentConfig)")
    p.add_argument("--out", required=True, help="report folder; a re-run resumes there")
    p.add_argument("--data", default=_default_data(), help="folder with eth80/, bsds500/, coco128/")
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser(
        "train-detector", help="train the one-shot detector's heads on benchmark training scenes"
    )
    p.add_argument(
        "--bench",
        nargs="+",
        required=True,
        help="benchmark folders (bench generate --splits train); their train split is used",
    )
    p.add_argument("--out", required=True, help="run folder (feature cache, checkpoints, log)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.set_defaults(func=cmd_train_detector)

    p = sub.add_parser("export-detector", help="write a training checkpoint as shipped weights")
    p.add_argument("checkpoint", help="run folder's last.pt")
    p.add_argument(
        "-o", "--output", required=True, help="e.g. src/flowverify/detect/weights/detector_s1.pt"
    )
    p.add_argument(
        "--rescore",
        action="store_true",
        help="fit the box re-scoring on the run's cached training scenes (RUN/cache)",
    )
    p.set_defaults(func=cmd_export_detector)

    p = sub.add_parser("detect", help="one-shot detection of enrolled objects; COCO results")
    p.add_argument("--objects", required=True, help="template list (OBJECTS.json)")
    p.add_argument("--coco", required=True, help="COCO JSON whose 'images' to detect in")
    p.add_argument("--image-root", required=True, help="folder the file names are relative to")
    p.add_argument("-o", "--output", required=True, help="COCO results JSON to write")
    p.add_argument("--top-k", type=int, default=100, help="detections kept per image")
    p.add_argument("--viewpoints", type=int, default=None, help="use this many viewpoints")
    p.add_argument("--weights", default="detector-s1", help="shipped weights name or a file")
    p.add_argument("--threads", type=int, default=2)
    p.set_defaults(func=cmd_detect)

    p = sub.add_parser(
        "verify", help="FlowVerify or SIFTVerify every detection; writes score files"
    )
    p.add_argument(
        "--coco",
        required=True,
        help="COCO file whose images (id, file_name) resolve the detections",
    )
    p.add_argument("--image-root", required=True, help="folder the file names are relative to")
    p.add_argument("--dets", required=True, help="COCO results JSON")
    p.add_argument(
        "--objects", required=True, help="template list (published schema); paths relative to it"
    )
    p.add_argument(
        "--out-dir", required=True, help="score files, verified.json and config.json go here"
    )
    p.add_argument("--matcher", choices=("flowmatchnet", "sift", "xfeat"), default="flowmatchnet")
    p.add_argument(
        "--viewpoints", type=int, default=None, help="use this many equally spaced viewpoints"
    )
    p.add_argument("--config", help="JSON of verify settings over the paper's defaults")
    p.add_argument("--jobs", type=int, default=2, help="processes (default 2)")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("enroll", help="add an object to a template list from a few photos")
    p.add_argument("--out", required=True, help="template list to create or update (OBJECTS.json)")
    p.add_argument("--category-id", type=int, default=None, help="default: the next free id")
    p.add_argument("name", help="object name")
    p.add_argument(
        "images",
        nargs="+",
        help="photos: RGBA, or with <stem>_mask.png beside, or on a plain background",
    )
    p.set_defaults(func=cmd_enroll)

    p = sub.add_parser(
        "show", help="draw the verification of chosen detections (paper appendix figure)"
    )
    p.add_argument("--coco", required=True)
    p.add_argument("--image-root", required=True)
    p.add_argument("--dets", required=True)
    p.add_argument("--objects", required=True)
    p.add_argument(
        "--ids",
        required=True,
        type=lambda t: [v for v in t.split(",") if v],
        help="detection ids, e.g. 3,17",
    )
    p.add_argument("--matcher", choices=("flowmatchnet", "sift", "xfeat"), default="flowmatchnet")
    p.add_argument("--viewpoints", type=int, default=None)
    p.add_argument("--config", help="JSON of verify settings")
    p.add_argument("-o", "--output", required=True, help="PNG to write")
    p.set_defaults(func=cmd_show)

    bench = sub.add_parser("bench", help="the built-in benchmark").add_subparsers(
        dest="bench_command", required=True
    )
    p = bench.add_parser("generate", help="generate a benchmark family")
    p.add_argument("--family", choices=("eth80", "synthetic"), default="eth80")
    p.add_argument("--preset", choices=("tiny", "small", "full"), default="tiny")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default=_default_data(), help="folder with eth80/, bsds500/, coco128/")
    p.add_argument(
        "--splits",
        nargs="+",
        choices=("train", "val", "test"),
        help="only these splits (scene k is the same as in a full run)",
    )
    p.add_argument("--scenes", type=int, help="scenes per split (overrides the preset's)")
    p.set_defaults(func=cmd_bench_generate)
    p = bench.add_parser("stats", help="statistics of a generated benchmark (Markdown)")
    p.add_argument("dir")
    p.set_defaults(func=cmd_bench_stats)
    from flowverify.serve.cli import add_parser as add_serve_parser

    add_serve_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except InputError as exc:
        print(f"flowverify: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ValueError as exc:
        print(f"flowverify: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
