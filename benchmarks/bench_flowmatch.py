"""Latency of matching one crop against 15 cached template viewpoints, next to SIFT, same run.

    python benchmarks/bench_flowmatch.py [--weights flowmatchnet-s1] [--runs 30] [--threads 2]

Pairs are stage-1 validation pairs (real photos). Reports the median over ``--runs`` after three
warm-up runs, and the process's peak resident memory.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import torch

from flowverify.io import shared_data_dir
from flowverify.match.api import FlowMatchNet
from flowverify.match.baselines import SiftMatcher
from flowverify.match.training.pairs import stage1_pairs


def _median_ms(func, runs: int) -> float:
    for _ in range(3):
        func()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        func()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default="flowmatchnet-s1")
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--data",
        default=shared_data_dir(),
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    pairs = stage1_pairs(args.data, "val", seed=0)
    samples = [pairs.sample(i) for i in range(16)]
    net = FlowMatchNet.from_pretrained(args.weights, threads=args.threads)
    templates = [net.prepare_template(s["template"], s["mask"]) for s in samples[:15]]
    crop = samples[15]["crop"]
    sift = SiftMatcher()
    sift_templates = [sift.describe(s["template"], s["mask"]) for s in samples[:15]]

    def run_sift():
        c = sift.describe(crop)
        for t in sift_templates:
            sift.dense_homography_flow(t, c, t[0][:1] if len(t[0]) else t[0])

    rows = [
        (
            "FlowMatchNet, all 15 viewpoints refined",
            _median_ms(lambda: net.match_prepared(templates, crop), args.runs),
        ),
        (
            "FlowMatchNet, 15 coarse + top 3 refined",
            _median_ms(lambda: net.match_prepared(templates, crop, refine_top_k=3), args.runs),
        ),
        (
            "SIFT: crop keypoints + 15 ratio-test matchings + RANSAC",
            _median_ms(run_sift, args.runs),
        ),
    ]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"one crop against 15 cached viewpoints, {args.threads} threads, median of {args.runs} runs"
    )
    print("| method | ms per detection | ratio to SIFT |")
    print("|---|---|---|")
    for name, ms in rows:
        print(f"| {name} | {ms:.1f} | {ms / rows[-1][1]:.2f} |")
    print(f"peak resident memory of this process: {peak_mb:.0f} MB")


if __name__ == "__main__":
    main()
