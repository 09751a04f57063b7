"""FlowMatchNet: ``train-flow``, ``export-flow``, ``flow-eval``."""

from __future__ import annotations

import json
from pathlib import Path

from flowverify.cli.options import (
    add_data_option,
    float_range,
    int_range,
    positive_int,
    unit_interval,
)
from flowverify.formats import write_json_atomic
from flowverify.formats.outputs import check_outputs
from flowverify.io import resolve_weights
from flowverify.match.flow_eval import evaluate_flow, flow_eval_report
from flowverify.match.training.pairs import eval_pairs, training_pairs


def cmd_train_flow(args) -> int:
    # lazy: training loads torch, too heavy for `flowverify --help`
    from flowverify.match.training.loop import TrainConfig, train

    config = TrainConfig(
        stage=args.stage,
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
        encoder=args.encoder,
        context=args.context,
        init=args.init,
        mix_stage1=args.mix_stage1,
        max_azimuth=args.max_azimuth,
        refine=args.refine,
        distil=args.distil,
    )
    check_outputs(inputs=[args.init], work_dirs=[args.out])
    train_pairs, val_pairs = training_pairs(
        args.stage, args.data, args.seed, args.max_azimuth, args.mix_stage1
    )
    figures = train(config, args.out, train_pairs, val_pairs, stop_after=args.stop_after)
    print(json.dumps({"run": args.out, "val": figures}))
    return 0


def cmd_export_flow(args) -> int:
    # lazy: training loads torch, too heavy for `flowverify --help`
    from flowverify.match.training.export import export_weights

    check_outputs(inputs=[args.checkpoint], files=[args.output])
    print(f"wrote {export_weights(args.checkpoint, args.output)}")
    return 0


def cmd_export_onnx(args) -> int:
    # lazy: these load torch, too heavy for `flowverify --help`
    from flowverify.detect.features import Encoder
    from flowverify.match.api import WEIGHTS, FlowMatchNet
    from flowverify.match.onnx_export import export

    out = Path(args.out)
    parts = {"flowmatchnet": out / "flowmatchnet", "detector": out / "detector"}
    names = {"manifest.json", *(f"{g}.onnx" for g in ("template", "crop", "coarse", "refine"))}
    names |= {"head.onnx", "encoder.onnx"}
    check_outputs(dirs=list(parts.values()), dir_contents=names)
    path = resolve_weights(args.weights, "flowverify.match", WEIGHTS, "FlowMatchNet")
    net = FlowMatchNet.from_pretrained(args.weights, runtime="torch")
    manifests = {
        "flowmatchnet": export(net, "flowmatchnet", parts["flowmatchnet"], args.weights, path),
        "detector": export(Encoder(), "detector", parts["detector"], "efficientnet-lite0", None),
    }
    for model, m in manifests.items():
        graphs = ", ".join(m["graphs"])
        print(f"{model} ({m['weights']}, opset {m['opset']}): {graphs}; wrote {parts[model]}")
    return 0


def cmd_flow_eval(args) -> int:
    # lazy: match.api loads torch, too heavy for `flowverify --help`
    from flowverify.match.api import FlowMatchNet

    check_outputs(files=[args.json])
    source = eval_pairs(args.source, args.split, args.data, args.seed)
    net = FlowMatchNet.from_pretrained(args.weights, threads=args.threads)
    table = evaluate_flow(net, source.pairs, args.pairs, source.key, source.bins, source.extra)
    print(flow_eval_report(table, source.title, source.what, args.pairs), end="")
    if args.json:
        write_json_atomic(args.json, table, indent=2)
    return 0


def _add_train_flow(sub) -> None:

    p = sub.add_parser("train-flow", help="train FlowMatchNet (resumes from OUT/last.pt)")
    p.add_argument(
        "--stage",
        type=int,
        choices=(1, 2),
        default=1,
        help="1: real photos under random warps; 2: the synthetic benchmark's training objects",
    )
    p.add_argument("--out", required=True, help="run folder (checkpoints, log.jsonl)")
    add_data_option(p, "coco128/ and bsds500/")
    p.add_argument("--steps", type=positive_int, default=4000)
    p.add_argument("--batch", type=int_range(1, 4096), default=8)
    p.add_argument("--lr", type=float_range(0.0, 10.0, lo_open=True), default=3e-4)
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0)
    p.add_argument("--threads", type=int_range(1, 256), default=2)
    p.add_argument(
        "--encoder", choices=("efficientnet_lite0", "conv3"), default="efficientnet_lite0"
    )
    p.add_argument("--init", default=None, help="checkpoint to start from")
    p.add_argument(
        "--mix-stage1",
        type=unit_interval,
        default=0.0,
        help="stage 2: share of pairs from stage 1 (real photos), against forgetting",
    )
    p.add_argument(
        "--stop-after",
        type=positive_int,
        default=None,
        help="pause after this step (checkpoint written; the schedule still ends at --steps)",
    )
    p.add_argument(
        "--max-azimuth",
        type=float_range(0.0, 180.0, lo_open=True),
        default=60.0,
        help="stage 2: largest azimuth change between template and crop in training pairs "
        "(validation pairs keep 60)",
    )
    p.add_argument(
        "--context",
        action="store_true",
        help="add dilated context blocks to every decoder level (new blocks start as identity)",
    )
    p.add_argument(
        "--refine",
        choices=("standard", "light"),
        default="standard",
        help="the refinement decoders (light: fewer channels, no context blocks at strides 8, 4)",
    )
    p.add_argument(
        "--distil",
        default=None,
        help="teacher weights (a name or a file): train only the refinement levels, distilled "
        "from the teacher's, the rest of the network the teacher's",
    )
    p.set_defaults(func=cmd_train_flow)


def register(sub) -> None:
    _add_train_flow(sub)

    p = sub.add_parser(
        "export-flow", help="write a training checkpoint as shipped FlowMatchNet weights"
    )
    p.add_argument("checkpoint", help="run folder's last.pt")
    p.add_argument(
        "-o",
        "--output",
        required=True,
        help="weights file, e.g. src/flowverify/match/weights/flowmatchnet_s1.pt",
    )
    p.set_defaults(func=cmd_export_flow)

    p = sub.add_parser(
        "export-onnx",
        help="FlowMatchNet's and the detector's ONNX graphs, with a manifest",
    )
    p.add_argument("--weights", default="flowmatchnet-s2c", help="shipped weights name or a file")
    p.add_argument(
        "-o", "--out", required=True, help="folder to write flowmatchnet/ and detector/ in"
    )
    p.set_defaults(func=cmd_export_onnx)

    p = sub.add_parser(
        "flow-eval", help="EPE and PCK of FlowMatchNet against SIFT + homography and identity"
    )
    p.add_argument("--weights", default="flowmatchnet-s1", help="shipped weights name or a file")
    p.add_argument(
        "--source",
        choices=("synthetic", "stage1"),
        default="synthetic",
        help="pairs with exact flow (default: synthetic test objects)",
    )
    p.add_argument("--pairs", type=positive_int, default=200)
    p.add_argument(
        "--split",
        choices=("test", "val"),
        default="test",
        help="synthetic source: test objects (report) or val objects (choose weights on these)",
    )
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0)
    p.add_argument("--threads", type=int_range(1, 256), default=2)
    add_data_option(p, "coco128/ and bsds500/")
    p.add_argument("--json", help="also write the full table here")
    p.set_defaults(func=cmd_flow_eval)
