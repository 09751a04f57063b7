"""FlowMatchNet: ``train-flow``, ``export-flow``, ``flow-eval``."""

from __future__ import annotations

import json
from pathlib import Path

from flowverify.cli.options import default_data
from flowverify.errors import InputError
from flowverify.formats.tables import markdown_table


def cmd_train_flow(args) -> int:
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
    )
    data = Path(args.data)
    if args.stage == 1:
        from flowverify.match.training.stage1_data import Stage1Pairs

        pairs = {
            s: Stage1Pairs(str(data / "coco128"), str(data / "bsds500"), s, args.seed)
            for s in ("train", "val")
        }
    else:
        from flowverify.bench.synthetic import SyntheticPairs

        pairs = {
            "train": SyntheticPairs(data, "train", args.seed, max_azimuth=args.max_azimuth),
            "val": SyntheticPairs(data, "val", args.seed),
        }
        if args.mix_stage1 > 0:
            from flowverify.match.training.mix import MixedPairs
            from flowverify.match.training.stage1_data import Stage1Pairs

            real = Stage1Pairs(str(data / "coco128"), str(data / "bsds500"), "train", args.seed)
            pairs["train"] = MixedPairs(pairs["train"], real, args.mix_stage1, args.seed)
    figures = train(config, args.out, pairs["train"], pairs["val"], stop_after=args.stop_after)
    print(json.dumps({"run": args.out, "val": figures}))
    return 0


def cmd_export_flow(args) -> int:
    from flowverify.match.training.export import export_weights

    print(f"wrote {export_weights(args.checkpoint, args.output)}")
    return 0


def cmd_flow_eval(args) -> int:
    from flowverify.formats import write_json_atomic
    from flowverify.match.api import FlowMatchNet
    from flowverify.match.flow_eval import AZIMUTH_BINS, AZIMUTH_TARGET, BINS, evaluate_flow

    data = Path(args.data)
    if args.source == "synthetic":
        from flowverify.bench.synthetic import SyntheticPairs

        pairs, key, bins, what = (
            SyntheticPairs(data, args.split, seed=args.seed),
            "azimuth_diff",
            AZIMUTH_BINS,
            "azimuth difference",
        )
        extra = (AZIMUTH_TARGET,)
        title = f"built-in benchmark, synthetic family, {args.split} objects (3-D viewpoint change)"
    else:
        from flowverify.match.training.stage1_data import Stage1Pairs

        if args.split != "test":
            raise InputError(
                "--split applies to --source synthetic; stage-1 pairs are always its val pairs"
            )
        pairs = Stage1Pairs(str(data / "coco128"), str(data / "bsds500"), "val", seed=args.seed)
        key, bins, what, extra = "rotation_deg", BINS, "in-plane rotation", ()
        title = "stage-1 validation pairs (real photos, random homographies)"
    net = FlowMatchNet.from_pretrained(args.weights, threads=args.threads)
    table = evaluate_flow(net, pairs, args.pairs, key, bins, extra)
    methods = ("flowmatchnet", "sift_homography", "identity")
    names = list(table["flowmatchnet"])
    print(f"{title}, {args.pairs} pairs, 256-px crops")
    for metric in ("pck5", "pck3", "pck1", "epe"):
        rows = [[m] + [table[m][b].get(metric, float("nan")) for b in names] for m in methods]
        print(f"\n{metric.upper()} by {what}")
        print(
            markdown_table(
                ["method"] + [f"{b} (n={table['identity'][b]['pairs']})" for b in names], rows
            ),
            end="",
        )
    print(
        f"\nSIFT + homography failed (fewer than 4 matches) on {table['sift_failures']} pairs (scored as identity)"
    )
    if args.json:
        write_json_atomic(args.json, table, indent=2)
    return 0


def register(sub) -> None:

    p = sub.add_parser("train-flow", help="train FlowMatchNet (resumes from OUT/last.pt)")
    p.add_argument(
        "--stage",
        type=int,
        choices=(1, 2),
        default=1,
        help="1: real photos under random warps; 2: the synthetic benchmark's training objects",
    )
    p.add_argument("--out", required=True, help="run folder (checkpoints, log.jsonl)")
    p.add_argument(
        "--data",
        default=default_data(),
        help="folder with coco128/ and bsds500/ (default: $FLOWVERIFY_SHARED_DATA or ../shared/data)",
    )
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--encoder", choices=("efficientnet_lite0", "conv3"), default="efficientnet_lite0"
    )
    p.add_argument("--init", default=None, help="checkpoint to start from")
    p.add_argument(
        "--mix-stage1",
        type=float,
        default=0.0,
        help="stage 2: share of pairs from stage 1 (real photos), against forgetting",
    )
    p.add_argument(
        "--stop-after",
        type=int,
        default=None,
        help="pause after this step (checkpoint written; the schedule still ends at --steps)",
    )
    p.add_argument(
        "--max-azimuth",
        type=float,
        default=60.0,
        help="stage 2: largest azimuth change between template and crop in training pairs "
        "(validation pairs keep 60)",
    )
    p.add_argument(
        "--context",
        action="store_true",
        help="add dilated context blocks to every decoder level (new blocks start as identity)",
    )
    p.set_defaults(func=cmd_train_flow)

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
        "flow-eval", help="EPE and PCK of FlowMatchNet against SIFT + homography and identity"
    )
    p.add_argument("--weights", default="flowmatchnet-s1", help="shipped weights name or a file")
    p.add_argument(
        "--source",
        choices=("synthetic", "stage1"),
        default="synthetic",
        help="pairs with exact flow (default: synthetic test objects)",
    )
    p.add_argument("--pairs", type=int, default=200)
    p.add_argument(
        "--split",
        choices=("test", "val"),
        default="test",
        help="synthetic source: test objects (report) or val objects (choose weights on these)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--data",
        default=default_data(),
        help="folder with coco128/ and bsds500/ (default: $FLOWVERIFY_SHARED_DATA or ../shared/data)",
    )
    p.add_argument("--json", help="also write the full table here")
    p.set_defaults(func=cmd_flow_eval)
