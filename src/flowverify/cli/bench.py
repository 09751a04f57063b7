"""The built-in benchmark: ``bench generate``, ``bench stats``."""

from __future__ import annotations

import json
from pathlib import Path

from flowverify.cli.options import (
    add_data_option,
    add_precision_option,
    add_scales_option,
    int_range,
    positive_int,
)
from flowverify.formats.atomic import write_text_atomic
from flowverify.formats.outputs import check_outputs
from flowverify.progress import SplitBars
from flowverify.scenes.family import generate_family
from flowverify.scenes.mesh_views import VIEWS
from flowverify.scenes.stats import bench_stats


def cmd_bench_generate(args) -> int:
    check_outputs(inputs=[args.data], work_dirs=[args.out])
    summary = generate_family(
        args.family,
        args.data,
        args.out,
        args.preset,
        args.seed,
        SplitBars("generate"),
        args.splits,
        args.scenes,
        args.shift,
    )
    print(json.dumps(summary["splits"]))
    return 0


def cmd_bench_import_bop(args) -> int:
    from flowverify.scenes.bop import import_bop, parse_frames

    check_outputs(inputs=[args.scene, args.models], work_dirs=[args.out])
    summary = import_bop(
        args.scene,
        args.models,
        args.out,
        test_from=args.test_from,
        enrol=args.enrol,
        enrol_visib=args.enrol_visib,
        min_visib=args.min_visib,
        named=parse_frames(args.enrol_frames),
        templates=args.templates,
        views=args.views,
    )
    print(json.dumps(summary["splits"]))
    return 0


def cmd_bench_lmo(args) -> int:
    from flowverify.experiments.real import LMO_NAMES, run_lmo
    from flowverify.experiments.real_report import load_split, markdown, methods

    check_outputs(inputs=[args.data], work_dirs=[args.out])
    out = Path(args.out)
    bench = run_lmo(
        Path(args.data),
        out,
        args.top_k,
        args.splits,
        args.jobs,
        tuple(args.scales),
        args.weights,
        args.precision,
    )
    parts = []
    for split in args.splits:
        data = load_split(bench / split / "gt.json", out / f"{split}-top{args.top_k}")
        rows = methods(data, shipped_extra())
        parts.append(f"## LM-O {split}, top {args.top_k} per photo\n\n" + markdown(rows, LMO_NAMES))
    text = "\n".join(parts)
    write_text_atomic(out / f"report-top{args.top_k}.md", text)
    print(text, end="")
    return 0


def cmd_bench_dreambooth(args) -> int:
    from flowverify.experiments.real import run_dreambooth
    from flowverify.experiments.real_report import claims_markdown

    check_outputs(inputs=[args.data], work_dirs=[args.out])
    out = run_dreambooth(Path(args.data), Path(args.out))
    text = claims_markdown(out, shipped_extra())
    write_text_atomic(out / "report.md", text)
    print(text, end="")
    return 0


def shipped_extra() -> dict:
    """The decisions measured beside today's ``relative-2026``."""
    from flowverify.verify.decisions.absolute import Absolute

    return {"absolute-2026": Absolute}


def cmd_bench_stats(args) -> int:
    print(bench_stats(args.dir), end="")
    return 0


def register(sub) -> None:

    bench = sub.add_parser("bench", help="the built-in benchmark").add_subparsers(
        dest="bench_command", required=True
    )
    p = bench.add_parser("generate", help="generate a benchmark family")
    p.add_argument("--family", choices=("eth80", "synthetic"), default="eth80")
    p.add_argument("--preset", choices=("tiny", "small", "full"), default="tiny")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0)
    add_data_option(p)
    p.add_argument(
        "--splits",
        nargs="+",
        choices=("train", "val", "test"),
        help="only these splits (scene k is the same as in a full run)",
    )
    p.add_argument("--scenes", type=positive_int, help="scenes per split (overrides the preset's)")
    p.add_argument(
        "--shift",
        choices=("realistic",),
        help="the shifted variant: scenes that differ from the enrolment photos as real ones do "
        "(photometric, geometric, poorer enrolment; rates in `bench stats`)",
    )
    p.set_defaults(func=cmd_bench_generate)
    p = bench.add_parser(
        "import-bop", help="a BOP test scene as a benchmark (COCO ground truth, templates)"
    )
    p.add_argument(
        "scene", help="a BOP scene folder (rgb/, scene_gt.json, scene_gt_info.json, ...)"
    )
    p.add_argument("--models", required=True, help="the BOP models folder (obj_NNNNNN.ply)")
    p.add_argument("--out", required=True)
    p.add_argument(
        "--test-from",
        type=int_range(0, 2**31 - 1),
        help="images with this id and above are the test split, the others val (default: all test)",
    )
    p.add_argument(
        "--enrol", type=positive_int, default=4, help="enrolment frames per object (default 4)"
    )
    p.add_argument(
        "--enrol-frames", help="the enrolment frames by object, e.g. '1:3,27;5:8' (others: picked)"
    )
    p.add_argument(
        "--enrol-visib",
        type=float,
        default=0.9,
        help="the least visible fraction of an enrolment instance (default 0.9)",
    )
    p.add_argument(
        "--min-visib",
        type=float,
        default=0.1,
        help="instances less visible than this are ignored, iscrowd (default 0.1)",
    )
    p.add_argument(
        "--templates",
        choices=("photos", "mesh"),
        default="photos",
        help="enrol each object from frames of the scene (photos, default) or from views "
        "rendered from its mesh (mesh: the BOP model-based setting, every frame evaluated)",
    )
    p.add_argument(
        "--views", type=positive_int, default=VIEWS, help="--templates mesh: views per object"
    )
    p.set_defaults(func=cmd_bench_import_bop)
    p = bench.add_parser(
        "lmo", help="the real-photo evaluation on LM-O (import, detect, verify, report)"
    )
    p.add_argument("--out", required=True)
    p.add_argument("--top-k", type=positive_int, default=100, help="boxes per photo (100)")
    p.add_argument("--splits", nargs="+", choices=("val", "test"), default=["val", "test"])
    p.add_argument("--jobs", type=positive_int, default=2)
    add_scales_option(p)
    p.add_argument(
        "--weights",
        help="detector weights (a shipped name or a file; default: the shipped default)",
    )
    add_precision_option(p)
    add_data_option(p)
    p.set_defaults(func=cmd_bench_lmo)
    p = bench.add_parser(
        "dreambooth", help="the real-photo claims of DreamBooth's rigid subjects (a report)"
    )
    p.add_argument("--out", required=True)
    add_data_option(p)
    p.set_defaults(func=cmd_bench_dreambooth)
    p = bench.add_parser("stats", help="statistics of a generated benchmark (Markdown)")
    p.add_argument("dir")
    p.set_defaults(func=cmd_bench_stats)
