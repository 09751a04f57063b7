"""The real-photo evaluations, from the shared data by one command each (``flowverify bench
lmo``, ``flowverify bench dreambooth``): their stages are written under ``OUT`` and reused on a
re-run, so that an interrupted run resumes and the report is made again without the networks.

**LM-O** (:func:`run_lmo`): the BOP import (:mod:`flowverify.scenes.bop`; val: image ids below
612, test: the others; each object enrolled from 4 val frames), then per split the shipped
detector's top ``top_k`` per photo (``SPLIT/detections.json``) and every check of FlowVerify
on every viewpoint of every detection (``SPLIT/flowmatchnet/*.json``, score mode, as ``verify
--all-scores`` writes them). What is measured on them is :mod:`flowverify.experiments.real_report`.

**DreamBooth claims** (:func:`run_dreambooth`): a report only, nothing is chosen on it. The
rigid subjects (not the pets), each enrolled from its first 3 photos in file order (masks from
``enroll``'s cut-out); the claims "this photo shows X", the box the whole photo: every other
photo of X (right), one photo of each other subject of X's class (a look-alike, wrong) and one
photo of one subject of another class (wrong), each checked by FlowVerify's every test.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from flowverify.errors import InputError
from flowverify.experiments.real_report import load_split, markdown, methods
from flowverify.experiments.stages import (
    RIVAL_PASSES,
    detector_record,
    rival_checks,
    score_checks,
)
from flowverify.formats.atomic import read_json, write_json_atomic
from flowverify.formats.coco import Detections, load_detections
from flowverify.formats.templates import load_templates
from flowverify.scenes.bop import import_bop
from flowverify.verify.batch import (
    image_paths_from_coco,
    verify_detections,
    verify_settings,
    write_outputs,
)
from flowverify.verify.checks import all_checks
from flowverify.verify.config import VerifyConfig
from flowverify.verify.decisions.absolute import Absolute
from flowverify.verify.enroll import enroll
from flowverify.verify.objects import load_objects
from flowverify.verify.registry import verifier_tests
from flowverify.verify.verifier import Verifier

LMO_TEST_FROM = 612  # LM-O: image ids 3-611 are val, 615-1212 test
LMO_NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue"}
LMO_NAMES[12] = "holepuncher"
PETS = ("dog", "cat")  # DreamBooth classes that are not rigid: out of scope
ENROL_PHOTOS = 3  # DreamBooth: each subject enrolled from its first photos
# the verify settings a stage's scores depend on: those of the object's own pass (every check)
# and the rivals' passes' (RIVAL_PASSES: only the checks that read them, scored again on a change)
OWN_PASS = ("weights", "refine_top_k", "viewpoint_top_k", "seed")


def lmo_bench(data: Path, out: Path) -> Path:
    """The LM-O benchmark under ``out/bench`` (imported once)."""

    bench = out / "bench"
    if not (bench / "summary.json").exists():
        lmo = data / "lmo"
        if not (lmo / "test" / "000002").is_dir():
            raise InputError("LM-O not found (expected lmo/test/000002)", str(data))
        import_bop(
            lmo / "test" / "000002",
            lmo / "models",
            bench,
            test_from=LMO_TEST_FROM,
            names=LMO_NAMES,
        )
    return bench


def stage_detector(stage: Path) -> dict:
    """The detector a stage's detections were made with (stages recorded before the weights
    were: one pass, or their record, and ``detector-s2``; before the similarity dtype was:
    float32)."""
    record = stage / "detector.json"
    had = {"scales": [1.0], "weights": "detector-s2", "similarity": "float32"}
    return had | (read_json(str(record)) if record.exists() else {})


def detect_split(
    bench: Path,
    split: str,
    top_k: int,
    out: Path,
    scales: tuple | None = None,
    weights: str | None = None,
    precision: str = "auto",
) -> Path:
    """The detector's top ``top_k`` per photo of ``bench``'s ``split`` (reused); ``scales``:
    its scene passes (None: the default), ``weights`` (None: the shipped default),
    ``precision`` (its similarity products'), recorded beside the stage: a stage made with
    others is refused, not reused."""
    path, record = out / "detections.json", out / "detector.json"
    wanted = detector_record(scales, weights, precision)
    if path.exists():
        had = stage_detector(out)
        if had != wanted:
            raise InputError(
                f"this stage's detections were made with {had}, not {wanted}: use another --out",
                str(out),
            )
        return path
    from flowverify.detect.api import Detector
    from flowverify.detect.batch import detect_images

    objects = load_objects(load_templates(bench / f"objects_{split}.json"), bench)
    detector = Detector.from_pretrained(
        wanted["weights"], top_k=top_k, scales=tuple(wanted["scales"]), precision=precision
    )
    detector.enroll(objects)
    gt = read_json(str(bench / split / "gt.json"))
    records, skipped, _ = detect_images(detector, gt["images"], bench)
    if skipped:
        raise InputError(f"{len(skipped)} photos could not be detected in: {skipped[:2]}")
    write_json_atomic(record, wanted)
    write_json_atomic(path, records)
    return path


def score_split(bench: Path, split: str, dets_path: Path, out: Path, jobs: int = 2) -> Path:
    """Every FlowVerify check of every viewpoint of every detection (score mode; reused:
    :func:`reuse_stage`)."""
    folder = out / "flowmatchnet"

    def inputs():
        objects = load_objects(load_templates(bench / f"objects_{split}.json"), bench)
        paths = image_paths_from_coco(read_json(str(bench / split / "gt.json")), bench)
        return objects, load_detections(str(dets_path)), paths

    if reuse_stage(folder, inputs, jobs):
        return folder
    objects, dets, paths = inputs()
    verifier = Verifier(objects, "flowmatchnet", VerifyConfig.shipped(), all_scores=True)
    verdicts, skipped = verify_detections(verifier, dets, paths, jobs=jobs)
    if skipped:
        raise InputError(f"{len(skipped)} photos could not be verified: {skipped[:2]}")
    settings = verify_settings(verifier, "flowmatchnet", None, True)
    write_outputs(folder, dets, verdicts, verifier.tests, settings)
    return folder


def reuse_stage(folder: Path, inputs, jobs: int = 2) -> bool:
    """Whether a stage scored with the shipped settings is in ``folder``, brought up to date:
    the checks that read the rivals' passes scored again where those passes' settings changed,
    and the checks registered since it was scored added (each on every viewpoint, with the
    shipped matcher settings: :func:`flowverify.experiments.stages.score_checks`; ``inputs()``
    gives ``(objects, detections, image paths)``). Other settings of the object's own pass
    are refused (InputError): such a stage is scored again from nothing in a new folder."""
    if not (folder / "verified.json").exists():
        return False
    saved = read_json(folder / "config.json")
    now = VerifyConfig.shipped().to_dict()
    if any(saved.get(k) != now[k] for k in OWN_PASS):
        raise InputError(
            f"{folder} was scored with other settings of the object's pass "
            f"({ {k: saved.get(k) for k in OWN_PASS} }): move it away to score it again"
        )
    stale = any(saved.get(k) != now[k] for k in RIVAL_PASSES)
    if stale:  # only the checks that read the rivals' passes changed: scored again
        for name in rival_checks(all_checks()):
            (folder / f"{name}.json").unlink(missing_ok=True)
    missing = [t for t in verifier_tests("flowmatchnet") if not (folder / f"{t}.json").exists()]
    if missing:
        objects, dets, paths = inputs()
        score_checks(VerifyConfig.shipped(), objects, missing, dets, paths, folder, jobs)
    if stale:
        settings = {**saved, **{k: now[k] for k in RIVAL_PASSES}}
        write_json_atomic(folder / "config.json", settings)
    return True


def run_lmo(
    data: Path,
    out: Path,
    top_k: int = 100,
    splits=("val", "test"),
    jobs: int = 2,
    scales: tuple | None = None,
    weights: str | None = None,
    precision: str = "auto",
):
    """The LM-O stages of ``splits`` under ``out`` (see the module's docs; ``scales``: the
    detector's scene passes, ``weights`` its weights, None: its defaults, ``precision`` its
    similarity products'); gives the bench."""
    bench = lmo_bench(Path(data), Path(out))
    for split in splits:
        stage = Path(out) / f"{split}-top{top_k}"
        stage.mkdir(parents=True, exist_ok=True)
        dets = detect_split(bench, split, top_k, stage, scales, weights, precision)
        score_split(bench, split, dets, stage, jobs)
    return bench


def dreambooth_subjects(folder: Path) -> dict[str, str]:
    """``{subject: class}`` of the rigid subjects (``prompts_and_classes.txt``'s table)."""
    text = (folder / "prompts_and_classes.txt").read_text(encoding="utf-8")
    out = {}
    for line in text.splitlines():
        parts = [p.strip() for p in line.split(",")]
        if len(parts) == 2 and (folder / parts[0]).is_dir() and parts[1] not in PETS:
            out[parts[0]] = parts[1]
    if not out:
        raise InputError("no subject listed in prompts_and_classes.txt", str(folder))
    return out


def dreambooth_claims(folder: Path) -> tuple[dict, list[dict]]:
    """``({subject: [enrolment photos]}, claims)``; a claim: ``{"subject", "photo", "right",
    "kind"}`` (kind: ``same``, ``look-alike`` or ``other-class``), deterministic (file order)."""
    subjects = dreambooth_subjects(folder)
    photos = {s: sorted((folder / s).glob("*.jpg")) for s in subjects}
    enrol = {s: p[:ENROL_PHOTOS] for s, p in photos.items()}
    names = sorted(subjects)
    claims = []
    for k, s in enumerate(names):
        for p in photos[s][ENROL_PHOTOS:]:
            claims.append({"subject": s, "photo": str(p), "right": True, "kind": "same"})
        for other in names:
            if other != s and subjects[other] == subjects[s]:
                shown = photos[other][ENROL_PHOTOS % len(photos[other])]
                claims.append(
                    {"subject": s, "photo": str(shown), "right": False, "kind": "look-alike"}
                )
        unlike = [o for o in names if subjects[o] != subjects[s]]
        other = unlike[k % len(unlike)]  # one subject of another class, in turn
        shown = photos[other][ENROL_PHOTOS % len(photos[other])]
        claims.append({"subject": s, "photo": str(shown), "right": False, "kind": "other-class"})
    return enrol, claims


def run_dreambooth(data: Path, out: Path) -> Path:
    """Enrol the subjects, verify every claim in score mode (reused); gives the stage folder."""
    folder, out = Path(data) / "dreambooth", Path(out)
    enrol, claims = dreambooth_claims(folder)
    objects_path = out / "objects" / "objects.json"
    if not objects_path.exists():
        for s, files in sorted(enrol.items()):
            enroll(objects_path, s, [str(f) for f in files])
    ids = {t.category_name: t.category_id for t in load_templates(objects_path)}
    images, records, seen = [], [], {}
    for j, c in enumerate(claims):
        if c["photo"] not in seen:
            import cv2

            h, w = cv2.imread(c["photo"], cv2.IMREAD_UNCHANGED).shape[:2]
            seen[c["photo"]] = len(images)
            images.append({"id": len(images), "file_name": c["photo"], "width": w, "height": h})
        image = images[seen[c["photo"]]]
        records.append(
            {
                "id": j + 1,
                "image_id": image["id"],
                "category_id": ids[c["subject"]],
                "bbox": [0.0, 0.0, float(image["width"]), float(image["height"])],
                "score": 1.0,
            }
        )
    write_json_atomic(out / "claims.json", claims, indent=1)
    write_json_atomic(out / "images.json", {"images": images})
    write_json_atomic(out / "detections.json", records)
    stage = out / "flowmatchnet"

    def inputs():
        objects = load_objects(load_templates(objects_path), objects_path.parent)
        dets = Detections.from_records(records, str(out / "detections.json"))
        return objects, dets, {img["id"]: Path(img["file_name"]) for img in images}

    if not reuse_stage(stage, inputs, jobs=1):
        objects, dets, paths = inputs()
        verifier = Verifier(objects, "flowmatchnet", VerifyConfig.shipped(), all_scores=True)
        # each claim alone, as a caller asks it: one photo may hold claims of several subjects
        verdicts = [None] * len(dets)
        for i in range(len(dets)):
            one = dets.select([i])
            v, skipped = verify_detections(verifier, one, paths, jobs=1, progress=False)
            if skipped:
                raise InputError(f"claim {i + 1}: {skipped[0][1]}")
            verdicts[i] = v[0]
        settings = verify_settings(verifier, "flowmatchnet", None, True)
        write_outputs(stage, dets, verdicts, verifier.tests, settings)
    return out


def real_section(
    top_k: int | None, jobs: int, out: Path, data: Path, precision: str = "auto"
) -> dict | None:
    """The demo's real photos' section: LM-O's test half at ``top_k`` boxes per photo, its
    stages under ``OUT/real/lmo`` (the detector's similarity products: ``precision``); None
    when ``top_k`` is None or the data has no LM-O."""

    if top_k is None or not (data / "lmo").is_dir():
        return None
    k, folder = top_k, out / "real" / "lmo"
    stage = folder / f"test-top{k}"
    wanted = detector_record(precision=precision)
    if (stage / "detections.json").exists() and stage_detector(stage) != wanted:
        shutil.rmtree(stage)  # made with another detector: the demo makes it again
    bench = run_lmo(data, folder, k, ("test",), jobs, precision=precision)
    split = load_split(bench / "test" / "gt.json", folder / f"test-top{k}")
    rows = methods(split, {"absolute-2026": Absolute})
    text = (
        f"## Real photos: LM-O test half, top {k} per photo\n\n"
        f"`flowverify bench lmo --splits test --top-k {k}` (its stages: `real/lmo/`); enrolment "
        "from 4 val frames per object, masks rendered from the meshes; a box is right at IoU "
        ">= 0.5 with an instance of its object.\n\n" + markdown(rows, LMO_NAMES)
    )
    return {"markdown": text, "rows": [r.__dict__ for r in rows]}


__all__ = ["dreambooth_claims", "real_section", "run_dreambooth", "run_lmo"]
