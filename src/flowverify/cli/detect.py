"""The base detector: ``detect``, ``train-detector``, ``export-detector``."""

from __future__ import annotations

import json
from pathlib import Path

from flowverify.cli.options import (
    add_engine_options,
    add_image_options,
    add_runtime_option,
    add_scales_option,
    engine_from_args,
    float_range,
    image_inputs,
    image_source,
    int_range,
    positive_int,
    report_skipped,
)
from flowverify.detect import DEFAULT_WEIGHTS
from flowverify.engine.jobs import DetectSpec
from flowverify.errors import InputError
from flowverify.formats import write_json_atomic
from flowverify.formats.outputs import check_outputs
from flowverify.verify.inputs import detect_templates


def cmd_detect(args) -> int:
    weights = args.weights if Path(args.weights).exists() else None
    check_outputs(inputs=[args.objects, *image_inputs(args), weights], files=[args.output])
    engine = engine_from_args(args)
    source = image_source(args)
    templates = detect_templates(args.objects, args.viewpoints, source, files=[args.output])
    spec = DetectSpec(
        args.objects,
        args.weights,
        args.top_k,
        args.viewpoints,
        args.threads,
        source.root,
        args.runtime,
        args.calibrate_scores,
        tuple(args.scales),
    )
    spec.check_batch(source.images)
    records, skipped, sec = engine.detect(spec, source.images, source.root, output=args.output)
    records = spec.finish(records, source.images, skipped)
    write_json_atomic(args.output, records)
    engine.finish()
    print(
        f"{len(records)} detections of {len(templates)} objects in "
        f"{len(source.images) - len(skipped)} images ({sec * 1000:.0f} ms per image); "
        f"wrote {args.output}"
    )
    report_skipped(skipped)
    return 1 if skipped else 0


def cmd_train_detector(args) -> int:
    # lazy: training loads torch, too heavy for `flowverify --help`
    from flowverify.detect.training.cache import run_caches
    from flowverify.detect.training.loop import DetectTrainConfig, train

    check_outputs(inputs=list(args.bench), work_dirs=[args.out])
    caches = run_caches(args.out, args.bench, first=args.tune_from)
    config = DetectTrainConfig(
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
        init=args.init,
        tune_from=args.tune_from,
    )
    figures = train(config, args.out, caches)
    print(json.dumps({"run": args.out, "last": figures}))
    return 0


def cmd_export_detector(args) -> int:
    # lazy: training loads torch, too heavy for `flowverify --help`
    from flowverify.detect.training.cache import run_caches
    from flowverify.detect.training.export import export_detector
    from flowverify.io import load_checkpoint

    check_outputs(inputs=[args.checkpoint], files=[args.output])
    first = load_checkpoint(args.checkpoint)["config"].get("tune_from")
    caches = run_caches(Path(args.checkpoint).parent, first=first) if args.rescore else []
    if args.rescore and not caches:
        raise InputError("no feature caches beside the checkpoint", args.checkpoint)
    path, meta = export_detector(args.checkpoint, args.output, caches, args.base)
    print(f"wrote {path}: {json.dumps(meta)}")
    return 0


# train-refiner --inputs: (scene feature channels, template-similarity channels) at stride 8
REFINER_INPUTS = {"scene": (40, 0), "scene+template": (40, 1), "template": (0, 1)}


def cmd_train_refiner(args) -> int:
    # lazy: training loads torch, too heavy for `flowverify --help`
    import torch

    from flowverify.detect.api import Detector
    from flowverify.detect.training.refine import RefineTrainConfig, Shards, build_shards, train

    check_outputs(inputs=list(args.bench), work_dirs=[args.out])
    torch.set_num_threads(args.threads)
    detector = Detector.from_pretrained(args.weights, runtime="torch")
    paths = []
    for bench in args.bench:
        paths += build_shards(bench, Path(args.out) / "shards" / Path(bench).name, detector)
    c8, cond8 = REFINER_INPUTS[args.inputs]
    config = RefineTrainConfig(
        steps=args.steps,
        c8=c8,
        cond8=cond8,
        batch=args.batch,
        context=args.context,
        jitter=args.jitter,
        jitter_shift=args.jitter_shift,
        jitter_scale=args.jitter_scale,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
    )
    figures = train(config, args.out, Shards(paths))
    print(json.dumps({"run": args.out, "last": figures}))
    return 0


def cmd_export_refiner(args) -> int:
    # lazy: training loads torch, too heavy for `flowverify --help`
    from flowverify.detect.training.export import export_refiner

    check_outputs(inputs=[args.checkpoint], files=[args.output])
    path, meta = export_refiner(args.checkpoint, args.weights, args.output)
    print(f"wrote {path}: {json.dumps(meta)}")
    return 0


def register(sub) -> None:

    p = sub.add_parser("detect", help="one-shot detection of enrolled objects; COCO results")
    p.add_argument("--objects", required=True, help="template list (OBJECTS.json)")
    add_image_options(p, "to detect in")
    p.add_argument("-o", "--output", required=True, help="COCO results JSON to write")
    p.add_argument(
        "--top-k", type=int_range(1, 10_000), default=100, help="detections kept per image"
    )
    p.add_argument(
        "--viewpoints",
        type=positive_int,
        default=None,
        help="use this many viewpoints (1 .. what every object has)",
    )
    p.add_argument("--weights", default=DEFAULT_WEIGHTS, help="shipped weights name or a file")
    p.add_argument(
        "--calibrate-scores",
        action="store_true",
        help="scores calibrated per object over these images (8 at least, each object absent "
        "from most), so that one object scoring high everywhere does not fill every image's "
        "top k; a box scores 0.5 where it is as good as its object's best box in a median image",
    )
    p.add_argument(
        "--threads", type=int_range(1, 256), default=2, help="torch threads (per actor with Ray)"
    )
    add_scales_option(p)
    add_runtime_option(p)
    add_engine_options(p)
    p.set_defaults(func=cmd_detect)

    p = sub.add_parser(
        "train-detector", help="train the one-shot detector's heads on benchmark training scenes"
    )
    p.add_argument(
        "--bench",
        nargs="+",
        required=True,
        help="benchmark folders (bench generate --splits train); their train split is used",
    )
    p.add_argument("--out", required=True, help="run folder (feature cache, checkpoints, log)")
    p.add_argument("--steps", type=positive_int, default=3000)
    p.add_argument("--batch", type=int_range(1, 4096), default=8)
    p.add_argument("--lr", type=float_range(0.0, 10.0, lo_open=True), default=1e-3)
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0)
    p.add_argument("--threads", type=int_range(1, 256), default=2)
    p.add_argument(
        "--init", help="fine-tune from these detector weights (a shipped name or a file)"
    )
    p.add_argument(
        "--tune-from",
        type=int_range(1, 10),
        help="also fine-tune the frozen encoder's blocks from this one to its last (10); the "
        "cache then holds the block's input (RUN/cache-fromN)",
    )
    p.set_defaults(func=cmd_train_detector)

    p = sub.add_parser("export-detector", help="write a training checkpoint as shipped weights")
    p.add_argument("checkpoint", help="run folder's last.pt")
    p.add_argument(
        "-o", "--output", required=True, help="e.g. src/flowverify/detect/weights/detector_s1.pt"
    )
    p.add_argument(
        "--rescore",
        action="store_true",
        help="fit the box re-scoring on the run's cached training scenes (RUN/cache)",
    )
    p.add_argument(
        "--base",
        help="keep these detector weights' box refiner, and their re-scoring unless --rescore "
        "(a shipped name or a file)",
    )
    p.set_defaults(func=cmd_export_detector)

    p = sub.add_parser(
        "train-refiner",
        help="train the detector's box refiner on benchmark training scenes (heads frozen)",
    )
    p.add_argument(
        "--bench",
        nargs="+",
        required=True,
        help="benchmark folders (bench generate --splits train); their train split is used",
    )
    p.add_argument("--out", required=True, help="run folder (training data, checkpoints, log)")
    p.add_argument(
        "--weights",
        default="detector-s2",
        help="the detector whose kept boxes it learns to refit (a shipped name or a file)",
    )
    p.add_argument(
        "--inputs",
        choices=list(REFINER_INPUTS),
        default="template",
        help="what the refiner sees at stride 8: the object's template similarity (the shipped "
        "refiner's), the scene's features, or both (beside the object's stride-16 maps)",
    )
    p.add_argument("--steps", type=positive_int, default=3000)
    p.add_argument("--batch", type=int_range(1, 4096), default=32)
    p.add_argument(
        "--context",
        type=float_range(1.0, 8.0),
        default=2.0,
        help="the window the refiner sees around a box, times the box's size",
    )
    p.add_argument(
        "--jitter",
        type=int_range(0, 256),
        default=6,
        help="true boxes moved at random per (scene, object) item, beside the heads' boxes",
    )
    p.add_argument(
        "--jitter-shift",
        type=float_range(0.0, 2.0),
        default=0.15,
        help="their centres' spread, a fraction of the box's size",
    )
    p.add_argument(
        "--jitter-scale",
        type=float_range(0.0, 2.0),
        default=0.25,
        help="their sides' spread, in log size",
    )
    p.add_argument("--lr", type=float_range(0.0, 10.0, lo_open=True), default=1e-3)
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0)
    p.add_argument("--threads", type=int_range(1, 256), default=2)
    p.set_defaults(func=cmd_train_refiner)

    p = sub.add_parser(
        "export-refiner", help="write detector weights with a trained box refiner added"
    )
    p.add_argument("checkpoint", help="train-refiner's RUN/last.pt")
    p.add_argument("--weights", default="detector-s2", help="the detector it was trained on")
    p.add_argument(
        "-o", "--output", required=True, help="e.g. src/flowverify/detect/weights/detector_s3.pt"
    )
    p.set_defaults(func=cmd_export_refiner)
