"""``find``: from enrolled objects and photos to verified detections drawn on the photos."""

from __future__ import annotations

from flowverify.cli.options import add_jobs_option, int_range, photo_source, report_skipped
from flowverify.formats.outputs import check_outputs

FIND_FILES = ("results.json", "images.json", "config.json", "index.html", "pictures")


def cmd_find(args) -> int:
    from flowverify.cli.detect import detect_inputs
    from flowverify.cli.verify import build_verifier, verify_settings
    from flowverify.engine import make_engine
    from flowverify.engine.jobs import DetectSpec, VerifySpec
    from flowverify.formats.coco import Detections
    from flowverify.verify.batch import verified_records
    from flowverify.verify.found import FoundPage, write_found
    from flowverify.verify.verifier import VerifyConfig

    outputs = {"dirs": [args.out], "dir_contents": FIND_FILES}
    check_outputs(inputs=[args.objects, *args.photos], **outputs)
    source = photo_source(args.photos)
    templates = detect_inputs(args, source, **outputs)
    engine = make_engine("local", jobs=args.jobs)
    detect_spec = DetectSpec(args.objects, top_k=args.top_k, root=source.root)
    records, skipped, _ = engine.detect(detect_spec, source.images, source.root)
    dets = Detections.from_records(records, "<detections>")
    config = VerifyConfig.shipped()
    paths, verifier = build_verifier(dets, source, args.objects, config, outputs=outputs)
    verdicts, unverified = engine.verify(VerifySpec(args.objects), dets, paths, verifier)
    results = verified_records(dets, verdicts)
    names = {o.category_id: o.category_name for o in templates}
    settings = {
        "detect": detect_spec.__dict__,
        "verify": verify_settings(verifier, "flowmatchnet", None, False),
        "refused_shown": args.refused_shown,
    }
    skipped = dict(skipped) | dict(unverified)
    images_file = {"image_root": source.root, "images": source.images}  # --coco reads the root
    photo_paths = {image_id: entry.path for image_id, entry in source.index.items()}
    found = FoundPage(results, names, args.refused_shown)
    unreadable = write_found(args.out, images_file, photo_paths, found, skipped, settings)
    n_found = sum(r["passed"] for r in results)
    print(
        f"{n_found} found in {len(source.images)} photos ({len(results) - n_found} candidates "
        f"refused); open {args.out}/index.html"
    )
    report_skipped([*skipped.items(), *unreadable])
    return 1 if skipped or unreadable else 0


def register(sub) -> None:
    p = sub.add_parser(
        "find",
        help="detect and verify enrolled objects in photos; pictures and a page to look at",
        description="Detect the enrolled objects in photos and verify every detection (the "
        "shipped detector and verifier with their defaults). Writes OUT/results.json (COCO "
        "results with the verdicts, as verify writes verified.json), OUT/images.json (the image "
        "list, for --coco of the other commands), OUT/config.json, one picture per photo in "
        "OUT/pictures and OUT/index.html, a page of them all.",
    )
    p.add_argument("--objects", required=True, help="template list (OBJECTS.json, from enroll)")
    p.add_argument(
        "photos",
        nargs="+",
        metavar="PHOTOS",
        help="photos and folders of photos (.jpg, .jpeg, .png; a folder's own, not its "
        "sub-folders')",
    )
    p.add_argument("--out", required=True, help="folder to write (replaced as a whole)")
    p.add_argument(
        "--top-k", type=int_range(1, 10_000), default=100, help="detections kept per photo"
    )
    p.add_argument(
        "--refused-shown",
        type=int_range(0, 10_000),
        default=3,
        help="refused detections drawn per photo, highest detector score first (default 3; "
        "results.json has them all)",
    )
    add_jobs_option(p, 2)
    p.set_defaults(func=cmd_find, viewpoints=None)
