"""Detector latency per 960 x 540 image with N enrolled objects, next to the verifiers' time for
the same image's detections, measured in the same run; and peak resident memory. FlowVerify
runs the shipped rule in verdict mode (what ``flowverify verify`` does with no flags), its
paper-rule variant beside it.

    python benchmarks/bench_detect.py --bench runs/bench/synthetic-small [--objects 10]
        [--images 10] [--top-k 10] [--threads 2] [--runtimes torch onnx openvino] [--scales 1 0.5]
        [--weights W] [--precision P] [--rounds R] [--compare NAME=JSON ...]

The benchmark folder comes from ``flowverify bench generate --family synthetic --preset small``
(or ``flowverify demo``, which writes ``demo/bench/synthetic-small``). Reports medians over the
images after one warm-up image. With ``--runtimes``, the detector and FlowVerify run on each
(:mod:`flowverify.match.runtime`), every step of every runtime on the same image in turn (the
order rotating from image to image), with ratios to torch's in the same run and how many
detections and verdicts differ from torch's. ``--compare NAME=JSON`` adds FlowVerify with
that layer of verify settings over the shipped ones (``before={"rival_refine_top_k": null}``),
timed on the same images in the same run.
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import numpy as np
import torch

from _harness import add_runtime_option, compared, median_ms, named_layer, timed, write_results
from flowverify.detect import DEFAULT_WEIGHTS, PRECISIONS, SCENE_SCALES
from flowverify.detect.api import Detector
from flowverify.formats import load_templates
from flowverify.formats.atomic import read_json
from flowverify.io import read_image
from flowverify.verify.config import VerifyConfig
from flowverify.verify.objects import load_objects
from flowverify.verify.verifier import Verifier


def _runtimes(args, objects, images, bench) -> None:
    """The detector and FlowVerify (shipped rule, verdict mode) on each runtime, interleaved
    (see the module docstring); SIFTVerify beside them. Wall and CPU time both."""
    names = compared(args.runtimes)
    detectors, flow = {}, {}
    for r in names:
        detectors[r] = Detector.from_pretrained(top_k=args.top_k, runtime=r)
        detectors[r].enroll(objects)
        flow[r] = Verifier(objects, "flowmatchnet", runtime=r)
        flow[r].prepare(objects)
    sift = Verifier(objects, "sift")
    sift.prepare(objects)
    times: dict[tuple, list[float]] = {}
    differ = {"detections": 0, "verdicts": 0}
    n_dets = 0
    for k, img in enumerate(images):
        rgb = read_image(bench / img["file_name"])
        order = names[k % len(names) :] + names[: k % len(names)]
        dets, verdicts, measured = {}, {}, {}
        for r in order:
            dets[r], *measured[("detect", r)] = timed(detectors[r].detect, rgb)
        for r in order:  # every FlowVerify on torch's detections
            found, *measured[("FlowVerify", r)] = timed(flow[r].verify, rgb, dets["torch"])
            verdicts[r] = [v.passed for v in found]
        _, *measured[("SIFTVerify", "-")] = timed(sift.verify, rgb, dets["torch"])
        for r in names[1:]:
            a, b = dets["torch"], dets[r]
            same = len(a) == len(b) and (a.category_ids == b.category_ids).all()
            same = same and abs(a.boxes_xywh - b.boxes_xywh).max(initial=0) < 0.01
            differ["detections"] += 0 if same else 1
            differ["verdicts"] += sum(
                x != y for x, y in zip(verdicts["torch"], verdicts[r], strict=True)
            )
        if k > 0:  # the first image warms up
            n_dets += len(dets["torch"])
            for key, (wall, cpu) in measured.items():
                times.setdefault((*key, "wall"), []).append(wall)
                times.setdefault((*key, "cpu"), []).append(cpu)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"{len(objects)} enrolled objects, {len(images) - 1} images of {images[0]['width']} x "
        f"{images[0]['height']}, {args.threads} threads, top-{args.top_k} detections verified; "
        "runtimes interleaved image by image; medians per image"
    )
    print("| step | runtime | wall | × torch | CPU | × torch | CPU per detection | × SIFTVerify |")
    print("|---|---|---|---|---|---|---|---|")
    per = n_dets / (len(images) - 1)
    sift = {c: median_ms(times[("SIFTVerify", "-", c)]) for c in ("wall", "cpu")}
    for step, runtimes in (("detect", names), ("FlowVerify", names), ("SIFTVerify", ["-"])):
        for r in runtimes:
            ms = {c: median_ms(times[(step, r, c)]) for c in ("wall", "cpu")}
            base = {c: median_ms(times[(step, runtimes[0], c)]) for c in ("wall", "cpu")}
            verify = step != "detect"
            tail = (
                f"{ms['cpu'] / per:.0f} ms | {ms['cpu'] / sift['cpu']:.2f}" if verify else "- | -"
            )
            print(
                f"| {step} | {r} | {ms['wall']:.0f} ms | {ms['wall'] / base['wall']:.2f} | "
                f"{ms['cpu']:.0f} ms | {ms['cpu'] / base['cpu']:.2f} | {tail} |"
            )
    print(
        f"images whose detections differ from torch's (other runtimes): {differ['detections']}; "
        f"verdicts that differ: {differ['verdicts']}; peak resident memory {peak:.0f} MB (all "
        "loaded)"
    )


def _against(args, objects, images, bench) -> None:
    """The shipped detector against other weights (``args.weights``), scene passes
    (``args.scales``) or similarity dtype (``args.precision``), interleaved image by image."""
    other = []
    if args.weights:
        other.append(Path(args.weights).stem)
    if args.scales:
        other.append(f"scales {tuple(args.scales)}")
    if args.precision:
        other.append(f"precision {args.precision}")
    detectors = {
        "shipped": Detector.from_pretrained(top_k=args.top_k),
        ", ".join(other): Detector.from_pretrained(
            args.weights or DEFAULT_WEIGHTS,
            top_k=args.top_k,
            scales=tuple(args.scales or SCENE_SCALES),
            precision=args.precision or "auto",
        ),
    }
    for d in detectors.values():
        d.enroll(objects)
    names = list(detectors)
    times: dict[tuple, list[float]] = {}
    paired: list[float] = []  # per image: the other's median time over the shipped one's
    for k, img in enumerate(images):
        rgb = read_image(bench / img["file_name"])
        mine: dict[str, list[float]] = {}
        for r in range(args.rounds):
            for name in names if (k + r) % 2 == 0 else names[::-1]:
                _, wall, cpu = timed(detectors[name].detect, rgb)
                if k > 0:  # the first image warms up
                    times.setdefault((name, "wall"), []).append(wall)
                    times.setdefault((name, "cpu"), []).append(cpu)
                    mine.setdefault(name, []).append(wall)
        if k > 0:
            paired.append(float(np.median(mine[names[1]]) / np.median(mine[names[0]])))
    print(
        f"{len(objects)} enrolled objects, {len(images) - 1} images of {images[0]['width']} x "
        f"{images[0]['height']}, {args.threads} threads, top {args.top_k}, {args.rounds} "
        "round(s) per image; medians per call"
    )
    print("| detector | wall | x shipped | CPU | x shipped |")
    print("|---|---|---|---|---|")
    base = {c: median_ms(times[(names[0], c)]) for c in ("wall", "cpu")}
    for name in names:
        ms = {c: median_ms(times[(name, c)]) for c in ("wall", "cpu")}
        print(
            f"| {name} | {ms['wall']:.0f} ms | {ms['wall'] / base['wall']:.2f} | "
            f"{ms['cpu']:.0f} ms | {ms['cpu'] / base['cpu']:.2f} |"
        )
    q = np.percentile(paired, [25, 50, 75])
    print(
        f"paired, image by image: {names[1]} / shipped, median {q[1]:.2f} "
        f"(quartiles {q[0]:.2f}-{q[2]:.2f}; the machine's drift falls on both)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", required=True, help="a generated benchmark folder")
    parser.add_argument("--split", default="test")
    parser.add_argument("--objects", type=int, default=10)
    parser.add_argument("--images", type=int, default=10)
    parser.add_argument("--top-k", type=int, default=10, help="detections verified per image")
    parser.add_argument("--threads", type=int, default=2)
    add_runtime_option(
        parser, "compare the detector and FlowVerify on these runtimes (torch always)", default=None
    )
    parser.add_argument(
        "--compare",
        type=named_layer,
        nargs="+",
        help="NAME=JSON: FlowVerify with these verify settings over the shipped ones too",
    )
    parser.add_argument(
        "--scales", type=float, nargs="+", help="time Detector(scales=...) against the shipped"
    )
    parser.add_argument(
        "--weights", help="time these detector weights (a name or a file) against the shipped"
    )
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        help="time Detector(precision=...) (its arithmetic's dtype) against the shipped",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="with --scales/--weights/--precision: calls per detector and image, the order "
        "alternating; the paired ratio is the median over images of their medians' ratio",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    bench = Path(args.bench)
    templates = load_templates(bench / f"objects_{args.split}.json")[: args.objects]
    objects = load_objects(templates, bench)
    images = read_json(bench / args.split / "gt.json")["images"][: args.images + 1]
    if args.runtimes:
        _runtimes(args, objects, images, bench)
        return
    if args.scales or args.weights or args.precision:
        _against(args, objects, images, bench)
        return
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
    for name, layer in args.compare or ():  # other settings, in the same run
        config = VerifyConfig.from_dict(layer, VerifyConfig.shipped())
        verifiers[f"FlowVerify, {name}"] = Verifier(objects, "flowmatchnet", config)
    for v in verifiers.values():
        v.prepare(objects)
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
    detect_ms = median_ms(times["detect"])
    print(
        f"{len(objects)} enrolled objects (enrolment {enroll_s:.2f} s), {len(times['detect'])} "
        f"images of {images[0]['width']} x {images[0]['height']}, {args.threads} threads, "
        f"top-{args.top_k} detections verified"
    )
    print("| step | median per image | x detector |")
    print("|---|---|---|")
    print(f"| detector | {detect_ms:.0f} ms | 1.00 |")
    for name in verifiers:
        ms = median_ms(times[name])
        print(f"| {name} ({args.top_k} detections) | {ms:.0f} ms | {ms / detect_ms:.2f} |")
    print(f"peak resident memory: {peak:.0f} MB (the detector and every verifier above loaded)")
    figures = {name: median_ms(times[name]) for name in times}
    write_results("bench_detect", vars(args), {"median_ms_per_image": figures, "peak_mb": peak})


if __name__ == "__main__":
    main()
