"""Detections verified per second: the local engine (``--jobs 1``, ``--jobs 2``) against the Ray
engine (1 and 2 actors), on the same detections, in one run.

    python benchmarks/bench_scale.py [--dets 200] [--viewpoints 15] [--json out.json]

The input: the tiny eth80 benchmark (generated into a temporary folder from the shared data,
val and test splits, 16 scenes), the shipped detector's top ``--top`` boxes per scene, and the
first ``--dets`` of them (whole images). Each engine verifies them with FlowVerify (the shipped
rule, verdict mode: what ``flowverify verify`` does by default) through the library call the CLI
makes (``engine.verify``). Wall time per engine includes its start: forking the pool, or
creating the actors, each loading FlowMatchNet and preparing the templates; Ray's own start
(``ray.init`` of a private 2-CPU instance) is timed apart, once. The Ray rows also give the
compute time alone (after the actors are up).

Printed: a markdown table (detections per second, wall seconds, Ray's overhead as the ratio of
its wall time to the local engine's with as many workers), whether each engine's verdicts are
byte-identical to ``--jobs 2``'s, and the core-hours a 1,000,000-box audit would take at the
measured rate of Ray with 2 actors (each actor holds one core).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path


def _inputs(tmp: Path, data: str, top: int, n_dets: int):
    """The benchmark, its images and the first ``n_dets`` detections (whole images)."""
    from flowverify.cli import main
    from flowverify.formats.atomic import read_json

    bench = tmp / "eth80-tiny"
    args = ["bench", "generate", "--family", "eth80", "--preset", "tiny", "--out", str(bench)]
    assert main([*args, "--data", data, "--splits", "val", "test"]) == 0
    images, records = [], []
    for split in ("test", "val"):
        gt = read_json(bench / split / "gt.json")
        images += gt["images"]
        out = tmp / f"dets_{split}.json"
        cmd = ["detect", "--objects", str(bench / f"objects_{split}.json")]
        cmd += ["--coco", str(bench / split / "gt.json"), "--image-root", str(bench)]
        assert main([*cmd, "--top-k", str(top), "-o", str(out)]) == 0
        for r in read_json(out):  # unique ids across the splits
            records.append(dict(r, id=len(records) + 1))
    keep, seen = [], []
    for r in records:
        if r["image_id"] not in seen:
            if len(keep) >= n_dets:
                break
            seen.append(r["image_id"])
        keep.append(r)
    keep = keep[:n_dets]
    (tmp / "images.json").write_text(json.dumps({"images": images}))
    (tmp / "dets.json").write_text(json.dumps(keep))
    return bench, tmp / "images.json", tmp / "dets.json"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dets", type=int, default=200, help="detections to verify")
    parser.add_argument("--top", type=int, default=13, help="detector boxes kept per scene")
    parser.add_argument("--viewpoints", type=int, default=None, help="default: all (15)")
    parser.add_argument("--data", default=None, help="shared data (default: as the CLI's)")
    parser.add_argument("--json", type=Path, help="write the raw results here")
    args = parser.parse_args()

    import ray

    from flowverify.engine.jobs import VerifySpec, encode_verdict
    from flowverify.engine.local import LocalEngine
    from flowverify.engine.ray_engine import RayEngine
    from flowverify.formats import load_detections
    from flowverify.formats.atomic import read_json
    from flowverify.io import shared_data_dir
    from flowverify.verify.batch import image_paths_from_coco

    tmp = Path(tempfile.mkdtemp(prefix="bench_scale_"))
    bench, images, dets_file = _inputs(tmp, args.data or shared_data_dir(), args.top, args.dets)
    dets = load_detections(dets_file)
    paths = image_paths_from_coco(read_json(images), bench)
    n_images = len(dets.by_image())
    spec = VerifySpec(str(bench / "objects_test.json"), "flowmatchnet", args.viewpoints)
    objects = read_json(bench / "objects_test.json")
    if any(o["category_id"] not in {x["category_id"] for x in objects} for o in dets.records):
        spec = None  # the val split's objects differ: one template list for both
    if spec is None:
        merged = {
            o["category_id"]: o
            for split in ("test", "val")
            for o in read_json(bench / f"objects_{split}.json")
        }
        (bench / "objects_both.json").write_text(json.dumps(list(merged.values())))
        spec = VerifySpec(str(bench / "objects_both.json"), "flowmatchnet", args.viewpoints)
    print(f"{len(dets)} detections on {n_images} images; {os.cpu_count()} CPUs", file=sys.stderr)

    rows, verdicts = [], {}

    def run(name: str, engine, workers: int) -> None:
        t0 = time.perf_counter()
        out, _ = engine.verify(spec, dets, paths, None if name.startswith("ray") else spec.build())
        wall = time.perf_counter() - t0
        engine.finish()
        verdicts[name] = json.dumps([encode_verdict(v) for v in out])
        row = {"engine": name, "workers": workers, "wall_s": wall, "dets_per_s": len(dets) / wall}
        if name.startswith("ray"):
            row["compute_s"] = engine.stats["compute_s"]
            row["startup_s"] = engine.stats["startup_s"]
        rows.append(row)
        print(f"{name}: {wall:.1f} s", file=sys.stderr)

    run("local --jobs 1", LocalEngine(jobs=1, progress=False), 1)
    run("local --jobs 2", LocalEngine(jobs=2, progress=False), 2)
    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="WARNING")
    ray_init_s = time.perf_counter() - t0
    try:
        for n in (1, 2):
            work = tmp / f"work{n}"
            run(
                f"ray, {n} actor{'s' * (n > 1)}",
                RayEngine(actors=n, work_dir=work, progress=False),
                n,
            )
    finally:
        ray.shutdown()

    local = {r["workers"]: r["wall_s"] for r in rows if r["engine"].startswith("local")}
    print(f"\n{len(dets)} detections, {n_images} images, FlowVerify (shipped rule, verdict mode)")
    print(f"ray.init: {ray_init_s:.1f} s (once, not in the rows)\n")
    print(
        "| engine | detections/s | wall s | Ray compute s (actors up) | wall / local same workers | verdicts = --jobs 2 |"
    )
    print("|---|---|---|---|---|---|")
    for r in rows:
        ratio = r["wall_s"] / local[r["workers"]]
        same = verdicts[r["engine"]] == verdicts["local --jobs 2"]
        compute = f"{r['compute_s']:.1f}" if "compute_s" in r else "-"
        print(
            f"| {r['engine']} | {r['dets_per_s']:.2f} | {r['wall_s']:.1f} | {compute} | "
            f"{ratio:.2f} | {'yes' if same else 'no'} |"
        )
    ray2 = next(r for r in rows if r["engine"] == "ray, 2 actors")
    core_hours = 1e6 / ray2["dets_per_s"] * ray2["workers"] / 3600
    print(
        f"\n1,000,000 boxes at Ray 2 actors' rate ({ray2['dets_per_s']:.2f}/s on 2 cores): "
        f"{core_hours:.0f} core-hours"
    )
    if args.json:
        args.json.write_text(
            json.dumps(
                {"rows": rows, "ray_init_s": ray_init_s, "core_hours_1m": core_hours}, indent=2
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
