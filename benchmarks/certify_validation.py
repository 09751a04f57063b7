"""Validation of certified precision over random calibration/test splits by image.

(a) the authors' published W-RGBD files, verification = FPrec > 0.9 and SimObj > 0 (the paper's
thresholds for the two published FlowVerify scores); (b) the built-in benchmark: our detector's
test-split results with FlowVerify at the thresholds the demo tuned on val (read from a demo or
experiment folder, ``--run``); (c) a synthetic COCO world from the tests' generator, whose scores
separate true from false detections, for high targets.

    python benchmarks/certify_validation.py [--splits 200] [--run demo] [--out certify_validation.md]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[1]

from flowverify.certify.rule import AcceptanceFamily  # noqa: E402
from flowverify.certify.validation import validate_splits  # noqa: E402
from flowverify.certify.workflow import prepare  # noqa: E402
from flowverify.evaluate import EvalConfig  # noqa: E402
from flowverify.evaluate.coco_eval import CocoEvaluator  # noqa: E402
from flowverify.evaluate.worlds import random_world  # noqa: E402
from flowverify.formats import ScoreTable, load_detections, load_ground_truth, load_scores  # noqa: E402
from flowverify.formats.coco import Detections  # noqa: E402
from flowverify.verify import Criterion  # noqa: E402

WRGBD_CATS = (1004, 1005, 1007, 1053, 1055, 1050, 1052, 1054, 1252)


def wrgbd_data(root: Path):
    gt = load_ground_truth(root / "WRGBD_GT.json")
    dets = load_detections(root / "TDID_RGBD_OUT_030.json", gt)
    crit = [
        Criterion(load_scores(root / "FPrec.json", dets), 0.9),
        Criterion(load_scores(root / "SimObj_0.5.json", dets), 0.0),
    ]
    return prepare(gt, dets, crit, EvalConfig(cat_ids=WRGBD_CATS))


def benchmark_data(run: Path, family: str):
    """The demo's test split of one family: detector results, FlowVerify at its tuned thresholds."""
    summary = json.loads((run / "summary.json").read_text())
    fam = summary["families"][family]
    gt = load_ground_truth(Path(fam["bench"]) / "test" / "gt.json")
    folder = run / family / "test"
    dets = load_detections(folder / "detections.json", gt)
    crit = [
        Criterion(load_scores(folder / "flowmatchnet" / f"{name}.json", dets), threshold)
        for name, threshold in fam["thresholds"]["FlowVerify"].items()
    ]
    return prepare(gt, dets, crit)


def synthetic_data(seed: int = 0):
    """A 3,000-image random world with a verification score that is informative but noisy."""
    gt_dict, records = random_world(seed, n_images=3000)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "gt.json"
        path.write_text(json.dumps(gt_dict))
        gt = load_ground_truth(path)
    dets = Detections.from_records(records, "synthetic", gt)
    truth = CocoEvaluator(gt, dets).match().tp
    rng = np.random.default_rng(seed)
    # a verifier on 3 viewpoints that passes (> 0.75) about 88 % of true and 1 % of false detections
    values = np.where(
        truth[:, None],
        rng.uniform(0.5, 1.0, (len(dets), 3)),
        rng.uniform(0.0, 0.7525, (len(dets), 3)),
    )
    table = ScoreTable("verifier", "synthetic", values)
    return prepare(gt, dets, [Criterion(table, 0.75)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=HERE.parent / "shared" / "data" / "wrgbd-published"
    )
    parser.add_argument("--splits", type=int, default=200)
    parser.add_argument(
        "--run", type=Path, default=None, help="a demo/experiment folder for row (b)"
    )
    parser.add_argument("--delta", type=float, default=0.05)
    parser.add_argument(
        "--out", type=Path, default=None, help="also write the table here (Markdown)"
    )
    args = parser.parse_args()
    lines = [
        f"Splits: {args.splits} random 50/50 calibration/test splits by image; delta = {args.delta}.",
        "",
        "| data | target | bound | max/image | share holding | share certified | mean test precision (certified) | mean recall | oracle recall | p_correct test ECE |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    setups = [("W-RGBD published (a)", wrgbd_data(args.data), (0.15, 0.2))]
    if args.run:
        for family in json.loads((args.run / "summary.json").read_text())["families"]:
            setups.append((f"built-in {family} (b)", benchmark_data(args.run, family), (0.5, 0.7)))
    setups.append(("synthetic world (c)", synthetic_data(), (0.8, 0.9, 0.95)))
    for name, data, targets in setups:
        for target in targets:
            for bound in ("wsr", "hb"):
                for m in (1, 3):
                    t0 = time.perf_counter()
                    r = validate_splits(
                        data,
                        AcceptanceFamily(max_per_image=m),
                        target,
                        args.delta,
                        bound,
                        args.splits,
                    )
                    lines.append(
                        f"| {name} | {target:g} | {bound} | {m} | {r['share_holding']:.3f} | {r['share_certified']:.3f} | "
                        f"{r['mean_test_precision']:.3f} | {r['mean_recall']:.3f} | {r['oracle_mean_recall']:.3f} | "
                        f"{r['p_correct_test_ece']:.4f} |"
                    )
                    print(lines[-1], f"({time.perf_counter() - t0:.1f} s)", flush=True)
    if args.out:
        from flowverify.formats import write_text_atomic

        write_text_atomic(args.out, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
