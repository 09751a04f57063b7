"""Where the default verification of a detection spends its time: FLOPs and attained GFLOP/s
per network stage against the machine's measured matmul peak, and the share of the time of
each stage, each check and the rest (Python).

    python benchmarks/profile_verify.py --bench demo/bench/synthetic-small [--split test]
        [--detections 40] [--viewpoints 15] [--threads 2] [--repeats 3] [--config default]
        [--all-scores]

The detections: the split's ground-truth boxes, each claimed for its own object and for the next
enrolled one (half of them right), on the first images until ``--detections``; FlowVerify with
``--config`` (the shipped default unless named) on PyTorch in verdict mode, as ``verify`` runs
(``--all-scores``: score mode, every check of every viewpoint, as the demo's stages and ``tune``
run).
The network's stages (FlowMatchNet's ``crop`` encoder, ``coarse`` and ``refine`` decoders, the
verification ``head``) are wrapped to time them and, on a first pass, to count their FLOPs
(``torch.utils.flop_counter``: convolutions and matrix products); the template side is prepared
once per viewpoint at enrolment and reported apart. The checks' times are the verifier's own
(``Verifier.times``); "the rest" is the total less the stages and checks: crops, resizing,
sampling the flow maps, building each check's inputs, the decision. The peak: a float32
2048 x 2048 matrix product at the same threads, in the same run; SIFTVerify (its shipped
settings) is timed on the same detections in the same run, the yardstick of the ratio.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

import _harness
from flowverify.formats.coco import Detections
from flowverify.formats.templates import load_templates
from flowverify.io import read_image
from flowverify.verify.config import VerifyConfig
from flowverify.verify.context import StageTimes
from flowverify.verify.objects import load_objects
from flowverify.verify.verifier import Verifier

STAGES = ("crop encoder", "coarse decoder", "refinement decoder", "head")


def matmul_peak(threads: int, n: int = 2048, repeats: int = 5) -> float:
    """GFLOP/s of a float32 ``n x n`` matrix product at ``threads``."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    ms = _harness.repeat_ms(lambda: a @ b, repeats, warmup=2)
    return 2 * n**3 / (ms / 1000) / 1e9


class Meter:
    """Wraps a callable: its wall seconds and calls, and (while ``counting``) its FLOPs."""

    def __init__(self, func):
        self.func, self.seconds, self.calls, self.flops, self.counting = func, 0.0, 0, 0, False

    def __call__(self, *args, **kwargs):
        if self.counting:
            counter = FlopCounterMode(display=False)
            with counter:
                out = self.func(*args, **kwargs)
            self.flops += counter.get_total_flops()
            self.calls += 1
            return out
        t0 = time.perf_counter()
        out = self.func(*args, **kwargs)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return out


def claims(bench: Path, split: str, objects: dict, wanted: int) -> list:
    """``[(image, Detections)]``: each ground-truth box claimed for its object and the next."""
    gt = json.loads((bench / split / "gt.json").read_text())
    ids = sorted(objects)
    by_image: dict = {}
    for a in gt["annotations"]:
        if a.get("iscrowd") or a["category_id"] not in objects:
            continue
        other = ids[(ids.index(a["category_id"]) + 1) % len(ids)]
        for cat, score in ((a["category_id"], 0.9), (other, 0.5)):
            rec = {"image_id": a["image_id"], "bbox": a["bbox"], "category_id": cat}
            by_image.setdefault(a["image_id"], []).append(rec | {"score": score})
    files = {im["id"]: bench / im["file_name"] for im in gt["images"]}
    work, n = [], 0
    for image_id, recs in by_image.items():
        if n >= wanted:
            break
        recs = recs[: wanted - n]
        work.append((read_image(files[image_id]), Detections.from_records(recs, "<claims>")))
        n += len(recs)
    return work


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    bench = args.bench
    objects = load_objects(
        load_templates(bench / f"objects_{args.split}.json"), bench, args.viewpoints
    )
    work = claims(bench, args.split, objects, args.detections)
    n = sum(len(d) for _, d in work)
    config = VerifyConfig.named(args.config, "flowmatchnet")
    verifier = Verifier(
        objects, "flowmatchnet", config, runtime="torch", all_scores=args.all_scores
    )
    net = verifier.backend.net
    meters = {
        "crop encoder": Meter(net.stages.crop),
        "coarse decoder": Meter(net.stages.coarse),
        "refinement decoder": Meter(net.stages.refine),
    }
    net.stages.crop, net.stages.coarse, net.stages.refine = (
        meters["crop encoder"],
        meters["coarse decoder"],
        meters["refinement decoder"],
    )
    head = verifier.backend.head
    meters["head"] = Meter(head.point_probabilities)
    head.point_probabilities = meters["head"]
    template = Meter(net.stages.template)
    net.stages.template = template
    template.counting = True
    verifier.prepare(objects)
    views = template.calls
    # a first pass counts each stage's FLOPs (and warms up); then the timed passes
    for m in meters.values():
        m.counting = True
    for image, dets in work:
        verifier.verify(image, dets)
    flops = {k: m.flops for k, m in meters.items()}
    calls = {k: m.calls for k, m in meters.items()}
    totals, checks = [], []
    seconds = {k: [] for k in meters}
    for _ in range(args.repeats):
        for m in meters.values():
            m.counting, m.seconds = False, 0.0
        verifier.times = StageTimes()
        t0 = time.perf_counter()
        for image, dets in work:
            verifier.verify(image, dets)
        totals.append(time.perf_counter() - t0)
        for k, m in meters.items():
            seconds[k].append(m.seconds)
        checks.append({k: v for k, v in verifier.times.items() if not k.startswith("#")})
    best = int(np.argsort(totals)[len(totals) // 2])  # the median run, whole
    # SIFTVerify (the yardstick) on the same detections, its shipped settings, the same repeats
    sift = Verifier(objects, "sift")
    sift.prepare(objects)
    for image, dets in work:
        sift.verify(image, dets)
    sift_s = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        for image, dets in work:
            sift.verify(image, dets)
        sift_s.append(time.perf_counter() - t0)
    peak = matmul_peak(args.threads)
    return {
        "detections": n,
        "images": len(work),
        "viewpoints": args.viewpoints,
        "threads": args.threads,
        "config": config.decision,
        "mode": "score" if args.all_scores else "verdict",
        "peak_gflops": peak,
        "total_s": totals[best],
        "sift_s": float(np.median(sift_s)),
        "stage_s": {k: seconds[k][best] for k in meters},
        "stage_flops": flops,
        "stage_calls_per_detection": {k: calls[k] / n for k in meters},
        "checks_s": {k: v for k, v in checks[best].items() if k not in ("crop", "network")},
        "crop_s": checks[best].get("crop", 0.0),
        "template_flops_per_view": template.flops / max(views, 1),
    }


def report(res: dict) -> None:
    n, peak, total = res["detections"], res["peak_gflops"], res["total_s"]
    print(
        f"\n{n} detections on {res['images']} images, {res['viewpoints']} viewpoints, "
        f"{res['threads']} thread(s), decision {res['config']}, {res.get('mode', 'verdict')} mode; matmul peak {peak:.1f} GFLOP/s; "
        f"total {1000 * total / n:.1f} ms per detection; SIFTVerify on the same detections "
        f"{1000 * res['sift_s'] / n:.1f} ms ({total / res['sift_s']:.1f}x)\n"
    )
    print(
        "| stage | calls / detection | ms / detection | share | GFLOP / detection | GFLOP/s | of peak |"
    )
    print("|---|---|---|---|---|---|---|")
    accounted = 0.0
    for k in STAGES:
        s, f = res["stage_s"][k], res["stage_flops"][k]
        accounted += s
        rate = f / s / 1e9 if s else 0.0
        print(
            f"| {k} | {res['stage_calls_per_detection'][k]:.2f} | {1000 * s / n:.1f} | "
            f"{s / total:.1%} | {f / n / 1e9:.3f} | {rate:.1f} | {rate / peak:.0%} |"
        )
    for k, s in sorted(res["checks_s"].items(), key=lambda kv: -kv[1]):
        accounted += s
        print(f"| check {k} | | {1000 * s / n:.1f} | {s / total:.1%} | | | |")
    rest = total - accounted
    print(
        f"| the rest (crops, sampling, inputs, decision: Python) | | {1000 * rest / n:.1f} | {rest / total:.1%} | | | |"
    )
    print(
        f"\nTemplate side (at enrolment, once per viewpoint): "
        f"{res['template_flops_per_view'] / 1e9:.3f} GFLOP per viewpoint."
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bench", type=Path, required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--detections", type=int, default=40)
    parser.add_argument("--viewpoints", type=int, default=15)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--config", default="default")
    parser.add_argument(
        "--all-scores", action="store_true", help="score mode: every check of every viewpoint"
    )
    _harness.add_json_option(parser)
    args = parser.parse_args()
    res = run(args)
    report(res)
    _harness.write_results("profile_verify", vars(args), res, args.json)


if __name__ == "__main__":
    main()
