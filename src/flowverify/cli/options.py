"""Options and argument types shared by the command groups."""

from __future__ import annotations

import argparse
import math

from flowverify.detect import PRECISIONS, SCENE_SCALES
from flowverify.engine import make_engine
from flowverify.errors import InputError
from flowverify.evaluate import EvalConfig
from flowverify.formats import load_scores
from flowverify.formats.coco import index_images, read_images_file
from flowverify.formats.photos import ImageSource, photo_source
from flowverify.io import shared_data_dir
from flowverify.match.runtime import DEFAULTS, ENV, RUNTIMES


def int_range(lo: int, hi: int | None = None):
    """An argparse type: an integer in ``[lo, hi]`` (``hi`` None: no upper bound)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            bound = f">= {lo}" if hi is None else f"in {lo}..{hi}"
            raise argparse.ArgumentTypeError(f"must be {bound}, got {value}")
        return value

    parse.__name__ = "integer"
    return parse


def float_range(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False):
    """An argparse type: a finite number in the interval ``lo .. hi`` (ends open or closed)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        below = value <= lo if lo_open else value < lo
        above = value >= hi if hi_open else value > hi
        if not math.isfinite(value) or below or above:
            interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
            raise argparse.ArgumentTypeError(f"must be a number in {interval}, got {text!r}")
        return value

    parse.__name__ = "number"
    return parse


positive_int = int_range(1)
unit_interval = float_range(0.0, 1.0)
open_unit_interval = float_range(0.0, 1.0, lo_open=True, hi_open=True)


def cat_ids(text: str) -> tuple[int, ...]:
    try:
        ids = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--cat-ids must be comma-separated integers, got {text!r}"
        ) from None
    if not ids:
        raise argparse.ArgumentTypeError("--cat-ids is empty")
    return ids


def floats(text: str, infinite: bool = False) -> tuple[float, ...]:
    """Comma-separated finite numbers (``nan`` is refused: a threshold of NaN makes every
    comparison false, silently; so is ``inf`` and ``-inf`` unless ``infinite``)."""
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")
    bad = [v for v in values if math.isnan(v) or (math.isinf(v) and not infinite)]
    if bad:
        kind = "numbers (inf and -inf allowed)" if infinite else "finite numbers"
        raise argparse.ArgumentTypeError(f"expected {kind}, got {bad[0]} in {text!r}")
    return values


def split_spec(spec: str) -> tuple[str, str | None]:
    """'path/to/FILE.json:0.9' -> ('path/to/FILE.json', '0.9'); the last colon separates."""
    path, sep, rest = spec.rpartition(":")
    if not sep or not path:
        return spec, None
    return path, rest


def add_eval_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cat-ids",
        type=cat_ids,
        default=None,
        help="categories to evaluate, e.g. 1004,1005 (default: all with ground truth)",
    )
    p.add_argument(
        "--iou",
        type=float_range(0.0, 1.0, lo_open=True),
        default=0.5,
        help="IoU threshold for a true positive (default 0.5)",
    )
    p.add_argument(
        "--max-dets",
        type=positive_int,
        default=100,
        help="detections kept per image and category (default 100)",
    )


def eval_config(args):
    return EvalConfig(iou=args.iou, max_dets=args.max_dets, cat_ids=args.cat_ids)


def score_specs(
    specs: list[str] | None, need_threshold: bool, default_grid=None, infinite: bool = False
):
    """``[(path, thresholds)]`` of the ``--score`` options, checked without reading any file
    (so that a command can refuse them, and check its outputs, before its work): a threshold is
    a number, not NaN, and finite unless ``infinite`` (``-inf``: every detection passes the
    test, ``inf``: none does); file stems (which name the tests) are distinct."""
    from pathlib import Path

    out = []
    for spec in specs or []:
        path, rest = split_spec(spec)
        if rest is None and need_threshold:
            raise InputError(f"--score needs FILE:THRESHOLD, got {spec!r}")
        try:
            values = floats(rest, infinite) if rest is not None else default_grid
        except argparse.ArgumentTypeError as exc:
            raise InputError(f"--score {spec!r}: {exc}") from None
        if need_threshold and len(values) != 1:
            raise InputError(f"--score {spec!r}: give exactly one threshold")
        out.append((path, values))
    names = [Path(p).stem for p, _ in out]
    if len(set(names)) != len(names):
        raise InputError(
            f"score files need distinct file names (their stem names the test), got {names}"
        )
    return out


def load_score_tables(
    dets, specs: list[str], need_threshold: bool, default_grid=None, infinite: bool = False
):
    """Score files with their threshold (rerank, ablate) or threshold grid (tune)."""
    tables, thresholds = [], []
    for path, values in score_specs(specs, need_threshold, default_grid, infinite):
        tables.append(load_scores(path, dets))
        thresholds.append(values[0] if need_threshold else values)
    return tables, thresholds


def default_data() -> str:
    return shared_data_dir()


def add_score_option(p, metavar: str, help: str, required: bool = True) -> None:
    """``--score``, repeated: a score file with its threshold(s)."""
    p.add_argument(
        "--score", action="append", required=required, metavar=metavar, help=f"{help}; repeat"
    )


def add_jobs_option(p, default: int | None = None) -> None:
    what = "all cores" if default is None else str(default)
    p.add_argument(
        "--jobs", type=int_range(1, 256), default=default, help=f"processes (default: {what})"
    )


def add_data_option(p, holds: str = "eth80/, bsds500/, coco128/") -> None:
    p.add_argument(
        "--data",
        default=default_data(),
        help=f"folder with {holds} (default: $FLOWVERIFY_SHARED_DATA or ../shared/data)",
    )


def add_min_probability_option(p) -> None:
    p.add_argument(
        "--min-probability",
        type=unit_interval,
        default=None,
        help="the operating point: a detection passes when its verification probability (its "
        "score) is above this (default: the combiner's own, in its file; needs settings with a "
        "combiner, as the default has)",
    )


def add_runtime_option(p) -> None:
    defaults = ", ".join(f"{v} for {k}" for k, v in DEFAULTS.items())
    p.add_argument(
        "--runtime",
        choices=RUNTIMES,
        default=None,
        help=f"where the networks run (default: ${ENV}, else {defaults}); onnx and openvino "
        "need the 'runtime' extra (without it: torch, said in one line); their graphs are "
        "exported on first use and cached",
    )


def add_engine_options(p, jobs_note: str = "") -> None:
    """``--engine local|ray`` and the Ray engine's options (:mod:`flowverify.engine`)."""
    p.add_argument(
        "--engine",
        choices=("local", "ray"),
        default="local",
        help="where the work runs: 'local' (this machine; the default) or 'ray' (Ray actors on "
        f"this machine or a cluster; needs the ray extra){jobs_note}",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        help="with --engine ray: 'auto' or HOST:PORT of a running cluster (`ray start --head`); "
        "default: start a private Ray on this machine",
    )
    p.add_argument(
        "--actors",
        type=positive_int,
        default=None,
        help="with --engine ray: worker actors, one CPU each (default: the cluster's CPUs)",
    )
    p.add_argument(
        "--shard-images",
        type=positive_int,
        default=None,
        help="with --engine ray: images per shard, the unit of work, retry and resume (default 4)",
    )
    p.add_argument(
        "--work-dir",
        default=None,
        help="with --engine ray: folder of the per-shard results a rerun resumes from "
        "(default: <output>.shards beside the output; removed once the output is written)",
    )


def engine_from_args(args, jobs: int | None = 1):
    return make_engine(
        args.engine,
        jobs=jobs,
        address=args.ray_address,
        actors=args.actors,
        work_dir=args.work_dir,
        shard_images=args.shard_images,
    )


def add_image_options(p, what: str) -> None:
    """The images a command works on: ``--coco FILE --image-root DIR``, or ``--images PATH...``
    (photos and folders of photos; :mod:`flowverify.formats.photos`)."""
    group = p.add_mutually_exclusive_group(required=True)
    group.add_argument(
        "--coco", help=f"COCO JSON whose 'images' (id, file_name) {what}; with --image-root"
    )
    group.add_argument(
        "--images",
        nargs="+",
        metavar="PATH",
        help="instead of --coco: photos and folders of photos (.jpg, .jpeg, .png), numbered "
        "1..N in sorted order (the same photos give the same ids in every command)",
    )
    p.add_argument(
        "--image-root",
        help="with --coco: folder the file names are relative to (default: the file's "
        "'image_root', which find's images.json records)",
    )


def image_inputs(args) -> list:
    """The paths of the image options, for :func:`check_outputs` before any file is read."""
    if args.images:
        return list(args.images)
    return [args.coco, args.image_root]


def image_source(args):
    """The :class:`~flowverify.formats.photos.ImageSource` of the image options (see
    :func:`add_image_options`); ``--coco`` without
    ``--image-root`` takes the file's ``image_root`` when it records one (``find``'s
    ``images.json`` does)."""
    if args.images:
        if args.image_root is not None:
            raise InputError("--image-root goes with --coco; --images names the photos themselves")
        return photo_source(args.images)
    data = read_images_file(args.coco)
    root = args.image_root
    if root is None and isinstance(data.get("image_root"), str):
        root = data["image_root"]
    if root is None:
        raise InputError(
            "--coco needs --image-root, the folder its file names are relative to", args.coco
        )
    index = index_images(data["images"], root, args.coco)  # every entry: an id and a file_name
    return ImageSource(data["images"], root, args.coco, index)


def report_skipped(skipped) -> None:
    """One line per image a command could not read (its other images are done)."""
    import sys

    for image_id, reason in skipped:
        print(f"skipped image {image_id!r}: {reason}", file=sys.stderr)


def add_precision_option(parser) -> None:
    """``--precision``: the dtype of the detector's similarity products (Detector's setting)."""
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto",
        help="the dtype of the detector's similarity products (auto: bfloat16 where the CPU "
        "multiplies it natively, float32 elsewhere; float32: the exact products, the same on "
        "every CPU to float rounding)",
    )


def add_scales_option(parser) -> None:
    """``--scales``: the detector's scene passes (fractions of its 960-px scene)."""
    parser.add_argument(
        "--scales",
        nargs="+",
        type=float_range(0.1, 2.0),
        default=list(SCENE_SCALES),
        help="the detector's scene passes, as fractions of its 960-px scene (default: "
        f"{' '.join(f'{s:g}' for s in SCENE_SCALES)}); 2 1 finds more small objects in clutter "
        "at about 3 times the default's time (docs/benchmarks.md)",
    )
