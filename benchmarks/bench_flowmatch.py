"""Latency of matching one crop against 15 cached template viewpoints, next to SIFT, same run.

    python benchmarks/bench_flowmatch.py [--weights flowmatchnet-s1] [--runs 30] [--threads 2]
        [--crops 10] [--runtimes torch onnx openvino]

Pairs are stage-1 validation pairs (real photos). Reports the median over ``--runs`` after three
warm-up runs, and the process's peak resident memory. With ``--runtimes``, FlowMatchNet runs on
each (:mod:`flowverify.match.runtime`), the runtimes interleaved call by call in one process,
with their times as ratios to torch's in the same runs and the largest flow difference, and
each network stage's time on each runtime.

Also: is one batched pass over the ``--crops`` detections of an image faster than a pass per
detection? The network's stages (crop encoder, coarse level over 15 viewpoints, refinement of
each crop's top 3) run once per crop, and once for all crops together (the crops as one batch,
their 15 viewpoints each as one coarse batch, every crop's top 3 as one refinement batch), the
same arithmetic; printed: ms per crop of each stage both ways, and the largest difference of
the refined flow between them.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import cv2
import torch

from _harness import add_runtime_option, compared, repeat_ms, write_results
from flowverify.io import shared_data_dir
from flowverify.match.api import SIZE, FlowMatchNet
from flowverify.match.backbone import normalise
from flowverify.match.baselines import SiftMatcher
from flowverify.match.flowmatchnet import CropSide, TemplateSide
from flowverify.match.training.pairs import stage1_pairs


def _interleaved_ms(funcs: dict, runs: int, clock=time.perf_counter) -> dict[str, float]:
    """Median ms per call of each function, called in turn (the order rotating) ``runs`` times
    after three warm-up rounds: on a shared machine every one meets the same load. ``clock``:
    wall time, or ``time.process_time`` (this process's CPU time, which leaves out the time
    others' processes ran)."""
    names = list(funcs)
    times: dict[str, list[float]] = {k: [] for k in names}
    for r in range(runs + 3):
        for k in names[r % len(names) :] + names[: r % len(names)]:
            t0 = clock()
            funcs[k]()
            if r >= 3:
                times[k].append(clock() - t0)
    return {k: 1000 * statistics.median(v) for k, v in times.items()}


def _runtimes(args, samples, crop, run_sift) -> None:
    """FlowMatchNet on each of ``args.runtimes``, interleaved with SIFT (see the module
    docstring); every call encodes its crop, as a new detection would."""
    import numpy as np

    nets = {r: FlowMatchNet.from_pretrained(args.weights, runtime=r) for r in args.runtimes}
    prepared = {
        r: [n.prepare_template(s["template"], s["mask"]) for s in samples[:15]]
        for r, n in nets.items()
    }
    funcs = {"SIFT": run_sift}
    for r, n in nets.items():
        funcs[f"{r}, all"] = _fresh(lambda n=n, r=r: n.match_prepared(prepared[r], crop), nets)
        funcs[f"{r}, top 3"] = _fresh(lambda n=n, r=r: n.match_prepared(prepared[r], crop, 3), nets)
    _stage_times(nets, prepared, crop, args.runs)
    ms = _interleaved_ms(funcs, args.runs, time.process_time)
    ref = nets["torch"].match_prepared(prepared["torch"], crop)
    print(
        f"\nruntimes, {args.threads} threads, interleaved, median of {args.runs} runs, "
        "CPU time of this process"
    )
    print(f"SIFT (crop keypoints + 15 matchings + RANSAC): {ms['SIFT']:.1f} ms")
    print(
        "| runtime | all 15 refined, ms | × torch | top 3 refined, ms | × torch | × SIFT "
        "| flow vs torch, px |"
    )
    print("|---|---|---|---|---|---|---|")
    for r, n in nets.items():
        got = n.match_prepared(prepared[r], crop)
        diff = max(
            float(np.abs(a.crop_xy - b.crop_xy).max()) for a, b in zip(ref, got, strict=True)
        )
        a, b = ms[f"{r}, all"], ms[f"{r}, top 3"]
        print(
            f"| {r} | {a:.1f} | {a / ms['torch, all']:.2f} | {b:.1f} | "
            f"{b / ms['torch, top 3']:.2f} | {b / ms['SIFT']:.2f} | {diff:.2g} |"
        )


def _stage_times(nets: dict, prepared: dict, crop, runs: int) -> None:
    """ms per call of each network stage on each runtime, interleaved: the crop encoder (with
    the decoders' crop side), the template encoder (enrolment), the coarse decoder over the 15
    viewpoints and the refinement decoder over the 3 most confident."""
    import numpy as np

    from flowverify.match.backbone import normalise
    from flowverify.match.flowmatchnet import TemplateSide

    square = np.ascontiguousarray(cv2.resize(crop, (SIZE, SIZE), interpolation=cv2.INTER_AREA))
    image = normalise(torch.from_numpy(square).permute(2, 0, 1)[None])
    mask = torch.ones(1, 1, SIZE, SIZE)
    top = torch.arange(3)
    funcs = {}
    with torch.inference_mode():
        for r, n in nets.items():
            st = n.stages
            _, cs = st.crop(image)
            ts = TemplateSide.cat([t.side for t in prepared[r]])
            fine = TemplateSide.cat([t.side for t in prepared[r][:3]])
            xy16, _, z = st.coarse(ts, cs)
            funcs[("crop encoder", r)] = lambda st=st: st.crop(image)
            funcs[("template encoder", r)] = lambda st=st: st.template(image, mask)
            funcs[("coarse, 15 viewpoints", r)] = lambda st=st, ts=ts, cs=cs: st.coarse(ts, cs)
            funcs[("refinement, 3 viewpoints", r)] = lambda st=st, ts=fine, cs=cs, xy=xy16, z=z: (
                st.refine(ts, cs, xy[top], z[top])
            )
        ms = _interleaved_ms(funcs, runs, time.process_time)
    names = list(nets)
    header = ["stage, ms (CPU time)", *names, *(f"{r} / torch" for r in names[1:])]
    print()
    print("| " + " | ".join(header) + " |")
    print("|---|" + "---|" * (2 * len(names) - 1))
    for stage in dict.fromkeys(k[0] for k in funcs):
        row = [ms[(stage, r)] for r in names]
        ratios = [f"{v / row[0]:.2f}" for v in row[1:]]
        print(f"| {stage} | " + " | ".join([*(f"{v:.1f}" for v in row), *ratios]) + " |")


def _fresh(func, nets):
    """``func`` with every net's last-crop cache cleared first (each call encodes its crop)."""

    def call():
        for n in nets.values():
            n._last_crop = None
        return func()

    return call


def _each(cs: CropSide, n: int) -> CropSide:
    """Every crop's side repeated ``n`` times (one per template it meets)."""
    return CropSide(
        cs.c16.repeat_interleave(n, 0),
        cs.cp16.repeat_interleave(n, 0),
        cs.c8.repeat_interleave(n, 0),
        cs.c4.repeat_interleave(n, 0),
    )


def _stages(net, templates, crops: list, k: int = 3) -> tuple[list[float], torch.Tensor]:
    """The network's stages on ``crops`` in one batch: (seconds of encoder, coarse, refine), and
    the refined stride-4 flows of each crop's top ``k`` viewpoints (by coarse confidence)."""
    m, v, d = net.module, len(templates), len(crops)
    with torch.inference_mode():
        x = torch.cat(
            [
                normalise(torch.from_numpy(cv2.resize(c, (SIZE, SIZE))).permute(2, 0, 1)[None])
                for c in crops
            ]
        )
        t0 = time.perf_counter()
        fc = m.encode(x)
        t1 = time.perf_counter()
        cs = m.crop_side(fc)
        ts = TemplateSide.cat([t.side for t in templates] * d)
        xy16, conf16, z = m.coarse(ts, _each(cs, v))
        m16 = ts.m16
        score = (torch.sigmoid(conf16) * m16).sum((1, 2, 3)) / m16.sum((1, 2, 3))
        top = torch.topk(score.view(d, v), k, dim=1).indices.sort(dim=1).values
        idx = (top + torch.arange(d)[:, None] * v).flatten()
        t2 = time.perf_counter()
        crops_k = _each(cs, k)
        fine = m.refine(ts[idx], crops_k, xy16[idx], z[idx])
        t3 = time.perf_counter()
    return [t1 - t0, t2 - t1, t3 - t2], fine[-1][1]


def _batching(net, templates, crops: list, runs: int) -> None:
    """Per-crop passes against one batched pass (see the module docstring)."""
    import numpy as np

    per, batched = [], []
    for r in range(runs + 1):
        one = [_stages(net, templates, [c]) for c in crops]
        together = _stages(net, templates, crops)
        if r:  # the first is a warm-up
            per.append(np.sum([t for t, _ in one], axis=0))
            batched.append(together[0])
    flows = torch.cat([f for _, f in one])
    diff = float((flows - together[1]).abs().max())
    per, batched = np.median(per, axis=0), np.median(batched, axis=0)
    print(f"\n{len(crops)} crops of one image, 15 viewpoints each, top 3 refined; ms per crop")
    print("| stage | a pass per crop | one batched pass | batched / per crop |")
    print("|---|---|---|---|")
    for name, a, b in zip(("encoder", "coarse", "refine"), per, batched, strict=True):
        print(
            f"| {name} | {1000 * a / len(crops):.1f} | {1000 * b / len(crops):.1f} | {b / a:.2f} |"
        )
    a, b = per.sum(), batched.sum()
    print(
        f"| **total** | {1000 * a / len(crops):.1f} | {1000 * b / len(crops):.1f} | {b / a:.2f} |"
    )
    print(f"largest difference of the refined flows: {diff:.2g} px (network frame)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default="flowmatchnet-s1")
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--crops", type=int, default=10, help="detections batched per image")
    parser.add_argument(
        "--data",
        default=shared_data_dir(),
    )
    add_runtime_option(
        parser, "also compare FlowMatchNet on these runtimes (torch, the baseline, always)"
    )
    parser.add_argument("--runtimes-only", action="store_true", help="only the runtimes' table")
    args = parser.parse_args()
    args.runtimes = compared(args.runtimes)
    torch.set_num_threads(args.threads)
    pairs = stage1_pairs(args.data, "val", seed=0)
    samples = [pairs.sample(i) for i in range(15 + args.crops)]
    net = FlowMatchNet.from_pretrained(args.weights, threads=args.threads)
    templates = [net.prepare_template(s["template"], s["mask"]) for s in samples[:15]]
    crop = samples[15]["crop"]
    sift = SiftMatcher()
    sift_templates = [sift.describe(s["template"], s["mask"]) for s in samples[:15]]

    def run_sift():
        c = sift.describe(crop)
        for t in sift_templates:
            sift.dense_homography_flow(t, c, t[0][:1] if len(t[0]) else t[0])

    if args.runtimes_only:
        _runtimes(args, samples, crop, run_sift)
        return
    rows = [
        (
            "FlowMatchNet, all 15 viewpoints refined",
            repeat_ms(lambda: net.match_prepared(templates, crop), args.runs),
        ),
        (
            "FlowMatchNet, 15 coarse + top 3 refined",
            repeat_ms(lambda: net.match_prepared(templates, crop, refine_top_k=3), args.runs),
        ),
        (
            "SIFT: crop keypoints + 15 ratio-test matchings + RANSAC",
            repeat_ms(run_sift, args.runs),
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
    write_results("bench_flowmatch", vars(args), {"ms_per_detection": dict(rows)})
    _batching(net, templates, [s["crop"] for s in samples[15:]], max(3, args.runs // 5))
    if args.runtimes != ["torch"]:
        _runtimes(args, samples, crop, run_sift)


if __name__ == "__main__":
    main()
