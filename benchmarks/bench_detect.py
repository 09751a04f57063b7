"""Detector latency per 960 x 540 image with N enrolled objects, next to the verifiers' time for
the same image's detections, measured in the same run; and peak resident memory. FlowVerify
runs the shipped rule in verdict mode (what ``flowverify verify`` does with no flags), its
paper-rule variant beside it.

    python benchmarks/bench_detect.py --bench runs/bench/synthetic-small [--objects 10]
        [--images 10] [--top-k 10] [--threads 2]

The benchmark folder comes from ``flowverify bench generate --family synthetic --preset small``
(or ``flowverify demo``, which writes ``demo/bench/synthetic-small``). Reports medians over the
images after one warm-up image.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time
from pathlib import Path

import torch

from flowverify.detect.api import Detector
from flowverify.formats import load_templates
from flowverify.formats.atomic import read_json
from flowverify.io import read_image
from flowverify.verify.verifier import Verifier, VerifyConfig, load_objects


def _median_ms(values: list[float]) -> float:
    return 1000 * statistics.median(values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", required=True, help="a generated benchmark folder")
    parser.add_argument("--split", default="test")
    parser.add_argument("--objects", type=int, default=10)
    parser.add_argument("--images", type=int, default=10)
    parser.add_argument("--top-k", type=int, default=10, help="detections verified per image")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    bench = Path(args.bench)
    templates = load_templates(bench / f"objects_{args.split}.json")[: args.objects]
    objects = load_objects(templates, bench)
    detector = Detector.from_pretrained(top_k=args.top_k)
    t0 = time.perf_counter()
    detector.enroll(objects)
    enroll_s = time.perf_counter() - t0
    verifiers = {
        # what a user gets: the shipped rule in verdict mode; the paper's rule beside it
        "FlowVerify": Verifier(objects, "flowmatchnet"),
        "FlowVerify, paper rule": Verifier(objects, "flowmatchnet", VerifyConfig(refine_top_k=3)),
        "SIFTVerify": Verifier(objects, "sift"),
    }
    for v in verifiers.values():
        v.prepare(objects)
    images = read_json(bench / args.split / "gt.json")["images"][: args.images + 1]
    times: dict[str, list[float]] = {"detect": [], **{k: [] for k in verifiers}}
    for k, img in enumerate(images):
        rgb = read_image(bench / img["file_name"])
        t0 = time.perf_counter()
        dets = detector.detect(rgb)
        t_detect = time.perf_counter() - t0
        measured = {"detect": t_detect}
        for name, v in verifiers.items():
            t0 = time.perf_counter()
            v.verify(rgb, dets)
            measured[name] = time.perf_counter() - t0
        if k > 0:  # the first image warms up
            for key, value in measured.items():
                times[key].append(value)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    detect_ms = _median_ms(times["detect"])
    print(
        f"{len(objects)} enrolled objects (enrolment {enroll_s:.2f} s), {len(times['detect'])} "
        f"images of {images[0]['width']} x {images[0]['height']}, {args.threads} threads, "
        f"top-{args.top_k} detections verified"
    )
    print("| step | median per image | x detector |")
    print("|---|---|---|")
    print(f"| detector | {detect_ms:.0f} ms | 1.00 |")
    for name in verifiers:
        ms = _median_ms(times[name])
        print(f"| {name} ({args.top_k} detections) | {ms:.0f} ms | {ms / detect_ms:.2f} |")
    print(f"peak resident memory: {peak:.0f} MB (the detector and every verifier above loaded)")


if __name__ == "__main__":
    main()
