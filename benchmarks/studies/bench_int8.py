"""FlowMatchNet's graphs in int8 (ONNX Runtime's post-training quantization) against float32.

    python benchmarks/studies/bench_int8.py --calib B_TRAIN --bench B --dets D [--split val]
        [--calib-images 12] [--images 10] [--threads 1] [--repeats 3] [--keep DIR]

* **Calibration** on training crops only: the ground-truth boxes of the first
  ``--calib-images`` images of ``--calib``'s train split, verified against its train objects
  with FlowMatchNet on ONNX Runtime; every input of the crop, coarse and refinement graphs is
  kept, and each graph is quantized statically (QDQ; weights int8 per channel, activations
  uint8, min-max ranges; Conv and MatMul), after ONNX Runtime's pre-processing.
* **Speed**, per graph: float32 and int8 sessions in one process on the same inputs (those of
  ``--bench``'s split, never the calibration's), interleaved, median of ``--repeats``; and per
  detection, the shipped verifier on both.
* **Agreement** on ``--bench``'s split (``--dets``, its detector output; the first ``--images``
  images): the shipped verdicts that differ, the largest change of a probability, and each
  test's AUROC (its best viewpoint; the detections matched to a ground-truth box against the
  others) in score mode on both. The issue's bar to ship int8: 99.5 % of verdicts the same and
  every AUROC within 0.005, and faster.

``--keep DIR`` keeps the quantized graphs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from flowverify.evaluate.auroc import auroc
from flowverify.evaluate.coco_eval import CocoEvaluator
from flowverify.experiments.stages import load_split_objects
from flowverify.formats.coco import Detections, load_detections, load_ground_truth
from flowverify.io import read_image
from flowverify.match import stages
from flowverify.match.onnx_export import read_manifest
from flowverify.match.runtime import Graph
from flowverify.verify.batch import image_paths_from_coco
from flowverify.verify.probability import best_viewpoint_scores
from flowverify.verify.verifier import Verifier

GRAPHS = ("crop", "coarse", "refine")


def _inputs(name: str, args: tuple) -> list[np.ndarray]:
    """A stage's arguments as its graph's inputs (:class:`flowverify.match.stages.GraphStages`)."""
    if name == "crop":
        return [args[0].numpy()]
    if name == "coarse":
        ts, cs = args
        return [x.numpy() for x in (ts.t16, ts.pre16, cs.c16, cs.cp16)]
    ts, cs, xy16, hidden = args
    return [x.numpy() for x in (ts.t8, ts.pre8, ts.t4, ts.pre4, cs.c8, cs.c4, xy16, hidden)]


class Recorder:
    """Keeps every input of the graphs while installed (wraps GraphStages' methods)."""

    def __init__(self):
        self.kept = {g: [] for g in GRAPHS}
        self._saved = {}

    def __enter__(self):
        for g in GRAPHS:
            method = getattr(stages.GraphStages, g)
            self._saved[g] = method

            def wrapped(obj, *a, _g=g, _m=method):
                self.kept[_g].append([np.array(x, copy=True) for x in _inputs(_g, a)])
                return _m(obj, *a)

            setattr(stages.GraphStages, g, wrapped)
        return self

    def __exit__(self, *exc):
        for g, method in self._saved.items():
            setattr(stages.GraphStages, g, method)


def _split(bench: Path, split: str):
    """A split's ground truth, its images' paths and its objects."""
    gt = load_ground_truth(bench / split / "gt.json")
    return gt, image_paths_from_coco(gt.dataset, bench), load_split_objects(bench, split)


def calibrate(args) -> dict:
    """Every graph input of verifying the train split's ground-truth boxes."""
    gt, files, objects = _split(args.calib, "train")
    v = Verifier(objects, runtime="onnx")
    v.prepare(objects)
    with Recorder() as rec:
        for image_id in gt.image_ids[: args.calib_images]:
            records = [
                {"image_id": image_id, "bbox": box.tolist(), "category_id": int(cat), "score": 1.0}
                for img, cat, box, crowd in zip(
                    gt.ann_image_ids,
                    gt.ann_category_ids,
                    gt.ann_boxes_xywh,
                    gt.ann_iscrowd,
                    strict=True,
                )
                if img == image_id and not crowd
            ]
            if records:
                v.verify(read_image(files[image_id]), Detections.from_records(records))
    return rec.kept


def quantize(folder: Path, kept: dict, out: Path) -> None:
    """``out``: a copy of the exported graphs' folder with the crop, coarse and refinement graphs
    quantized (its manifest unchanged: the same file names)."""
    import onnxruntime as ort
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quant_pre_process,
        quantize_static,
    )

    shutil.copytree(folder, out)
    manifest = read_manifest(folder)
    for g in GRAPHS:
        path = out / manifest["graphs"][g]["file"]
        names = [i.name for i in ort.InferenceSession(str(path)).get_inputs()]

        class Reader(CalibrationDataReader):
            def __init__(self, rows=kept[g], names=names):
                self.rows, self.names = iter(rows), names

            def get_next(self):
                row = next(self.rows, None)
                return None if row is None else dict(zip(self.names, row, strict=True))

        pre = path.with_suffix(".pre.onnx")
        quant_pre_process(str(path), str(pre), skip_symbolic_shape=True)
        quantize_static(
            str(pre),
            str(path),
            Reader(),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=["Conv", "MatMul"],
        )
        pre.unlink()


def graph_speed(folder: Path, int8: Path, kept: dict, repeats: int) -> dict:
    """ms per call of each graph, float32 and int8 in turn on the same inputs, and the largest
    difference of their outputs."""
    manifest = read_manifest(folder)
    out = {}
    for g in GRAPHS:
        file = manifest["graphs"][g]["file"]
        both = {"float32": Graph(folder / file, "onnx"), "int8": Graph(int8 / file, "onnx")}
        rows = [[torch.from_numpy(x) for x in row] for row in kept[g]]
        times = {k: [] for k in both}
        for _ in range(repeats):
            for k, graph in both.items():
                t = time.perf_counter()
                results = [graph(*row) for row in rows]
                times[k].append((time.perf_counter() - t) / len(rows))
                if k == "float32":
                    ref = results
        diff = max(
            float((a - b).abs().max())
            for r, q in zip(ref, results, strict=True)
            for a, b in zip(r, q, strict=True)
        )
        ms = {k: 1000 * float(np.median(v)) for k, v in times.items()}
        out[g] = {**ms, "ratio": ms["int8"] / ms["float32"], "max_output_difference": diff}
    return out


def agreement(args, folder: Path, int8: Path) -> tuple[dict, dict]:
    """Verdicts, probabilities, per-test AUROC and ms per detection, float32 against int8;
    and the graph inputs seen on the way (for :func:`graph_speed`)."""
    gt, files, objects = _split(args.bench, args.split)
    dets = load_detections(args.dets, gt)
    groups = list(dets.by_image().items())[: args.images]
    dets = dets.select([i for _, idx in groups for i in idx])
    variants = {}
    for name, graphs in (("float32", folder), ("int8", int8)):
        shipped = Verifier(objects, runtime="onnx")
        shipped.backend.net.stages = stages.GraphStages(graphs, "onnx")
        shipped.prepare(objects)
        variants[name] = (shipped, shipped.variant(all_scores=True))
    n, width = len(dets), max(len(o.images) for o in objects.values())
    prob = {k: np.zeros(n) for k in variants}
    passed = {k: np.zeros(n, bool) for k in variants}
    tables = {k: {} for k in variants}
    seconds = dict.fromkeys(variants, 0.0)
    with Recorder() as rec:
        for j, (image_id, idx) in enumerate(dets.by_image().items()):
            print(f"\rimage {j + 1}/{len(groups)}", end="", file=sys.stderr)
            image, mine = read_image(files[image_id]), dets.select(idx)
            for k, (shipped, scores) in variants.items():
                t = time.perf_counter()
                verdicts = shipped.verify(image, mine)
                seconds[k] += time.perf_counter() - t
                prob[k][idx] = [x.probability or 0.0 for x in verdicts]
                passed[k][idx] = [x.passed for x in verdicts]
                for x, i in zip(scores.verify(image, mine), idx, strict=True):
                    for test, row in x.scores.items():
                        t_ = tables[k].setdefault(test, np.full((n, width), np.nan))
                        t_[i, : len(row)] = row
    print(file=sys.stderr)
    flags = CocoEvaluator(gt, dets).match()
    right = flags.tp & flags.evaluated
    aurocs = {}
    for k in variants:
        best = best_viewpoint_scores(tables[k])
        aurocs[k] = {t: auroc(s[right], s[~right]) for t, s in best.items()}
    return {
        "detections": n,
        "verdicts_differ": int((passed["int8"] != passed["float32"]).sum()),
        "max_probability_change": float(np.abs(prob["int8"] - prob["float32"]).max()),
        "ms_per_detection": {k: 1000 * s / n for k, s in seconds.items()},
        "auroc": aurocs,
    }, {g: rows[:: max(1, len(rows) // 40)] for g, rows in rec.kept.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calib", type=Path, required=True, help="a benchmark with a train split")
    parser.add_argument("--bench", type=Path, required=True)
    parser.add_argument("--dets", type=Path, required=True, help="COCO results on the split")
    parser.add_argument("--split", default="val")
    parser.add_argument("--calib-images", type=int, default=12)
    parser.add_argument("--images", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--keep", type=Path, help="keep the int8 graphs' folder here")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    folder = Path(Verifier({}, runtime="onnx").backend.net.stages.folder)
    kept = calibrate(args)
    with tempfile.TemporaryDirectory() as tmp:
        int8 = Path(args.keep or tmp) / "int8"
        quantize(folder, kept, int8)
        del kept
        res, seen = agreement(args, folder, int8)
        res["graphs"] = graph_speed(folder, int8, seen, args.repeats)
    report(res)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


def report(res: dict) -> None:
    print("\n| graph | float32 ms | int8 ms | int8 / float32 | largest output difference |")
    print("|---|---|---|---|---|")
    for g, r in res["graphs"].items():
        print(
            f"| {g} | {r['float32']:.1f} | {r['int8']:.1f} | {r['ratio']:.2f} | "
            f"{r['max_output_difference']:.3g} |"
        )
    ms = res["ms_per_detection"]
    n = res["detections"]
    print(
        f"\nshipped verifier: {ms['float32']:.1f} ms per detection on float32, {ms['int8']:.1f} on "
        f"int8 ({ms['int8'] / ms['float32']:.2f}x); verdicts differ on {res['verdicts_differ']} "
        f"of {n} ({100 * (1 - res['verdicts_differ'] / n):.1f} % the same); largest probability "
        f"change {res['max_probability_change']:.3f}\n"
    )
    print("| test | AUROC float32 | AUROC int8 | difference |")
    print("|---|---|---|---|")
    a, b = res["auroc"]["float32"], res["auroc"]["int8"]
    for t in a:
        print(f"| {t} | {a[t]:.3f} | {b[t]:.3f} | {b[t] - a[t]:+.3f} |")


if __name__ == "__main__":
    main()
