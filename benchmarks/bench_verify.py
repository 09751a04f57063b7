"""FlowVerify's cost per detection by stage: paper / guided FRigid, score / verdict mode, SIFTVerify.

    python benchmarks/bench_verify.py --bench demo/bench/synthetic-small \\
        --dets demo/synthetic/test/detections.json [--images 8] [--threads 1 2] [--repeats 5] \\
        [--runtimes onnx openvino]

On the test split's detector output (``--dets``: COCO results of the split), for each thread
count (a fresh process with torch and BLAS limited to that many threads), the variants run
interleaved, image by image, ``--repeats`` times; every figure is the median over repeats of
milliseconds per detection:

* ``score, paper`` / ``score, guided``: score mode (``Verifier(all_scores=True)``, every test
  of every viewpoint, what tune and ablate need), FRigid with the paper's RANSAC
  (``checks.FRigid.sample = "paper"``: 600 random points, 200 uniform 8-point draws, one viewpoint at a
  time) or the guided one (``"guided"``: 256 stratified points, 32 confidence-guided draws,
  batched over viewpoints);
* ``verdict, paper`` / ``verdict, guided``: verdict mode (the default), which stops once the
  pass rule is decided and computes only the tests with a threshold;
* ``verdict, rule`` / ``verdict, relative-2026`` / ``verdict, absolute-2026``: verdict mode with
  each decision (the pass rule of thresholds; the probabilities, which score their checks on
  every viewpoint of every detection), all with the paper's FRigid;
* ``SIFTVerify``;
* with ``--runtimes onnx openvino``: ``score, paper, RUNTIME`` and ``verdict, paper, RUNTIME``,
  FlowMatchNet's graphs on ONNX Runtime / OpenVINO (:mod:`flowverify.match.runtime`), in the same
  interleaved runs; their verdicts are compared with torch's.

All FlowVerify variants share one matcher and its prepared templates (:meth:`Verifier.variant`);
the rule is ``--config`` (default: the shipped one).

Also: whether verdict mode's verdicts equal score mode's (they must; the run exits non-zero
otherwise), how many verdicts the guided FRigid changes against the paper's, peak memory.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _harness import add_json_option, add_runtime_option, compared, median_ms, write_results


def worker(args) -> dict:
    import torch

    from flowverify.formats.coco import Detections
    from flowverify.formats.templates import load_templates
    from flowverify.io import read_image
    from flowverify.verify.checks import all_checks
    from flowverify.verify.config import VerifyConfig
    from flowverify.verify.context import StageTimes
    from flowverify.verify.objects import load_objects
    from flowverify.verify.verifier import Verifier

    torch.set_num_threads(args.worker)
    bench = args.bench
    objects = load_objects(
        load_templates(bench / f"objects_{args.split}.json"), bench, args.viewpoints
    )
    gt = json.loads((bench / args.split / "gt.json").read_text())
    files = {im["id"]: bench / im["file_name"] for im in gt["images"]}
    by_image: dict = {}
    for d in json.loads(Path(args.dets).read_text()):
        if d["image_id"] in files and d["category_id"] in objects:
            by_image.setdefault(d["image_id"], []).append(
                {k: d[k] for k in ("image_id", "bbox", "category_id", "score")}
            )
    work = [
        (
            read_image(files[i]),
            Detections.from_records(sorted(d, key=lambda r: -r["score"])[: args.top]),
        )
        for i, d in list(by_image.items())[: args.images]
    ]
    n_dets = sum(len(d) for _, d in work)
    rule = VerifyConfig.named(args.config)
    cfg = VerifyConfig.from_dict({"refine_top_k": args.refine_top_k}, rule)
    flow = Verifier(objects, "flowmatchnet", cfg, weights=args.weights, runtime="torch")
    t0 = time.perf_counter()
    flow.prepare(objects)
    enrol = time.perf_counter() - t0  # FlowVerify's enrolment
    verifiers = {
        f"{mode}, {sample}": flow.variant(
            VerifyConfig.from_dict({"checks": {"FRigid": {"sample": sample}}}, cfg), mode == "score"
        )
        for mode in ("score", "verdict")
        for sample in ("paper", "guided")
    }
    # the two decisions, in verdict mode: the pass rule of thresholds and the probability
    decisions = {
        "rule": "paper",
        "relative-2026": "relative-2026",
        "absolute-2026": "absolute-2026",
    }
    for name, decision in decisions.items():
        paper = {"checks": {"FRigid": {"sample": "paper"}}, "decision": decision}
        verifiers[f"verdict, {name}"] = flow.variant(VerifyConfig.from_dict(paper, cfg), False)
    verifiers["SIFTVerify"] = Verifier(objects, "sift")
    verifiers["SIFTVerify"].prepare(objects)
    for runtime in _extra(args.runtimes):
        other = Verifier(objects, "flowmatchnet", cfg, weights=args.weights, runtime=runtime)
        other.prepare(objects)
        for mode in ("score", "verdict"):
            paper = VerifyConfig.from_dict({"checks": {"FRigid": {"sample": "paper"}}}, cfg)
            verifiers[f"{mode}, paper, {runtime}"] = other.variant(paper, mode == "score")
    variants = tuple(verifiers)
    runs: dict = {k: [] for k in variants}
    passed: dict = {}
    for r in range(args.repeats):
        order = variants[r % len(variants) :] + variants[: r % len(variants)]
        for v in verifiers.values():
            v.times = StageTimes()
        for j, (image, dets) in enumerate(work):
            print(
                f"\rrun {r + 1}/{args.repeats}, image {j + 1}/{len(work)}", end="", file=sys.stderr
            )
            for k in order:  # interleaved: every variant on the same image in turn
                v = verifiers[k]
                t = time.perf_counter()
                got = [x.passed for x in v.verify(image, dets)]
                v.times["total"] = v.times.get("total", 0.0) + time.perf_counter() - t
                passed.setdefault(k, []).extend(got if r == 0 else [])
        runs = {k: runs[k] + [dict(verifiers[k].times)] for k in variants}
    return {
        "variants": variants,
        "threads": args.worker,
        "detections": n_dets,
        "images": len(work),
        "viewpoints": args.viewpoints,
        "runs": runs,
        "passed": passed,
        "enrol_s_per_object": enrol / max(len(objects), 1),
        "stages": ["crop", "network", *all_checks()],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def _extra(runtimes: list[str]) -> list[str]:
    """The runtimes measured beside torch (always measured: the baseline)."""
    return compared(runtimes)[1:]


def _per_detection_ms(runs: list[dict], key: str, n: int) -> float | None:
    vals = [r[key] for r in runs if key in r]
    return median_ms(vals) / n if vals else None


def report(res: dict) -> None:
    n = res["detections"]
    runs = res["runs"]
    variants = res["variants"]
    print(
        f"\n### {res['threads']} thread(s): {n} detections on {res['images']} images, "
        f"{res['viewpoints']} viewpoints, median of {len(runs['SIFTVerify'])} runs "
        "(ms per detection)\n"
    )
    print("| stage | " + " | ".join(variants) + " |")
    print("|---|" + "---|" * len(variants))
    for stage in (*res["stages"], "total"):
        cells = []
        for k in variants:
            v = _per_detection_ms(runs[k], stage, n)
            cells.append("-" if v is None else f"{v:.1f}")
        if any(c != "-" for c in cells):
            label = f"**{stage}**" if stage == "total" else stage
            print(f"| {label} | " + " | ".join(cells) + " |")
    fits = [
        "-" if not runs[k] or "#FRigid" not in runs[k][0] else f"{runs[k][0]['#FRigid'] / n:.1f}"
        for k in variants
    ]
    print("| FRigid fits per detection | " + " | ".join(fits) + " |")
    total = {k: _per_detection_ms(runs[k], "total", n) for k in variants}
    print(
        "| × SIFTVerify | "
        + " | ".join(f"{total[k] / total['SIFTVerify']:.2f}" for k in variants)
        + " |"
    )
    print(
        "| speed-up vs score, paper | "
        + " | ".join(f"{total['score, paper'] / total[k]:.2f}" for k in variants)
        + " |"
    )
    print(
        "| × verdict, rule | "
        + " | ".join(f"{total[k] / total['verdict, rule']:.2f}" for k in variants)
        + " |"
    )
    torch_ratio = [
        "-"
        if k == "SIFTVerify"
        else f"{total[k] / total[k.rsplit(', ', 1)[0]]:.2f}"
        if k.count(",") == 2
        else "1.00"
        for k in variants
    ]
    print("| × torch, same mode | " + " | ".join(torch_ratio) + " |")
    p = res["passed"]
    same = all(p[f"verdict, {s}"] == p[f"score, {s}"] for s in ("paper", "guided"))
    changed = sum(a != b for a, b in zip(p["score, guided"], p["score, paper"], strict=True))
    print(
        f"\nverdict mode = score mode on all {n} verdicts (both FRigid): {same}; passing: "
        + ", ".join(f"{k} {sum(p[k])}" for k in variants)
        + f"; guided vs paper FRigid verdicts differ on {changed}"
    )
    for k in variants:
        if k.count(",") == 2:
            differ = sum(a != b for a, b in zip(p[k], p[k.rsplit(", ", 1)[0]], strict=True))
            print(f"{k}: {differ} of {n} verdicts differ from torch's")
    print(
        f"enrolment {1000 * res['enrol_s_per_object']:.0f} ms per object; "
        f"peak RSS {res['peak_rss_mb']:.0f} MB"
    )
    if not same:
        raise SystemExit("verdict mode disagrees with score mode")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, required=True)
    parser.add_argument("--dets", type=Path, required=True, help="COCO results on the split")
    parser.add_argument("--split", default="test")
    parser.add_argument("--images", type=int, default=8, help="first N images with detections")
    parser.add_argument("--top", type=int, default=10, help="an image's N best detections")
    parser.add_argument("--viewpoints", type=int, default=15)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--refine-top-k", type=int, default=3)
    parser.add_argument(
        "--weights", default=None, help="FlowMatchNet weights (default: the config's)"
    )
    parser.add_argument("--config", default=None, help="verify config: default, paper or a file")
    add_runtime_option(parser, "FlowMatchNet's runtimes measured beside torch (the baseline)")
    parser.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    add_json_option(parser)
    args = parser.parse_args()
    if args.worker:
        args.json.write_text(json.dumps(worker(args)))
        return
    if args.repeats < 1 or args.images < 1:
        raise SystemExit("--repeats and --images must be at least 1")
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    results = []
    for threads in args.threads:
        env = dict(os.environ)
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = str(threads)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "r.json"
            cmd = [
                sys.executable,
                __file__,
                *sys.argv[1:],
                "--worker",
                str(threads),
                "--json",
                str(out),
            ]
            subprocess.run(cmd, env=env, check=True)
            results.append(json.loads(out.read_text()))
        report(results[-1])
    print(f"\nload average after: {os.getloadavg()[0]:.1f}")
    write_results("bench_verify", vars(args), results, args.json)


if __name__ == "__main__":
    main()
