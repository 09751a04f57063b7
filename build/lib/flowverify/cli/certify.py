"""Certified precision: ``calibrate``, ``apply``."""

from __future__ import annotations

import sys
from pathlib import Path

from flowverify.cli.options import (
    add_eval_options,
    add_score_option,
    eval_config,
    floats,
    int_range,
    load_score_tables,
    open_unit_interval,
    positive_int,
    score_specs,
)
from flowverify.errors import InputError
from flowverify.formats import load_detections, load_ground_truth, load_scores, write_json_atomic
from flowverify.formats.outputs import check_outputs
from flowverify.rule import Criterion


def check_cuts(cuts: tuple[float, ...], scores) -> tuple[float, ...]:
    """``--cuts``, descending, refused when two are equal or when one lies outside what the
    detector scores can reach: [0, 1] for scores in [0, 1] (the usual case), else the scores'
    own range (a cut above every score accepts nothing, one below every score everything:
    both are a typo, not a rule)."""
    import numpy as np

    if len(set(cuts)) != len(cuts):
        raise InputError(f"--cuts has repeated values: {list(cuts)}")
    lo, hi = 0.0, 1.0
    if len(scores) and (np.min(scores) < 0.0 or np.max(scores) > 1.0):
        lo, hi = float(np.min(scores)), float(np.max(scores))
    outside = [c for c in cuts if not lo <= c <= hi]
    if outside:
        raise InputError(
            f"--cuts {outside[0]:g} lies outside the detector scores' range [{lo:g}, {hi:g}]"
        )
    return tuple(sorted(cuts, reverse=True))


def cmd_calibrate(args) -> int:
    # lazy: flowverify.certify loads scipy, too heavy for `flowverify --help`
    from flowverify.certify.confidence import plot_reliability
    from flowverify.certify.rule import DEFAULT_CUTS, AcceptanceFamily
    from flowverify.certify.workflow import calibrate_files, prepare

    specs = score_specs(args.score, need_threshold=True)
    inputs = [args.gt, args.dets, *(path for path, _ in specs)]
    check_outputs(inputs=inputs, files=[args.output, args.reliability_plot])
    gt = load_ground_truth(args.gt)
    dets = load_detections(args.dets, gt)
    tables, thresholds = load_score_tables(dets, args.score or [], need_threshold=True)
    criteria = [Criterion(t, th) for t, th in zip(tables, thresholds, strict=True)]
    cuts = check_cuts(args.cuts, dets.scores) if args.cuts else DEFAULT_CUTS
    family = AcceptanceFamily(cuts, args.max_per_image)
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
    # lazy: flowverify.certify loads scipy, too heavy for `flowverify --help`
    from flowverify.certify.thresholds_file import load_thresholds
    from flowverify.certify.workflow import apply_thresholds

    check_outputs(inputs=[args.thresholds, args.dets, *(args.score or [])], files=[args.output])
    thresholds = load_thresholds(args.thresholds)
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
        "--target-precision",
        type=open_unit_interval,
        default=0.95,
        help="precision to certify (default 0.95)",
    )
    p.add_argument(
        "--delta",
        type=open_unit_interval,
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
        type=positive_int,
        default=10,
        help="accept at most this many detections per image (default 10)",
    )
    p.add_argument(
        "--cuts",
        type=floats,
        default=None,
        help="detector-score cuts (default: 101 logit-spaced in (0, 1))",
    )
    p.add_argument(
        "--starts",
        type=positive_int,
        default=8,
        help="fixed-sequence start points, 1 .. 2 x the cuts (default 8)",
    )
    p.add_argument(
        "--seed",
        type=int_range(0, 2**32 - 1),
        default=0,
        help="seed of the WSR image order (default 0)",
    )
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
