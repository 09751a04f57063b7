"""Speed of ``evaluate`` and ``tune`` on the 18,328 published W-RGBD detections.

Reported as ratios against direct pycocotools measured in the same run (median of --repeat).

    python benchmarks/bench_evaluate.py [--data ../shared/data/wrgbd-published] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from flowverify.evaluate import CocoEvaluator, EvalConfig
from flowverify.evaluate.reference import pycocotools_figures
from flowverify.evaluate.search import DEFAULT_GRID, Objective, default_jobs, grid_search
from flowverify.formats import load_detections, load_ground_truth, load_scores

CATS = (1004, 1005, 1007, 1053, 1055, 1050, 1052, 1054, 1252)


def _median_time(func, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = func()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    here = Path(__file__).resolve().parents[1]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=here.parent / "shared" / "data" / "wrgbd-published"
    )
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    gt_path, det_path = args.data / "WRGBD_GT.json", args.data / "TDID_RGBD_OUT_030.json"
    config = EvalConfig(cat_ids=CATS)

    def ours():
        gt = load_ground_truth(gt_path)
        return CocoEvaluator(gt, load_detections(det_path, gt), config).evaluate()

    def reference():
        return pycocotools_figures(
            json.loads(gt_path.read_text()), json.loads(det_path.read_text()), config
        )

    t_ours, r_ours = _median_time(ours, args.repeat)
    t_ref, r_ref = _median_time(reference, args.repeat)
    print(
        f"evaluate (load + prepare + evaluate): flowverify {t_ours:.3f} s, pycocotools {t_ref:.3f} s, "
        f"ratio {t_ref / t_ours:.1f}x faster; mAP {r_ours.map:.6f} vs {r_ref['map']:.6f}"
    )

    gt = load_ground_truth(gt_path)
    dets = load_detections(det_path, gt)
    evaluator = CocoEvaluator(gt, dets, config)
    t_one, _ = _median_time(evaluator.evaluate, args.repeat)
    tables = [
        load_scores(args.data / f, dets)
        for f in ("FPrec.json", "SPrecision.json", "SimObj_0.5.json")
    ]
    jobs = default_jobs()
    t0 = time.perf_counter()
    result = grid_search(evaluator, tables, [DEFAULT_GRID] * 3, Objective("map"), jobs=jobs)
    t_grid = time.perf_counter() - t0
    n = len(result.rows)
    print(
        f"re-evaluation of a prepared evaluator: {t_one * 1000:.1f} ms ({t_ref / t_one:.0f}x a pycocotools run)"
    )
    print(
        f"tune grid 3 scores x 11 thresholds = {n} settings on {jobs} processes: {t_grid:.1f} s "
        f"(pycocotools would take about {n * t_ref:.0f} s on one core: {n * t_ref / t_grid:.0f}x)"
    )


if __name__ == "__main__":
    main()
