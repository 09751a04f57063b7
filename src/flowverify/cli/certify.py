"""Certified precision: ``calibrate``, ``apply``."""

from __future__ import annotations

import sys
from pathlib import Path

from flowverify.cli.options import (
    add_eval_options,
    add_score_option,
    eval_config,
    floats,
    load_score_tables,
)
from flowverify.errors import InputError


def cmd_calibrate(args) -> int:
    from flowverify.certify.confidence import plot_reliability
    from flowverify.certify.rule import DEFAULT_CUTS, AcceptanceFamily
    from flowverify.certify.workflow import calibrate_files, prepare
    from flowverify.formats import load_detections, load_ground_truth, write_json_atomic
    from flowverify.verify import Criterion

    gt = load_ground_truth(args.gt)
    dets = load_detections(args.dets, gt)
    tables, thresholds = load_score_tables(dets, args.score or [], need_threshold=True)
    criteria = [Criterion(t, th) for t, th in zip(tables, thresholds, strict=True)]
    family = AcceptanceFamily(
        tuple(sorted(args.cuts, reverse=True)) if args.cuts else DEFAULT_CUTS, args.max_per_image
    )
    data = prepare(gt, dets, criteria, eval_config(args))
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


def register(sub) -> None:

    p = sub.add_parser(
        "calibrate",
        help="certify an acceptance rule: precision >= target with probability >= 1 - delta",
    )
    p.add_argument("--gt", required=True, help="COCO ground truth of the calibration images")
    p.add_argument("--dets", required=True, help="COCO results on the calibration images")
    add_score_option(
        p,
        "FILE:THRESH",
        "pass-rule score file and threshold (none: detector score only)",
        required=False,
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
    add_eval_options(p)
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
        type=floats,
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
    add_score_option(p, "FILE", "score files named as in the thresholds file", required=False)
    p.add_argument("-o", "--output", required=True, help="results JSON with accepted / p_correct")
    p.set_defaults(func=cmd_apply)
