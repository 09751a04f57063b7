"""Where FlowMatchNet's exported graphs spend their time on ONNX Runtime, operator by operator.

    python benchmarks/profile_graphs.py [--weights flowmatchnet-s2c] [--runs 20] [--threads 2]
        [--top 8] [--json FILE]

The default runtime's three per-crop graphs (``crop``: the encoder and the crop side; ``coarse``:
15 viewpoints; ``refine``: 3 viewpoints, the verifier's ``refine_top_k``) run on the inputs
a real match gives them: 15 templates and a crop of the stage-1 validation pairs (real photos),
the coarse level's output feeding the refinement. Each graph runs ``--runs`` times after three
warm-up runs in a session with ONNX Runtime's profiler on and the verifier's session settings
(:func:`flowverify.match.runtime.ort_options`); printed per graph: its median ms per call
(without the profiler, the same session settings), the kernel time by operator type, and its
``--top`` costliest nodes with their output shapes.
"""

from __future__ import annotations

import argparse
import collections
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from _harness import add_json_option, write_results
from flowverify.io import shared_data_dir
from flowverify.match.api import FlowMatchNet, _network_crop
from flowverify.match.backbone import normalise
from flowverify.match.flowmatchnet import COARSE_FIELDS, REFINE_FIELDS, TemplateSide
from flowverify.match.onnx_export import read_manifest
from flowverify.match.runtime import ort_options
from flowverify.match.training.pairs import stage1_pairs

REFINED = 3  # viewpoints refined per pass (the shipped refine_top_k)


def _session(path: str, threads: int, profile: bool):
    import onnxruntime as ort

    options = ort_options(threads)
    if profile:
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(tempfile.mkdtemp()) / "ort")
    return ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])


def _inputs(net: FlowMatchNet, args) -> dict[str, dict[str, np.ndarray]]:
    """Each graph's inputs, by name, from a real match (15 templates, one crop)."""
    pairs = stage1_pairs(args.data, "val", seed=0)
    samples = [pairs.sample(i) for i in range(16)]
    templates = [net.prepare_template(s["template"], s["mask"]) for s in samples[:15]]
    crop, _ = _network_crop(samples[15]["crop"])
    image = normalise(torch.from_numpy(crop).permute(2, 0, 1)[None])
    with torch.inference_mode():
        _, cs = net.stages.crop(image)
        ts = TemplateSide.cat([t.side for t in templates], COARSE_FIELDS)
        xy16, _, z = net.stages.coarse(ts, cs)
        fine = TemplateSide.cat([t.side for t in templates[:REFINED]], REFINE_FIELDS)
    arrays = {
        "crop": {"crop": image},
        "coarse": {"t16": ts.t16, "pre16": ts.pre16, "c16": cs.c16, "cp16": cs.cp16},
        "refine": {
            "t8": fine.t8,
            "pre8": fine.pre8,
            "t4": fine.t4,
            "pre4": fine.pre4,
            "c8": cs.c8,
            "c4": cs.c4,
            "xy16": xy16[:REFINED],
            "z": z[:REFINED],
        },
    }
    return {
        g: {k: np.ascontiguousarray(v.numpy()) for k, v in a.items()} for g, a in arrays.items()
    }


def _profile(path: str, feeds: dict, args) -> dict:
    """Median ms per call, and kernel ms per call by operator type and by node."""
    plain = _session(path, args.threads, False)
    for _ in range(3):
        plain.run(None, feeds)
    times = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        plain.run(None, feeds)
        times.append(time.perf_counter() - t0)
    traced = _session(path, args.threads, True)
    for _ in range(3 + args.runs):
        traced.run(None, feeds)
    with open(traced.end_profiling()) as f:
        events = json.load(f)
    calls = 3 + args.runs
    by_op: collections.Counter = collections.Counter()
    by_node: collections.Counter = collections.Counter()
    for e in events:
        if e.get("cat") != "Node" or not e["name"].endswith("_kernel_time"):
            continue
        op = e["args"]["op_name"]
        outputs = e["args"].get("output_type_shape") or [{}]
        shape = str(next(iter(outputs[0].values()), ""))
        node = e["name"][: -len("_kernel_time")]
        by_op[op] += e["dur"] / 1000 / calls
        by_node[(op, node, shape)] += e["dur"] / 1000 / calls
    return {
        "ms_per_call": 1000 * statistics.median(times),
        "kernel_ms": sum(by_op.values()),
        "by_op": dict(by_op.most_common()),
        "nodes": [
            {"op": op, "node": node, "output": shape, "ms": ms}
            for (op, node, shape), ms in by_node.most_common(args.top)
        ],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default="flowmatchnet-s2c")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--top", type=int, default=8, help="the costliest nodes printed")
    parser.add_argument("--data", default=shared_data_dir())
    add_json_option(parser)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    net = FlowMatchNet.from_pretrained(args.weights, threads=args.threads, runtime="onnx")
    folder = net.stages.folder
    graphs = read_manifest(folder)["graphs"]
    results = {}
    for name, feeds in _inputs(net, args).items():
        res = _profile(f"{folder}/{graphs[name]['file']}", feeds, args)
        results[name] = res
        print(
            f"\n{name}: {res['ms_per_call']:.2f} ms per call ({res['kernel_ms']:.2f} ms in kernels)"
        )
        print("| operator | ms per call | share of kernel time |")
        print("|---|---|---|")
        for op, ms in list(res["by_op"].items())[: args.top]:
            print(f"| {op} | {ms:.2f} | {100 * ms / res['kernel_ms']:.1f}% |")
        print("| costliest nodes | ms per call | output |")
        print("|---|---|---|")
        for n in res["nodes"]:
            print(f"| {n['op']} `{n['node']}` | {n['ms']:.2f} | {n['output']} |")
    write_results("profile_graphs", vars(args), results, args.json)


if __name__ == "__main__":
    main()
